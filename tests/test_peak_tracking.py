"""Peak tracking (parameter ``peak_tracking``, issue 14): the tracker behind the network, checked two ways.

* The C FMU (FMI 2 and 3) against its Python reference (estimator/peak_tracking.py through
  estimator.streaming.MLPEstimator) on signals that sweep the slip, lock the wheel and drop an unusable sample.
* The tracker's behaviour from outside: the probing sinusoid, the fitted maximum of known curves (a skewed
  Magic-Formula one among them), the backoff after a runaway, the reset after a surface change (a jump in friction
  and a persistent small offset), held-back first points of a new surface, parameter errors that name the value;
  and, on the foreign aircraft plant of benchmarks/foreign_plant.py (written apart from optislip's plant and
  master), the peak of a Magic-Formula tyre that the network alone misses.
"""

from __future__ import annotations

import functools
import math
import shutil

import numpy as np
import pytest

from optislip.common.vehicle import Vehicle
from optislip.estimator import inversion as inv
from optislip.estimator import peak_tracking as pt
from optislip.estimator.peak_tracking import PeakTracker

VEH = Vehicle()
MG = VEH.mass * VEH.g
TS = 1e-3
needs_cc = pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")


def feed(trk: PeakTracker, curve, slips, t0: float = 0.0, hat: float = 0.1) -> list[float]:
    """Pairs (slip, curve(slip)) one sample period apart; returns the outputs."""
    return [trk.pair(float(lam), float(curve(lam)), hat, t0 + k * TS) for k, lam in enumerate(slips)]


def parabola(peak: float, top: float = 0.8, k: float = 20.0):
    return lambda lam: top - k * (lam - peak) ** 2


def tyre_like(peak: float, top: float = 0.8):
    """A peak that stays plausible (0 < mu < top) over slips from a tenth to ten times the peak."""
    return lambda lam: top / (1.0 + 0.5 * math.log(max(lam, 1e-4) / peak) ** 2)


def magic_formula(peak: float, top: float = 0.8, C: float = 1.65, E: float = 0.2):
    """Pacejka's curve D sin(C atan(B lam - E (B lam - atan(B lam)))) with its maximum at ``peak``: steep below the
    peak, flat beyond it (the skew that pulls a fit's maximum in slip above the peak)."""
    x = np.linspace(1e-4, 50.0, 200001)
    xs = float(x[np.argmax(np.sin(C * np.arctan(x - E * (x - np.arctan(x)))))])
    B = xs / peak
    return lambda lam: top * math.sin(C * math.atan(B * lam - E * (B * lam - math.atan(B * lam))))


# ---------------------------------------------------------------------------------------- the Python reference


def test_the_output_is_the_centre_times_the_probing_sinusoid():
    trk = PeakTracker(probe_amplitude=0.07, probe_frequency=4.0)
    lam = 0.2 + 0.01 * np.sin(2 * np.pi * 4.0 * np.arange(2000) * TS)
    outs = feed(trk, parabola(0.2), lam)
    # within a block the centre stands still: the output is exactly c (1 + A sin(2 pi f t)) there
    k = 1995
    expect = trk.c * (1.0 + 0.07 * math.sin(2.0 * math.pi * 4.0 * k * TS))
    assert outs[k] == pytest.approx(expect, rel=0, abs=1e-15)
    zero = PeakTracker(probe_amplitude=0.0)
    outs0 = feed(zero, parabola(0.2), lam)
    assert outs0[-1] == zero.c


@pytest.mark.parametrize("peak", [0.06, 0.17, 0.3])
def test_the_centre_converges_to_the_maximum_of_the_curve_under_the_wheel(peak):
    """Pairs around the centre (as a slip loop that follows the probing output would give) on a curve with its
    maximum at ``peak``: the centre settles there, from the onset floor and the network's poor guess."""
    trk = PeakTracker()
    curve = tyre_like(peak)
    lam = 0.1
    for k in range(6000):
        out = trk.pair(lam, curve(lam), 0.1, k * TS)
        lam = out        # the loop follows the set-point at once
    assert trk.mode == 1 and trk.fitted
    assert trk.c == pytest.approx(pt.BELOW_PEAK * peak, rel=0.03)   # just below the peak: its stable side


