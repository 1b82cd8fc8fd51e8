"""Peak tracking: the Python reference of fmu_sources/estimator_common/peak_tracking.h (parameter ``peak_tracking``).

A slip controller that tracks the estimate holds the slip still, and a window of pairs at one slip cannot tell
where the peak of a curve the network was not trained on lies. The tracker makes the loop show the curve and
reads the peak off it (docs/contracts.md "Peak tracking"):

* probing: the output is ``c (1 + probe_amplitude sin(2 pi probe_frequency t))`` around a centre ``c``;
* a local fit: pairs are averaged over blocks of :data:`BLOCK` (slip at the middle of each pair's interval, which
  cancels the correlation between the slip's and the friction's wheel-speed noise); the latest :data:`POINTS`
  blocks are fitted by a cubic in the log-slip ``u = ln(lambda / c)`` with exponential forgetting
  (``tracking_tau``), a ridge on the cubic term (tyre curves are close to symmetric about their peak in
  log-slip, skewed in slip) and, while a maximum is tracked and the newest point lies within half
  :data:`RESET_TOL` of the fit, a prior on the curvature (:data:`CURVATURE`; the probe's own curvature is below
  the friction's noise);
* the centre moves (at most :data:`RATE` per second) to :data:`BELOW_PEAK` x the fitted maximum (1.5 % below the peak
  costs < 0.01 % of friction and keeps a swinging PI loop off the falling side more often), clipped to the slips the
  data cover;
  without a maximum towards the rising side; before a first maximum to ``max(network, floor)``, the floor
  ``onset_slip``, and neither above :data:`ONSET_STIFFNESS` / k0, with k0 the steepest mu / lambda of the onset's
  blocks up to :data:`K0_MAXSLIP` (a stiff curve peaks early, and a set-point far above its peak, the floor's or
  the network's partial-window guess, winds the controller up); in the onset a maximum above the data (the points
  of weight >= :data:`DATA_WEIGHT`) is the ramp's extrapolation, no maximum, and only points within them are
  tested for a surface change;
* a surface change (:data:`RESET_N` points off the fit by :data:`RESET_TOL`, or a persistent offset of
  :data:`BIAS_TOL`) restarts the fit, with the first off points held back, and the centre follows the network
  until the refit finds a maximum; while the new fit is too young to test a point against, a point
  :data:`YOUNG_TOL` off the last one in friction at about its slip (:data:`YOUNG_SLIP`) restarts it again (a
  short patch, then another surface);
* a runaway past the peak (a point beyond :data:`RUNAWAY` x the recent centre, or a locked wheel) drops the centre
  by :data:`BACKOFF` at once, gives up the onset floor, and until a maximum is refitted the centre only follows the
  network down (``min(network, c)``), :data:`DOWN_FAST` x as fast as it moves otherwise. The recent centre is the
  largest since the last backoff, forgotten by :data:`RUNAWAY_MEMORY` per point (a loop lags a centre that has
  just come down after a surface change, and that lag is no runaway);
* below ``min_speed`` (no sample) the output holds :meth:`PeakTracker.held`, the lower of the centre and its
  mean over :data:`HOLD_TAU`, unprobed: as the speed falls the loop rings, and a centre fitted to a ringing loop
  drifts up the flat side of the peak just before the hold.

Every operation is in the C code's order, so the two agree to the last bit given the same inputs.
"""

from __future__ import annotations

import math