@pytest.mark.parametrize("peak", [0.06, 0.2, 0.33])
def test_the_centre_finds_the_peak_of_a_skewed_magic_formula_curve(peak):
    """The fit is in log-slip: on a Magic-Formula curve (steep rise, flat fall) a fit in slip put its maximum, and
    so the centre, 5-9 % above the peak on the bench; here the centre settles within 2 % of BELOW_PEAK x the peak."""
    trk = PeakTracker()
    curve = magic_formula(peak)
    lam = 0.15
    cs = []
    for k in range(8000):
        lam = trk.pair(lam, curve(lam), 0.6 * peak, k * TS)
        cs.append(trk.c)
    assert trk.fitted
    assert np.mean(cs[-2000:]) == pytest.approx(pt.BELOW_PEAK * peak, rel=0.02)


@pytest.mark.parametrize("peak, top", [(0.063, 1.08), (0.1, 0.6), (0.3, 0.9)])
def test_the_onset_floor_is_bounded_by_the_initial_stiffness_of_the_curve(peak, top):
    """A slip rising slowly from free rolling on a Magic-Formula curve (as a rate-limited brake gives), with a poor
    network guess: before a first maximum the centre goes to the floor, which is onset_slip on a soft curve but at
    most ONSET_STIFFNESS / k0 on a stiff one (k0 the steepest mu / lambda seen up to K0_MAXSLIP). On the bench a
    floor of 0.2 above a peak at 0.063 wound the integrator's PI up until the wheel ran away (+15 %)."""
    trk = PeakTracker()
    curve = magic_formula(peak, top)
    lams = np.linspace(0.005, 0.02, 4 * pt.BLOCK)   # the first blocks of the rise: too few for the fit
    feed(trk, curve, lams, hat=0.03)
    assert not trk.fitted and trk.n == 4
    k0 = max(curve(l) / l for l in lams)
    assert trk.k0 == pytest.approx(k0, rel=0.05)   # block means, not single pairs
    floor = min(trk.onset_slip, pt.ONSET_STIFFNESS / trk.k0)
    assert trk.c == pytest.approx(floor, abs=1e-12)
    if peak < 0.07:   # the stiff curve: the floor comes down to within 2 x its peak
        assert trk.c < 2.0 * peak < trk.onset_slip
    if peak > 0.25:   # a soft curve keeps onset_slip
        assert trk.c == trk.onset_slip


@pytest.mark.parametrize("peak, top, hat", [(0.063, 1.08, 0.3), (0.3, 0.9, 0.25)])
def test_before_a_first_maximum_the_network_is_bounded_by_the_initial_stiffness_too(peak, top, hat):
    """The network's partial-window guess in the onset can lie far above a stiff curve's peak (on the bench 0.22 at
    lambda* 0.106, whose slip then overshot to 0.68 and cycled for 0.5 s, +1.0 %): before a first maximum the centre
    is at most ONSET_STIFFNESS / k0 whatever the network says; on a soft curve that bound lies above the network's
    guess, which is kept."""
    trk = PeakTracker()
    curve = magic_formula(peak, top)
    lams = np.linspace(0.005, 0.02, 4 * pt.BLOCK)
    feed(trk, curve, lams, hat=hat)
    assert not trk.fitted
    bound = pt.ONSET_STIFFNESS / trk.k0
    assert trk.c == pytest.approx(min(hat, bound), abs=1e-12)
    if peak < 0.07:
        assert trk.c < 2.0 * peak < hat
    else:
        assert trk.c == hat < bound


def test_in_the_onset_a_maximum_above_the_data_is_no_maximum():
    """The onset's blocks lie on the rising side of the curve: a cubic through them curves over above them, and its
    maximum there is an extrapolation (on the bench the centre climbed to 0.38 on a peak at 0.27 and the wheel ran
    away). The onset lasts until the data show a maximum; then the centre settles below the peak."""
    mf = magic_formula(0.3, top=0.8)
    trk = PeakTracker()
    centres = []
    for k, lam in enumerate(np.linspace(0.0, 0.28, 120)):   # the slip rises to just below the peak
        trk.pair(float(lam), mf(lam), 0.25, k * TS)
        centres.append(trk.c)
    assert trk.have_coef and not trk.fitted
    assert max(centres) < 0.3 * pt.BELOW_PEAK
    assert math.exp(trk.lmax) < 0.3           # the data's span (+ margin) the onset's tests use
    lam = 0.28
    for k in range(120, 3000):                  # the loop follows the output across the peak
        lam = trk.pair(lam, mf(lam), 0.25, k * TS)
    assert trk.fitted and trk.c == pytest.approx(pt.BELOW_PEAK * 0.3, rel=0.05)


def test_in_the_onset_only_points_within_the_data_are_tested_for_a_surface_change():
    """Beyond the onset's data the ramp's fit is extrapolated: a point there off its prediction is no evidence of a
    new surface. Within the data the same offset restarts the fit."""
    mf = magic_formula(0.3, top=0.8)

    def after_the_ramp():
        trk = PeakTracker()
        feed(trk, mf, np.linspace(0.0, 0.28, 120), hat=0.25)
        assert trk.have_coef and not trk.fitted and not trk.after_reset
        return trk

    beyond = after_the_ramp()
    lam = math.exp(beyond.lmax) * 1.3
    feed(beyond, lambda x: 0.7 * beyond._predict(math.log(x) - beyond.fit_logref), [lam] * (pt.RESET_N * pt.BLOCK),
         t0=0.12, hat=0.25)
    assert not beyond.after_reset
    within = after_the_ramp()
    lam = math.exp(within.lmax) * 0.9
    feed(within, lambda x: 0.7 * within._predict(math.log(x) - within.fit_logref), [lam] * (pt.RESET_N * pt.BLOCK),
         t0=0.12, hat=0.25)
    assert within.after_reset


def test_a_prior_on_the_curvature_keeps_a_noisy_fit_from_wandering(monkeypatch):
    """Tracking a maximum, the points span about the probe, whose curvature (~0.1 % of the friction) is lost in the
    friction's noise: a free cubic's maximum then wanders to the edges of the data. A prior on the curvature in
    log-slip holds it: the worst excursion of the centre on a noisy curve is smaller with it, seed by seed."""
    mf = magic_formula(0.3, top=0.8)

    def worst_excursion(seed: int) -> float:
        rng = np.random.default_rng(seed)
        trk = PeakTracker()
        lam, centres = 0.3, []
        for k in range(6000):
            lam = trk.pair(lam, mf(lam) + rng.normal(0.0, 0.03), 0.3, k * TS) + rng.normal(0.0, 0.002)
            if k >= 2000:
                centres.append(trk.c)
        return float(np.abs(np.log(np.array(centres) / (pt.BELOW_PEAK * 0.3))).max())

    with_prior = [worst_excursion(seed) for seed in range(4)]
    monkeypatch.setattr(pt, "CURVATURE_WEIGHT", 0.0)
    without = [worst_excursion(seed) for seed in range(4)]
    assert sum(with_prior) < 0.9 * sum(without), (with_prior, without)


def test_a_runaway_backs_the_centre_off_once_and_restarts_the_fit():
    trk = PeakTracker()
    curve = parabola(0.2, k=2.0)                 # friction stays plausible far past the peak
    lam = 0.2 + 0.01 * np.sin(2 * np.pi * 3.0 * np.arange(1500) * TS)
    feed(trk, curve, lam)
    assert trk.n > pt.MIN_WEIGHT and not trk.runaway_flag
    backoffs = []
    for k in range(4 * pt.BLOCK):                # far beyond 2 c: the wheel runs away (then stays there)
        before = trk.c
        trk.pair(0.6, curve(0.6), 0.1, 1.5 + k * TS)
        if trk.c < 0.9 * before:                # (a mixed block may first move it a little)
            backoffs.append((before, trk.c))
    assert len(backoffs) == 1, backoffs          # once per episode
    before, after = backoffs[0]
    assert after == pytest.approx(pt.BACKOFF * before, rel=1e-12)
    assert trk.runaway_flag and trk.after_reset and trk.fitted and trk.n == 0
    trk.lock()                                   # a lock in the same episode: no second backoff
    assert trk.c == after