BLOCK = 10            # pairs averaged into one fitted point
POINTS = 200          # fitted points kept (2 s of blocks at 1 ms samples), hence tracking_tau <= 1 s
MIN_WEIGHT = 5.0      # fitted points (forgotten weight) before the fit is used
MIN_SLIP = 0.005      # points below this slip (free rolling) are not fitted
SPREAD_K = 1.5        # the fitted maximum is clipped to mean +- SPREAD_K sd of the fitted log-slips ...
MARGIN = 0.02         # ... widened by this slip (relative to the centre)
RATE = 2.0            # 1/s: the most the centre moves per second
BELOW_PEAK = 0.985    # the centre sits this far below the fitted maximum: the stable side of a flat top
RESET_TOL = 0.1       # relative friction error of the fit that counts as a surface change ...
RESET_N = 3           # ... in this many consecutive points (the first RESET_N - 1 are held back)
YOUNG_TOL = 0.2       # before the fit is usable: a point this far (relative) in friction from the last one ...
YOUNG_SLIP = 0.1      # ... at a slip within this (log) of it is another surface change: the fit restarts
BIAS_GAIN = 0.1       # per point: smoothing of the fit's relative error (each clipped to RESET_TOL) ...
BIAS_TOL = 0.012      # ... whose persistent offset beyond this is a surface change too
RIDGE = 1e-4          # ridge on the cubic coefficient, per unit weight
MIN_CENTRE = 0.01     # the fit's reference slip is at least this large
MU_LIMIT = 1.3        # a pair beyond this |mu| (a glitch; no tyre) or outside -0.05 < lambda < 1 is not fitted
RUNAWAY = 2.0         # a point beyond this x the centre: the wheel runs away past the peak ...
BACKOFF = 0.8         # ... so the centre drops by this factor, once per runaway
RUNAWAY_MEMORY = 0.95  # per point: the centre a runaway is judged against forgets its recent maximum by this
DOWN_FAST = 4.0       # after a runaway, until a maximum is refitted, the centre comes down this x faster
HOLD_TAU = 0.5        # s: below min_speed the output holds min(centre, the centre low-passed over this)
ONSET_STIFFNESS = 3.0  # before a first maximum the centre is at most this / k0, k0 the steepest mu / lambda of the onset's blocks ...
K0_MAXSLIP = 0.03     # ... at slips up to this (the curve's initial stiffness: a stiff curve peaks early)
DATA_WEIGHT = 0.1     # the fitted points of at least this weight span the data (the onset's tests)
CURVATURE = 0.2       # a prior on the fit's curvature in log-slip: -this x the mean friction ...
CURVATURE_WEIGHT = 4e-5  # ... with this weight per unit weight of the points (the probe's u^4: ~5e-6)

def _solve4(A: list[list[float]], y: list[float]) -> list[float] | None:
    """A x = y for 4x4 A (Gaussian elimination, partial pivoting; A and y are overwritten); None if singular."""
    for col in range(4):
        piv = col
        for row in range(col + 1, 4):
            if abs(A[row][col]) > abs(A[piv][col]):
                piv = row
        if not abs(A[piv][col]) > 1e-300:
            return None
        if piv != col:
            A[col], A[piv] = A[piv], A[col]
            y[col], y[piv] = y[piv], y[col]
        for row in range(col + 1, 4):
            f = A[row][col] / A[col][col]
            for k in range(col, 4):
                A[row][k] -= f * A[col][k]
            y[row] -= f * y[col]
    x = [0.0] * 4
    for row in range(3, -1, -1):
        acc = y[row]
        for k in range(row + 1, 4):
            acc -= A[row][k] * x[k]
        x[row] = acc / A[row][row]
    return x


class PeakTracker:
    """The tracker of one estimator instance. ``sample_period`` (s), ``probe_amplitude`` (relative),
    ``probe_frequency`` (Hz), ``tracking_tau`` (s), ``onset_slip`` and the output clamp ``slip_opt_min`` /
    ``slip_opt_max``: the FMU parameters of the same names."""

    def __init__(self, *, sample_period: float = 1e-3, probe_amplitude: float = 0.05, probe_frequency: float = 2.0,
                 tracking_tau: float = 0.4, onset_slip: float = 0.2, slip_opt_min: float = 0.02,
                 slip_opt_max: float = 0.4):
        checks = (("sample_period", sample_period, 0.0, math.inf, False), ("probe_amplitude", probe_amplitude, 0.0, 0.3, True),
                  ("probe_frequency", probe_frequency, 0.0, 100.0, True), ("tracking_tau", tracking_tau, 0.01, 1.0, True),
                  ("onset_slip", onset_slip, 0.0, 1.0, True))
        for name, value, lo, hi, closed in checks:
            if not (isinstance(value, (int, float)) and math.isfinite(value) and lo <= value <= hi
                    and (closed or value > lo)):
                raise ValueError(f"{name} = {value!r}: expected a number in {'[' if closed else '('}{lo}, {hi}]")
        self.sample_period, self.probe_amplitude, self.probe_frequency = float(sample_period), float(probe_amplitude), float(probe_frequency)
        self.tracking_tau, self.onset_slip = float(tracking_tau), float(onset_slip)
        self.slip_opt_min, self.slip_opt_max = float(slip_opt_min), float(slip_opt_max)
        self.reset()

    # -- state -------------------------------------------------------------------------------------------
    def _clear_fit(self) -> None:
        self.bias = 0.0
        self.coef = [0.0] * 4
        self.n = 0
        self.head = 0
        self.have_coef = False
        self.lmin = self.lmax = 0.0

    def _restart(self) -> None:
        """A surface change or runaway: the fit starts anew, the centre follows the network until a maximum is refitted."""
        self._clear_fit()
        self.after_reset = True

    def interrupt(self) -> None:
        """After an output that was not valid: forget the previous pair's slip and the block being summed."""
        self.have_c = False
        self.have_last = False
        self.n_acc = 0
        self.acc_l = self.acc_m = 0.0

    def reset(self) -> None:
        """The state after initialisation."""
        self._clear_fit()
        self.interrupt()
        self.pt_logl = [0.0] * POINTS
        self.pt_m = [0.0] * POINTS
        self.pend_l = [0.0] * (RESET_N - 1)
        self.pend_m = [0.0] * (RESET_N - 1)
        self.fit_logref = 0.0
        self.c = 0.0
        self.fitted = False
        self.after_reset = False
        self.bad = 0
        self.lam_last = 0.0
        self.mode = 0           # diagnostic only (not FMU state): 0 no fit used, 1 fitted maximum, 2 no maximum
        self.runaway_flag = False
        self.down_only = False
        self.k0 = 0.0
        self.c_hi = 0.0
        self.c_slow = 0.0

    def runaway(self) -> None:
        """The wheel runs away past the peak (or locks): back the centre off once per episode, restart the fit."""
        if self.runaway_flag or not self.have_c:
            return
        self.runaway_flag = True
        self.fitted = True          # the onset is over: onset_slip was too high for this surface
        self.c = self.slip_opt_min if self.c * BACKOFF < self.slip_opt_min else self.c * BACKOFF
        self.c_hi = self.c      # a backoff is the runaway's answer: the next one is judged from here
        self._restart()
        self.bad = 0
        self.down_only = True

    def lock(self) -> None:
        """A locked pair: back off (as :meth:`runaway`); the block being summed and the last slip are dropped."""
        self.runaway()
        self.have_last = False
        self.n_acc = 0
        self.acc_l = self.acc_m = 0.0

    # -- the fit ------------------------------------------------------------------------------------------
    def _push(self, l: float, m: float) -> None:
        self.pt_logl[self.head] = math.log(l)
        self.pt_m[self.head] = m
        self.head = (self.head + 1) % POINTS
        if self.n < POINTS:
            self.n += 1

    def _predict(self, u: float) -> float:
        c = self.coef
        return c[0] + u * (c[1] + u * (c[2] + u * c[3]))

    def _clip(self, lam: float) -> float:
        if lam < self.slip_opt_min:
            return self.slip_opt_min
        if lam > self.slip_opt_max:
            return self.slip_opt_max
        return lam

    def _block(self, l: float, m: float, hat: float) -> None:
        g = math.exp(-self.sample_period * BLOCK / self.tracking_tau)
        r_now = 0.0
        # judged against the recent centre: a loop lags a centre that has just come down (after a surface change)
        self.c_hi = self.c if self.c > self.c_hi * RUNAWAY_MEMORY else self.c_hi * RUNAWAY_MEMORY
        if self.have_c and l > RUNAWAY * (self.c_hi if self.c_hi > MIN_CENTRE else MIN_CENTRE):
            self.runaway()
            return
        if self.have_c and l < 0.5 * (1.0 + RUNAWAY) * self.c:
            self.runaway_flag = False
        # a surface change: the fit no longer predicts the friction (in the onset only where it saw data: its fit
        # of the ramp is extrapolated beyond them)
        if self.have_coef and l >= MIN_SLIP and (self.fitted or self.lmin <= math.log(l) <= self.lmax):
            pred = self._predict(math.log(l) - self.fit_logref)
            scale = abs(pred) if abs(pred) > 0.1 else 0.1
            r = (m - pred) / scale
            r_now = r
            self.bias += BIAS_GAIN * ((RESET_TOL if r > RESET_TOL else -RESET_TOL if r < -RESET_TOL else r) - self.bias)
            if abs(self.bias) > BIAS_TOL:
                self._restart()
                self.bad = 0
            elif abs(m - pred) > RESET_TOL * scale:
                if self.bad + 1 < RESET_N and self.have_c:
                    self.pend_l[self.bad] = l
                    self.pend_m[self.bad] = m
                    self.bad += 1
                    return
                self._restart()
            for i in range(self.bad):
                self._push(self.pend_l[i], self.pend_m[i])
            self.bad = 0
        if not self.have_coef and self.n > 0 and l >= MIN_SLIP:   # a fit too young to test: compare the last point
            prev = (self.head - 1 + POINTS) % POINTS
            pm = self.pt_m[prev]
            if (abs(math.log(l) - self.pt_logl[prev]) < YOUNG_SLIP
                    and abs(m - pm) > YOUNG_TOL * (abs(pm) if abs(pm) > 0.1 else 0.1)):
                self._restart()
        if l >= MIN_SLIP:
            self._push(l, m)
        if not self.fitted and MIN_SLIP <= l <= K0_MAXSLIP and m / l > self.k0:
            self.k0 = m / l
        if not self.fitted:   # a stiff curve peaks early: a set-point above its peak winds the controller up
            target = hat if hat > self.onset_slip else self.onset_slip
            if self.k0 > 0.0 and target > ONSET_STIFFNESS / self.k0:
                target = ONSET_STIFFNESS / self.k0
        elif self.after_reset and self.have_c and self.down_only:
            target = hat if hat < self.c else self.c
        else:
            target = hat
        ref = self.c if self.have_c else target
        logref = math.log(MIN_CENTRE if ref < MIN_CENTRE else ref)
        self.mode = 0
        if self.n > 0:
            A = [[0.0] * 4 for _ in range(4)]
            y = [0.0] * 4
            wsum = m1 = m2 = 0.0
            age = 1.0
            umin, umax = 1e300, -1e300
            for k in range(self.n):     # newest first
                idx = (self.head - 1 - k + POINTS) % POINTS
                u = self.pt_logl[idx] - logref
                w = age
                phi = (1.0, u, u * u, u * u * u)
                for i in range(4):
                    for j in range(4):
                        A[i][j] += w * phi[i] * phi[j]
                    y[i] += w * phi[i] * self.pt_m[idx]
                wsum += w
                m1 += w * u
                m2 += w * u * u
                if w >= DATA_WEIGHT:
                    umin = u if u < umin else umin
                    umax = u if u > umax else umax
                age *= g
            if wsum >= MIN_WEIGHT:
                mean = m1 / wsum
                var = m2 / wsum - mean * mean
                sd = math.sqrt(var) if var > 0.0 else 0.0
                margin = MARGIN / math.exp(logref)
                lo = mean - SPREAD_K * sd - margin
                hi = mean + SPREAD_K * sd + margin
                if not self.fitted and hi > umax + margin:   # the onset: nothing above its data
                    hi = umax + margin
                for i in range(4):
                    A[i][i] += 1e-12 * wsum
                A[3][3] += RIDGE * wsum
                if self.fitted and not self.after_reset and abs(r_now) < 0.5 * RESET_TOL:
                    # tracking a maximum, the points span little more than the probe, whose curvature is lost in
                    # the friction's noise: without a prior the maximum wanders to the edges of the data. Not while
                    # the newest point is off the fit (a new surface may be starting: the fit must be free to bend)
                    A[2][2] += CURVATURE_WEIGHT * wsum
                    y[2] -= CURVATURE_WEIGHT * CURVATURE * y[0]
                x = _solve4(A, y)
                if x is not None:
                    c1, c2, c3 = x[1], x[2], x[3]
                    self.coef = list(x)
                    self.fit_logref = logref
                    self.have_coef = True
                    self.lmin = logref + umin - margin
                    self.lmax = logref + umax + margin
                    best, have_max = 0.0, False
                    if abs(c3) > 1e-12:
                        disc = 4.0 * c2 * c2 - 12.0 * c3 * c1
                        if disc >= 0.0:
                            sq = math.sqrt(disc)
                            for r in ((-2.0 * c2 + sq) / (6.0 * c3), (-2.0 * c2 - sq) / (6.0 * c3)):
                                if 2.0 * c2 + 6.0 * c3 * r < 0.0 and (not have_max or abs(r - mean) < abs(best - mean)):
                                    best, have_max = r, True
                    elif c2 < -1e-12:
                        best, have_max = -c1 / (2.0 * c2), True
                    # in the onset a maximum above the data is the ramp's extrapolation, not the curve's peak
                    if have_max and not self.fitted and best > hi:
                        have_max = False
                    if have_max:
                        best = lo if best < lo else best
                        best = hi if best > hi else best
                        target = BELOW_PEAK * math.exp(logref + best)
                        self.mode = 1
                        self.fitted = True
                        self.after_reset = False
                        self.down_only = False
                    else:
                        slope = c1 + 2.0 * c2 * mean + 3.0 * c3 * mean * mean
                        edge = math.exp(logref + (hi if slope > 0.0 else lo))
                        target = (edge if edge > target else target) if slope > 0.0 else (edge if edge < target else target)
                        self.mode = 2
        target = self._clip(target)
        if not self.have_c:
            self.c, self.have_c = target, True
        else:
            step = RATE * self.sample_period * BLOCK
            down = DOWN_FAST * step if self.down_only else step     # past the peak: come down quickly
            d = target - self.c
            d = step if d > step else d
            d = -down if d < -down else d
            self.c += d
        self.c_slow = (self.c_slow + (1.0 - math.exp(-self.sample_period * BLOCK / HOLD_TAU)) * (self.c - self.c_slow)
                       if self.c_slow > 0.0 else self.c)

    def held(self) -> float:
        """The output below ``min_speed`` (only while :attr:`have_c`): the lower of the centre and its recent mean."""
        return self.c if self.c < self.c_slow else self.c_slow

    def pair(self, lam: float, mu: float, hat: float, t: float) -> float:
        """A valid pair (lam, mu) of the sample at time ``t`` with the network's estimate ``hat``: the output."""
        if not (-0.05 < lam < 1.0 and abs(mu) <= MU_LIMIT):   # a glitch: not fitted, the output goes on
            self.have_last = False
            if not self.have_c:
                return hat
            return self._probed(t)
        lam_mid = 0.5 * (lam + self.lam_last) if self.have_last else lam
        self.lam_last = lam
        self.have_last = True
        self.acc_l += lam_mid
        self.acc_m += mu
        self.n_acc += 1
        if self.n_acc >= BLOCK or not self.have_c:
            l, m = self.acc_l / self.n_acc, self.acc_m / self.n_acc
            self.n_acc = 0
            self.acc_l = self.acc_m = 0.0
            self._block(l, m, hat)
        return self._probed(t)

    def _probed(self, t: float) -> float:
        return self._clip(self.c * (1.0 + self.probe_amplitude * math.sin(2.0 * 3.14159265358979323846
                                                                          * self.probe_frequency * t)))