def test_after_a_runaway_the_centre_comes_down_to_the_network_fast():
    trk = PeakTracker()
    curve = parabola(0.3, k=2.0)
    lam = 0.3 + 0.01 * np.sin(2 * np.pi * 3.0 * np.arange(1500) * TS)
    feed(trk, curve, lam, hat=0.05)
    feed(trk, curve, [0.7] * (pt.BLOCK + 1), t0=1.5, hat=0.05)   # (the first pair closes the block being summed)
    assert trk.runaway_flag and trk.down_only
    cs = [trk.c]
    for k in range(2):                           # back near the centre, the network far below it
        feed(trk, curve, [cs[-1]] * pt.BLOCK, t0=1.52 + 0.01 * k, hat=0.05)
        cs.append(trk.c)
    step = pt.RATE * TS * pt.BLOCK
    assert np.diff(cs) == pytest.approx([-pt.DOWN_FAST * step] * 2, rel=1e-9)
    assert -np.diff(cs)[0] >= 2 * step           # at least twice the plain rate (below)
    # a centre that comes down after a surface change (no runaway) moves at the plain rate
    other = PeakTracker()
    feed(other, curve, lam, hat=0.05)
    feed(other, lambda x: 0.5 * curve(x), [0.3] * (pt.RESET_N * pt.BLOCK + 1), t0=1.5, hat=0.05)
    assert other.after_reset and not other.down_only
    c1 = other.c
    feed(other, lambda x: 0.5 * curve(x), [0.3] * pt.BLOCK, t0=1.531, hat=0.05)
    assert other.c == pytest.approx(c1 - step, rel=1e-9)


def test_a_runaway_is_judged_against_the_recent_centre_and_from_the_backoff_on():
    """A loop lags a centre that has just come down (the bench's seed-14 wheel 19 under Jacobi took that lag for a
    runaway): a slip at twice the lowered centre is no runaway while the centre was twice as high a few points ago;
    after a backoff the next runaway is judged against the backed-off centre."""
    trk = PeakTracker()
    lam = 0.3 + 0.01 * np.sin(2 * np.pi * 3.0 * np.arange(1500) * TS)
    feed(trk, parabola(0.3, k=2.0), lam, hat=0.1)
    slippery = parabola(0.1, top=0.4, k=2.0)
    t = 1.5
    for _ in range(8):                           # a slipperier surface: the centre comes down, the slip lags at 0.25
        feed(trk, slippery, [0.25] * pt.BLOCK, t0=t, hat=0.1)
        t += pt.BLOCK * TS
        if trk.c < 0.23:
            break
    assert trk.after_reset and not trk.runaway_flag and trk.c < 0.23
    lagging = 2.1 * trk.c
    feed(trk, slippery, [lagging] * (pt.BLOCK + 1), t0=t, hat=0.1)
    assert not trk.runaway_flag                  # twice the centre, but the centre was 0.3 a few points ago
    # a backoff: the next runaway is judged against the backed-off centre, not the centre before it
    other = PeakTracker()
    curve = parabola(0.2, k=2.0)
    feed(other, curve, 0.2 + 0.01 * np.sin(2 * np.pi * 3.0 * np.arange(1500) * TS))
    feed(other, curve, [0.6] * (pt.BLOCK + 1), t0=1.5)
    assert other.runaway_flag
    c_back = other.c
    feed(other, curve, [c_back] * (2 * pt.BLOCK), t0=1.52, hat=0.5)   # the episode ends (below 1.5 c)
    assert not other.runaway_flag and other.c == c_back
    feed(other, curve, [2.2 * c_back] * pt.BLOCK, t0=1.54, hat=0.5)  # 2.2 x the backed-off centre, < 2 x the old
    assert other.runaway_flag and other.c == pytest.approx(pt.BACKOFF * c_back, rel=1e-12)


def test_below_min_speed_the_output_holds_the_lower_of_the_centre_and_its_recent_mean():
    """A centre that has just climbed (a ringing loop at low speed drifts the fit up the flat side) is not what is
    held: the hold is min(centre, its mean over HOLD_TAU); a centre that came down is held as it is."""
    lam = 0.1 + 0.005 * np.sin(2 * np.pi * 3.0 * np.arange(3000) * TS)
    ripple = 0.1 + 0.005 * np.sin(2 * np.pi * 3.0 * np.arange(5 * pt.BLOCK) * TS)
    up = PeakTracker()
    feed(up, parabola(0.1, k=20.0), lam)
    settled = up.c
    assert up.c_slow == pytest.approx(settled, rel=0.01)
    feed(up, parabola(0.16, top=1.0, k=20.0), ripple, t0=3.0, hat=0.15)   # a change: the centre follows the network up
    assert up.c > 1.3 * settled                  # it climbed in a few blocks ...
    assert settled < up.c_slow < 1.05 * settled  # ... its mean barely
    assert up.held() == up.c_slow
    down = PeakTracker()
    feed(down, parabola(0.1, k=20.0), lam)
    feed(down, parabola(0.06, top=0.6, k=20.0), ripple, t0=3.0, hat=0.05)
    assert down.c < 0.7 * settled and down.held() == down.c


def test_a_surface_change_resets_the_fit_and_the_centre_finds_the_new_peak():
    trk = PeakTracker()
    lam = 0.2
    for k in range(3000):
        lam = trk.pair(lam, parabola(0.2, top=0.9)(lam), 0.2, k * TS)
    assert trk.c == pytest.approx(pt.BELOW_PEAK * 0.2, rel=0.03)
    new = parabola(0.1, top=0.4, k=60.0)                        # wet: lower friction, peak at 0.1
    resets = 0
    for k in range(3000, 9000):
        was = trk.after_reset
        lam = trk.pair(lam, new(lam), 0.1, k * TS)
        resets += trk.after_reset and not was
    assert resets >= 1
    assert trk.c == pytest.approx(pt.BELOW_PEAK * 0.1, rel=0.05)


def test_a_persistent_small_offset_is_a_surface_change_too():
    """A new surface whose friction at the current slip is only 6 % above the old one's never trips the 10 % test
    of single points, yet its peak may lie elsewhere: the smoothed offset restarts the fit within 0.2 s."""
    trk = PeakTracker()
    lam = 0.1
    old = tyre_like(0.1, top=0.8)
    for k in range(3000):
        lam = trk.pair(lam, old(lam), 0.1, k * TS)
    assert trk.c == pytest.approx(pt.BELOW_PEAK * 0.1, rel=0.03) and not trk.after_reset
    new = lambda x: 1.06 * old(x)                                  # noqa: E731
    for k in range(3000, 3200):
        lam = trk.pair(lam, new(lam), 0.1, k * TS)
        if trk.after_reset:
            break
    assert trk.after_reset, "the offset went unnoticed"
    assert not trk.down_only      # a surface change (not a runaway): the centre may follow the network up


def test_the_first_points_off_the_fit_are_held_back_with_the_centre():
    trk = PeakTracker()
    lam = 0.2 + 0.01 * np.sin(2 * np.pi * 2.0 * np.arange(2001) * TS)
    feed(trk, parabola(0.2), lam)      # the first pair is a block of its own: 2001 pairs end a block
    n, c, head = trk.n, trk.c, trk.head
    feed(trk, lambda x: 0.5, [0.2] * pt.BLOCK, t0=2.0)           # one block 35 % below the fit: held back
    assert (trk.n, trk.c, trk.head, trk.bad) == (n, c, head, 1)
    feed(trk, parabola(0.2), [0.2] * pt.BLOCK, t0=2.01)           # the old surface again: both are fitted now
    assert trk.n == min(n + 2, pt.POINTS) and trk.bad == 0 and not trk.after_reset
    assert trk.pt_m[(trk.head - 2) % pt.POINTS] == pytest.approx(0.5)


def test_a_glitch_pair_is_not_fitted_and_a_zero_slip_floor_cannot_zero_the_reference():
    trk = PeakTracker()
    lam = 0.2 + 0.01 * np.sin(2 * np.pi * 3.0 * np.arange(1000) * TS)
    feed(trk, parabola(0.2), lam)
    pts, n = list(trk.pt_m), trk.n
    out = trk.pair(0.2, 9.0, 0.1, 1.0)          # one glitch (|mu| beyond any tyre): the fit is not touched
    assert trk.pt_m == pts and trk.n == n and math.isfinite(out)
    low = PeakTracker(onset_slip=0.0, slip_opt_min=0.0)
    outs = feed(low, lambda lam: 0.3, [0.0] * 50 + [0.006] * 300, hat=0.0)   # free rolling, estimate 0, floors 0
    assert all(math.isfinite(o) for o in outs)
    assert low.have_coef and low.fit_logref >= math.log(pt.MIN_CENTRE)


@pytest.mark.parametrize("name, value", [("probe_amplitude", 0.5), ("probe_frequency", -1.0),
                                         ("tracking_tau", 0.0), ("tracking_tau", 1.5), ("onset_slip", math.nan)])
def test_bad_tracking_parameters_are_refused_naming_them(name, value):
    with pytest.raises(ValueError, match=name):
        PeakTracker(**{name: value})


# ---------------------------------------------------------------------------------------- the FMU


def sweep_signals(n: int = 3000):
    """The slip ramps through a peak region with a 7 Hz ripple; a locked stretch and one unusable sample."""
    t = np.arange(n) * TS
    v = 30.0 - 5.0 * t
    lam = np.clip(0.02 + 0.1 * t, 0.0, 0.3) + 0.005 * np.sin(2 * np.pi * 7.0 * t)
    w = v * (1.0 - lam) / VEH.radius
    w[n // 2:n // 2 + 100] = 0.0
    w[2 * n // 3] = np.nan
    tw = 0.6 * VEH.radius * MG * (1.0 - np.exp(-t / 0.1)) + 200.0 * np.cos(2 * np.pi * 2.0 * t)
    return t, v, w, tw


@needs_cc
@pytest.mark.slow
@pytest.mark.parametrize("version", [2, 3])
def test_the_fmu_tracks_as_its_python_reference(version, tmp_path):
    from test_slip_estimator_fmu import FmuDriver, unzip

    from optislip.cosim.export import ensure_estimator_fmu
    from optislip.estimator.streaming import MLPEstimator

    fmu = ensure_estimator_fmu(fmi_version=version)
    t, v, w, tw = sweep_signals()
    fn = MG * (0.8 + 0.1 * np.cos(2 * np.pi * 0.5 * t))        # the wheel's load, connected
    d = FmuDriver(fmu, unzip(fmu, tmp_path), {"peak_tracking": True})
    out = d.run(t, v, w, tw, fn)
    d.close()
    py = MLPEstimator(peak_tracking=True).run_signals(t, v, w, tw, fn)
    np.testing.assert_array_equal(out["status"], py["status"])
    assert {inv.STATUS_WHEEL_LOCKED, inv.STATUS_INPUT_NOT_USABLE} <= set(out["status"].tolist())
    assert np.abs(out["slip_opt_hat"] - py["slip_opt_hat"]).max() <= 1e-5
    # tracking changes the output (the same run without it is the network alone)
    plain = MLPEstimator(peak_tracking=False).run_signals(t, v, w, tw, fn)
    assert np.abs(plain["slip_opt_hat"] - py["slip_opt_hat"]).max() > 0.01


@needs_cc
@pytest.mark.slow
@pytest.mark.parametrize("version", [2, 3])
def test_without_normal_force_tracking_stands_aside_and_says_so(version, tmp_path, caplog):
    """A load that varies but is read as m g scales mu with the loop's own motion: the tracker needs
    normal_force, and without it outputs the network's estimate untracked, with one warning."""
    from test_slip_estimator_fmu import FmuDriver, unzip

    from optislip.cosim.export import ensure_estimator_fmu
    from optislip.estimator.streaming import MLPEstimator

    fmu = ensure_estimator_fmu(fmi_version=version)
    t, v, w, tw = sweep_signals(1200)
    d = FmuDriver(fmu, unzip(fmu, tmp_path), {"peak_tracking": True})
    out = d.run(t, v, w, tw)
    d.close()
    plain = MLPEstimator(peak_tracking=False).run_signals(t, v, w, tw)
    assert np.abs(out["slip_opt_hat"] - plain["slip_opt_hat"]).max() <= 1e-5
    warned = [m for _, m in d.messages if "peak_tracking needs the wheel's load" in m]
    assert len(warned) == 1, d.messages
    with caplog.at_level("WARNING", logger="optislip.estimator.streaming"):
        py = MLPEstimator(peak_tracking=True).run_signals(t, v, w, tw)
    assert np.abs(py["slip_opt_hat"] - plain["slip_opt_hat"]).max() <= 1e-12
    assert sum("peak_tracking needs the wheel's load" in r.getMessage() for r in caplog.records) == 1


def _mf_case(fp):
    """One main-gear wheel on a dry Magic-Formula runway whose peak (0.3) lies where the network alone settles
    far below it; little sensor noise, so the run is about the estimate."""
    surf = fp.surface_with_peak(0.3, 0.8)
    return fp.GearCase(name="mf-dry", load_t=15.0, radius=0.45, inertia=30.0, segments=((0.0, surf),),
                       omega_noise=0.01, omega_quantum=0.0, v0=60.0, seed=3)


@needs_cc
@pytest.mark.slow
def test_tracking_finds_the_peak_the_network_misses_on_a_foreign_plant():
    from test_estimator_interface import _foreign_plant

    from optislip.cosim.export import ensure_estimator_fmu

    fp = _foreign_plant()
    case = _mf_case(fp)
    lam_star = case.segments[0][1].lambda_star()
    fmu = ensure_estimator_fmu()
    t_max = fp.FREE_ROLL + 3.0
    runs = {on: fp.run_case(case, fmu, peak_tracking=on, t_max=t_max) for on in (False, True)}  # load connected
    late = {on: o.slip_opt_hat[o.t > t_max - 1.0].mean() / lam_star for on, o in runs.items()}
    assert late[False] < 0.85, late           # the network alone: well below the peak
    assert abs(late[True] - 1.0) < 0.08, late  # tracked: at the peak
    # braking at the peak sheds more speed: less distance in the same time
    assert runs[True].distance < runs[False].distance


@needs_cc
@pytest.mark.slow
@pytest.mark.parametrize("version", [2, 3])
def test_fmu_state_get_set_and_serialize_carry_the_tracker(version, tmp_path):
    """The tracker's fit, anchor and centre are part of the pointer-free FMU state: a restored state (same
    instance, or deserialized into another one) continues exactly as the original."""
    from test_slip_estimator_fmu import FmuDriver, unzip

    from optislip.cosim.export import ensure_estimator_fmu

    fmu = ensure_estimator_fmu(fmi_version=version)
    d_unz = unzip(fmu, tmp_path)
    t, v, w, tw = sweep_signals(1400)
    fn = np.full(t.size, 0.9 * MG)
    k0 = 600    # mid-sweep (before the lock at 700): a fit with weight, an anchor, a centre

    def run(drv, ks):
        res = []
        for k in ks:
            drv.set_inputs(v[k], w[k], tw[k], fn[k])
            res.append(drv.outputs())
            drv.step(t[k], TS)
        return res

    a = FmuDriver(fmu, d_unz, {"peak_tracking": True})
    run(a, range(k0))
    state, blob = a.save_state()
    first = run(a, range(k0, t.size - 1))
    a.restore_state(state)
    again = run(a, range(k0, t.size - 1))
    a.close()
    assert again == first
    b = FmuDriver(fmu, d_unz, {"peak_tracking": True}, name="restored")
    b.restore_serialized(blob)
    restored = run(b, range(k0, t.size - 1))
    b.close()
    assert restored == first
    plain = FmuDriver(fmu, d_unz, {"peak_tracking": False}, name="plain")   # the tracker is at work here
    untracked = run(plain, range(t.size - 1))[k0:]
    plain.close()
    assert max(abs(o[0] - f[0]) for o, f in zip(untracked, first)) > 0.01


def test_a_second_change_while_the_new_fit_is_young_restarts_it():
    """A short patch, then another surface 30 ms later: before the patch's fit has the weight to test points
    against, a block far off the last one in friction at about its slip starts the fit anew, so the two surfaces'
    points never share one fit (the bench's seed-16 wheel 7: its maximum held the centre at 0.6 lambda* for 0.3 s)."""
    trk = PeakTracker()
    lam = 0.2 + 0.01 * np.sin(2 * np.pi * 2.0 * np.arange(2001) * TS)
    feed(trk, parabola(0.2, top=0.65), lam)
    assert trk.have_coef and not trk.after_reset
    feed(trk, lambda x: 0.52, [0.2] * (2 * pt.BLOCK), t0=2.0)      # the patch: 20 % down, a restart
    assert trk.after_reset and 0 < trk.n < pt.MIN_WEIGHT and not trk.have_coef
    feed(trk, lambda x: 0.52, [0.2] * pt.BLOCK, t0=2.02)           # more of the patch: the young fit grows
    n = trk.n
    assert n >= 2
    feed(trk, lambda x: 0.95, [0.21] * pt.BLOCK, t0=2.03)          # the grippy surface: the young fit restarts
    assert trk.n == 1 and trk.pt_m[(trk.head - 1) % pt.POINTS] == pytest.approx(0.95)
    # a block at a slip far from the last one is no evidence: the fit keeps both (the curve may rise between them)
    other = PeakTracker()
    feed(other, parabola(0.2, top=0.65), lam)
    feed(other, lambda x: 0.52, [0.2] * (3 * pt.BLOCK), t0=2.0)
    n = other.n
    feed(other, lambda x: 0.95, [0.3] * pt.BLOCK, t0=2.03)
    assert other.n == n + 1


@needs_cc
@functools.lru_cache(maxsize=None)
def _recorded_bench_run(seed: int, wheel: int, seconds: float, coupling: str):
    """The estimator FMU's inputs in a foreign-plant bench run (its first ``seconds`` of braking), recorded once per
    test session: (case, t, signals)."""
    from test_estimator_interface import _foreign_plant

    from optislip.cosim.export import ensure_estimator_fmu

    fp = _foreign_plant()
    rng = np.random.default_rng(seed)
    case = [fp.random_case(rng, k) for k in range(wheel + 1)][wheel]
    inputs: list[dict] = []
    set_inputs = fp.EstimatorFMU.set

    def recording_set(self, **values):
        if "v_meas" in values:
            inputs.append(dict(values))
        else:
            inputs[-1].update(values)
        set_inputs(self, **values)

    fp.EstimatorFMU.set = recording_set
    try:
        fp.run_case(case, ensure_estimator_fmu(), coupling=coupling, peak_tracking=True, t_max=fp.FREE_ROLL + seconds)
    finally:
        fp.EstimatorFMU.set = set_inputs
    t = np.arange(len(inputs)) * fp.STEP
    sig = {k: np.array([i[k] for i in inputs]) for k in ("v_meas", "omega_meas", "brake_torque", "normal_force")}
    return case, t, sig


@pytest.mark.slow
@pytest.mark.parametrize("version", [2, 3])
@pytest.mark.parametrize("seed, wheel, seconds, coupling, without, effect", [
    (16, 7, 1.5, "gauss-seidel", ("YOUNG_TOL", math.inf), 0.01),    # a 1.5 m patch, then a grippier surface
    (14, 19, 3.5, "jacobi", ("RUNAWAY_MEMORY", 0.0), 0.01),         # a loop lagging a centre that came down
    (14, 8, 40.0, "gauss-seidel", ("HOLD_TAU", 1e-9), 0.002),       # the whole stop: the hold below min_speed
    (16, 9, 1.0, "gauss-seidel", ("ONSET_STIFFNESS", 1e9), 0.01),   # a stiff curve: the network above 3/k0 in the onset
], ids=["young-restart", "recent-centre", "low-speed-hold", "onset-bound"])
def test_a_replayed_foreign_plant_run_tracks_as_the_python_reference(version, seed, wheel, seconds, coupling, without,
                                                                     effect, tmp_path, monkeypatch):
    """The inputs of a bench run replayed through the FMU and through its Python reference give the same output. Each
    run takes a path of the tracker that the sweep above does not (seed 16's wheel 7: the young-fit restart; seed
    14's wheel 19 under Jacobi: a slip at twice a centre that has just come down, no runaway), and without that
    path the same inputs give another output. Seed 14's wheel 8 runs to the stop: the loop rings below about 6 m/s, its
    centre climbs, and below min_speed the output holds the lower of the centre and its recent mean. Seed 16's wheel 9
    (lambda* 0.106, k0 19): in the onset the network says 0.18-0.22, above 3 / k0 = 0.157, which bounds it. ``effect``:
    how far at least the output moves without the path (the hold's is small since the curvature prior keeps the
    centre from drifting before it: 0.0025; C and Python agree to 1e-5)."""
    from test_slip_estimator_fmu import FmuDriver, unzip

    from optislip.cosim.export import ensure_estimator_fmu
    from optislip.estimator.streaming import MLPEstimator

    case, t, sig = _recorded_bench_run(seed, wheel, seconds, coupling)
    fmu = ensure_estimator_fmu(fmi_version=version)
    params = {"mass": case.load_t * 1000.0, "inertia": case.inertia, "radius": case.radius,
              "brake_torque_continuous": True, "peak_tracking": True}
    d = FmuDriver(fmu, unzip(fmu, tmp_path), params)
    out = d.run(t, sig["v_meas"], sig["omega_meas"], sig["brake_torque"], sig["normal_force"])
    d.close()
    vehicle = Vehicle(mass=params["mass"], inertia=case.inertia, radius=case.radius)

    def reference():
        return MLPEstimator(vehicle=vehicle, peak_tracking=True, brake_torque_continuous=True).run_signals(
            t, sig["v_meas"], sig["omega_meas"], sig["brake_torque"], sig["normal_force"])

    py = reference()
    np.testing.assert_array_equal(out["status"], py["status"])
    assert np.abs(out["slip_opt_hat"] - py["slip_opt_hat"]).max() <= 1e-5
    monkeypatch.setattr(pt, *without)
    assert np.abs(reference()["slip_opt_hat"] - py["slip_opt_hat"]).max() > effect
