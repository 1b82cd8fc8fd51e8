/*
 * peak_tracking.h -- the optional peak tracker behind an estimator's output (parameter peak_tracking;
 * estimator/peak_tracking.py is the Python reference of exactly this, docs/contracts.md "Peak tracking").
 *
 * Why: a slip controller that tracks the estimate holds the slip still, and a window of pairs at one slip
 * cannot tell where the peak of a curve it was not trained on lies (Magic-Formula aircraft tyres: the network
 * settles at 0.6-0.9 lambda*); a set-point that follows the window instead keeps a 7 Hz limit cycle going. The
 * tracker makes the loop show the curve and reads the peak off it:
 *
 *   - probing: the output is c (1 + probe_amplitude sin(2 pi probe_frequency t)), so the controlled slip
 *     sweeps a few per cent either side of the centre c;
 *   - a local fit: pairs are averaged over blocks of TRACK_BLOCK (slip taken at the middle of each pair's
 *     interval, which cancels the correlation of the slip's and the friction's wheel-speed noise); the latest
 *     TRACK_POINTS blocks are fitted with a cubic in the log-slip u = ln(lambda / c) about the centre, with
 *     exponential forgetting (tracking_tau), a small ridge on the cubic term and, while a maximum is tracked, a
 *     prior on the curvature (TRACK_CURVATURE; the probe's own curvature is below the friction's noise). Tyre
 *     curves are close to symmetric about their peak in log-slip and skewed in slip, where a fit's maximum drifts
 *     towards the flat side of the peak (on the bench the centre sat 5-9 % above lambda*; in log-slip 0-3 %);
 *   - the centre moves (at most TRACK_RATE per second) to TRACK_BELOW_PEAK x the fitted maximum (1.5 % below the
 *     peak costs < 0.01 % of friction on a Magic-Formula or Burckhardt curve and keeps a plain PI loop, which
 *     swings either side of its set-point, off the falling side more often), clipped to the slips the data
 *     cover (mean +- TRACK_SPREAD_K sd, + TRACK_MARGIN); without a maximum, towards the rising side; until a
 *     first maximum is found (one above the onset's data is the ramp's extrapolation, no maximum), to
 *     max(network, floor) (the onset: a set-point below the peak builds the torque slowly), the floor onset_slip,
 *     and neither above TRACK_ONSET_STIFFNESS / k0, k0 the steepest mu / lambda of the onset's blocks up to
 *     TRACK_K0_MAXSLIP: a stiff curve peaks early, and a set-point far above its peak (the floor, or the network's
 *     partial-window guess) winds the integrator's controller up until the wheel runs away;
 *   - a surface change (TRACK_RESET_N points in a row off the fit by TRACK_RESET_TOL, or a persistent offset of
 *     TRACK_BIAS_TOL) restarts the fit and the centre follows the network until the refit finds a maximum; the
 *     first off points are held back meanwhile, since one point of a new surface fitted into the old surface's
 *     curve bends its maximum away; while the new fit is too young to test a point against (a short patch, then
 *     another surface), a point off the last one by TRACK_YOUNG_TOL in friction at about its slip restarts it too;
 *   - a runaway (a point beyond TRACK_RUNAWAY x the recent centre, or a locked wheel) means the centre is past
 *     the peak of the surface now under the wheel, on its unstable side, where a plain PI loop rings or locks the
 *     wheel: the centre drops by TRACK_BACKOFF at once, the fit restarts, the onset floor is given up, and until
 *     a maximum is refitted the centre only follows the network down (min(network, c)), TRACK_DOWN_FAST x as
 *     fast as it moves otherwise: following it up there restarts the limit cycle. The recent centre is the
 *     largest centre since the last backoff, forgotten by TRACK_RUNAWAY_MEMORY per point: a loop lags a centre
 *     that has just come down after a surface change, and that lag is no runaway;
 *   - below min_speed (no sample; the model's hold) the output is min(c, c low-passed over TRACK_HOLD_TAU), unprobed:
 *     as the speed falls the loop rings, and a centre fitted to a ringing loop drifts up the flat side of the peak.
 *
 * The model includes this after estimator_sampling.h; its ModelState needs the trk_* fields of tracker_reset, its
 * Variables peak_tracking, probe_amplitude, probe_frequency, tracking_tau, onset_slip, sample_period,
 * slip_opt_min, slip_opt_max.
 */
#ifndef OPTISLIP_PEAK_TRACKING_H
#define OPTISLIP_PEAK_TRACKING_H

#include <math.h>

#define TRACK_BLOCK 10          /* pairs averaged into one fitted point */
#define TRACK_POINTS 200        /* fitted points kept (2 s of blocks at 1 ms samples), hence tracking_tau <= 1 s */
#define TRACK_MIN_WEIGHT 5.0   /* fitted points (forgotten weight) before the fit is used */
#define TRACK_MIN_SLIP 0.005    /* points below this slip carry no curvature (free rolling): not fitted */
#define TRACK_SPREAD_K 1.5      /* the fitted maximum is clipped to mean +- K sd of the fitted log-slips ... */
#define TRACK_MARGIN 0.02       /* ... widened by this slip (relative to the centre) */
#define TRACK_RATE 2.0          /* 1/s: the most the centre moves per second */
#define TRACK_BELOW_PEAK 0.985  /* the centre sits this far below the fitted maximum: the stable side of a flat top */
#define TRACK_RESET_TOL 0.1     /* relative friction error of the fit that counts as a surface change ... */
#define TRACK_RESET_N 3         /* ... in this many consecutive points (1 + the size of trk_pend_l) */
#define TRACK_YOUNG_TOL 0.2     /* before the fit is usable: a point this far (relative) in friction from the last one ... */
#define TRACK_YOUNG_SLIP 0.1    /* ... at a slip within this (log) of it is another surface change: the fit restarts */
#define TRACK_BIAS_GAIN 0.1     /* per point: smoothing of the fit's relative error (each clipped to RESET_TOL) ... */
#define TRACK_BIAS_TOL 0.012    /* ... whose persistent offset beyond this is a surface change too */
#define TRACK_RIDGE 1e-4        /* ridge on the cubic coefficient, per unit weight */
#define TRACK_MIN_CENTRE 0.01   /* the fit's reference slip is at least this large */
#define TRACK_MU_LIMIT 1.3      /* a pair beyond this |mu| (a glitch; no tyre) or outside -0.05 < lambda < 1 is not fitted */
#define TRACK_RUNAWAY 2.0       /* a point at more than this x the centre: the wheel runs away past the peak ... */
#define TRACK_ONSET_STIFFNESS 3.0 /* before a first maximum the centre is at most this / k0, k0 the steepest mu / lambda of the onset ... */
#define TRACK_K0_MAXSLIP 0.03  /* ... among its blocks at slips up to this (the initial stiffness of the curve) */
#define TRACK_BACKOFF 0.8       /* ... so the centre drops by this factor (once per runaway), the fit restarts */
#define TRACK_RUNAWAY_MEMORY 0.95 /* per point: the centre a runaway is judged against forgets its recent maximum by this */
#define TRACK_HOLD_TAU 0.5      /* s: below min_speed the output holds min(centre, the centre low-passed over this) */
#define TRACK_DOWN_FAST 4.0     /* after a runaway, until a maximum is refitted, the centre comes down this x faster */
#define TRACK_DATA_WEIGHT 0.1   /* the fitted points of at least this weight span the data (the onset's tests below) */
#define TRACK_CURVATURE 0.2     /* a prior on the fit's curvature in log-slip: -this x the mean friction ... */
#define TRACK_CURVATURE_WEIGHT 4e-5 /* ... with this weight per unit weight of the points (the probe's u^4: ~5e-6) */

/* model.toml sizes the point buffers: they must hold TRACK_POINTS, the held-back points TRACK_RESET_N - 1 */
typedef char tracker_points_fit_the_state[sizeof(((ModelState *)0)->trk_pt_logl) == TRACK_POINTS * sizeof(double) ? 1 : -1];
typedef char tracker_pending_fit_the_state[sizeof(((ModelState *)0)->trk_pend_l) == (TRACK_RESET_N - 1) * sizeof(double) ? 1 : -1];

static void tracker_clear_fit(ModelState *s) {
    int i;
    s->trk_bias = 0.0;
    for (i = 0; i < 4; i++) s->trk_coef[i] = 0.0;
    s->trk_n = 0;
    s->trk_head = 0;
    s->trk_have_coef = false;
    s->trk_lmin = s->trk_lmax = 0.0;
}

/* Forget the slip of the previous pair and the block being summed (after an invalid output); the fit stays. */
static void tracker_interrupt(ModelState *s) {
    s->trk_have_c = false;
    s->trk_have_last = false;
    s->trk_n_acc = 0;
    s->trk_acc_l = s->trk_acc_m = 0.0;
}

/* A surface change or runaway: the fit starts anew, and the centre follows the network until a maximum is refitted. */
static void tracker_restart(ModelState *s) {
    tracker_clear_fit(s);
    s->trk_after_reset = true;
}

static void tracker_reset(ModelState *s) {
    int i;
    tracker_clear_fit(s);
    tracker_interrupt(s);
    for (i = 0; i < TRACK_POINTS; i++) s->trk_pt_logl[i] = s->trk_pt_m[i] = 0.0;
    for (i = 0; i < TRACK_RESET_N - 1; i++) s->trk_pend_l[i] = s->trk_pend_m[i] = 0.0;
    s->trk_fit_logref = 0.0;
    s->trk_c = 0.0;
    s->trk_fitted = false;
    s->trk_after_reset = false;
    s->trk_bad = 0;
    s->trk_lam_last = 0.0;
    s->trk_runaway = false;
    s->trk_down_only = false;
    s->trk_k0 = 0.0;
    s->trk_c_hi = 0.0;
    s->trk_c_slow = 0.0;
}

/* The wheel runs away past the peak (or locks): back the centre off once per episode and restart the fit. */
static void tracker_runaway(const Variables *v, ModelState *s) {
    if (s->trk_runaway || !s->trk_have_c) return;
    s->trk_runaway = true;
    s->trk_fitted = true; /* the onset is over: onset_slip was too high for this surface */
    s->trk_c = s->trk_c * TRACK_BACKOFF < v->slip_opt_min ? v->slip_opt_min : s->trk_c * TRACK_BACKOFF;
    s->trk_c_hi = s->trk_c; /* a backoff is the runaway's answer: the next one is judged from here */
    tracker_restart(s);
    s->trk_bad = 0;
    s->trk_down_only = true;
}

/* A locked pair: back off (as a runaway, once per episode); the block being summed and the last slip are dropped. */
static void tracker_lock(const Variables *v, ModelState *s) {
    tracker_runaway(v, s);
    s->trk_have_last = false;
    s->trk_n_acc = 0;
    s->trk_acc_l = s->trk_acc_m = 0.0;
}

static double tracker_predict(const ModelState *s, double u) {
    return s->trk_coef[0] + u * (s->trk_coef[1] + u * (s->trk_coef[2] + u * s->trk_coef[3]));
}

/* A x = y for 4x4 A (Gaussian elimination, partial pivoting); false if singular. A and y are overwritten. */
static bool tracker_solve4(double A[4][4], double y[4], double x[4]) {
    int col, row, k;
    for (col = 0; col < 4; col++) {
        int piv = col;
        for (row = col + 1; row < 4; row++)
            if (fabs(A[row][col]) > fabs(A[piv][col])) piv = row;
        if (!(fabs(A[piv][col]) > 1e-300)) return false;
        if (piv != col) {
            double tmp;
            for (k = 0; k < 4; k++) { tmp = A[col][k]; A[col][k] = A[piv][k]; A[piv][k] = tmp; }
            tmp = y[col]; y[col] = y[piv]; y[piv] = tmp;
        }
        for (row = col + 1; row < 4; row++) {
            const double f = A[row][col] / A[col][col];
            for (k = col; k < 4; k++) A[row][k] -= f * A[col][k];
            y[row] -= f * y[col];
        }
    }
    for (row = 3; row >= 0; row--) {
        double acc = y[row];
        for (k = row + 1; k < 4; k++) acc -= A[row][k] * x[k];
        x[row] = acc / A[row][row];
    }
    return true;
}

static void tracker_push(ModelState *s, double l, double m) {
    s->trk_pt_logl[s->trk_head] = log(l);
    s->trk_pt_m[s->trk_head] = m;
    s->trk_head = (s->trk_head + 1) % TRACK_POINTS;
    if (s->trk_n < TRACK_POINTS) s->trk_n++;
}

static double tracker_clip(const Variables *v, double lam) {
    if (lam < v->slip_opt_min) return v->slip_opt_min;
    if (lam > v->slip_opt_max) return v->slip_opt_max;
    return lam;
}

/* One fitted point (block means l, m) with the network's estimate hat: moves the centre. */
static void tracker_block(const Variables *v, ModelState *s, double l, double m, double hat) {
    const double g = exp(-v->sample_period * TRACK_BLOCK / v->tracking_tau);
    double target, ref, logref, r_now = 0.0;
    int i, j, k;
    /* judged against the recent centre: a loop lags a centre that has just come down (after a surface change) */
    s->trk_c_hi = s->trk_c > s->trk_c_hi * TRACK_RUNAWAY_MEMORY ? s->trk_c : s->trk_c_hi * TRACK_RUNAWAY_MEMORY;
    if (s->trk_have_c && l > TRACK_RUNAWAY * (s->trk_c_hi > TRACK_MIN_CENTRE ? s->trk_c_hi : TRACK_MIN_CENTRE)) {
        tracker_runaway(v, s);
        return; /* not fitted: one point far out on the falling side would bend the cubic */
    }
    if (s->trk_have_c && l < 0.5 * (1.0 + TRACK_RUNAWAY) * s->trk_c) s->trk_runaway = false;
    /* a surface change: the fit no longer predicts the friction (in the onset only where it saw data: its
     * fit of the ramp is extrapolated beyond them) */
    if (s->trk_have_coef && l >= TRACK_MIN_SLIP
        && (s->trk_fitted || (log(l) >= s->trk_lmin && log(l) <= s->trk_lmax))) {
        const double pred = tracker_predict(s, log(l) - s->trk_fit_logref);
        const double scale = fabs(pred) > 0.1 ? fabs(pred) : 0.1;
        const double r = (m - pred) / scale;
        r_now = r;
        s->trk_bias += TRACK_BIAS_GAIN * ((r > TRACK_RESET_TOL ? TRACK_RESET_TOL : r < -TRACK_RESET_TOL ? -TRACK_RESET_TOL : r) - s->trk_bias);
        if (fabs(s->trk_bias) > TRACK_BIAS_TOL) { /* a new surface with about the old one's friction here */
            tracker_restart(s);
            s->trk_bad = 0;
        } else if (fabs(m - pred) > TRACK_RESET_TOL * scale) {
            if (s->trk_bad + 1 < TRACK_RESET_N && s->trk_have_c) { /* held back, and the centre with it */
                s->trk_pend_l[s->trk_bad] = l;
                s->trk_pend_m[s->trk_bad] = m;
                s->trk_bad++;
                return;
            }
            tracker_restart(s); /* the new surface: its first points start the new fit */
        }
        for (i = 0; i < s->trk_bad; i++) tracker_push(s, s->trk_pend_l[i], s->trk_pend_m[i]);
        s->trk_bad = 0;
    }
    if (!s->trk_have_coef && s->trk_n > 0 && l >= TRACK_MIN_SLIP) { /* a fit too young to test: compare the last point */
        const int prev = (s->trk_head - 1 + TRACK_POINTS) % TRACK_POINTS;
        const double pm = s->trk_pt_m[prev];
        if (fabs(log(l) - s->trk_pt_logl[prev]) < TRACK_YOUNG_SLIP && fabs(m - pm) > TRACK_YOUNG_TOL * (fabs(pm) > 0.1 ? fabs(pm) : 0.1)) {
            tracker_restart(s);
        }
    }
    if (l >= TRACK_MIN_SLIP) tracker_push(s, l, m);
    if (!s->trk_fitted && l >= TRACK_MIN_SLIP && l <= TRACK_K0_MAXSLIP && m / l > s->trk_k0) s->trk_k0 = m / l;
    if (!s->trk_fitted) { /* a stiff curve peaks early: a set-point above its peak winds the controller up */
        target = hat > v->onset_slip ? hat : v->onset_slip;
        if (s->trk_k0 > 0.0 && target > TRACK_ONSET_STIFFNESS / s->trk_k0) target = TRACK_ONSET_STIFFNESS / s->trk_k0;
    } else if (s->trk_after_reset && s->trk_have_c && s->trk_down_only) target = hat < s->trk_c ? hat : s->trk_c;
    else target = hat;
    ref = s->trk_have_c ? s->trk_c : target;
    logref = log(ref < TRACK_MIN_CENTRE ? TRACK_MIN_CENTRE : ref);
    if (s->trk_n > 0) {
        /* the fit about the centre, newest point first, each weighted by its age */
        double A[4][4], y[4], x[4], wsum = 0.0, m1 = 0.0, m2 = 0.0, age = 1.0, umin = 1e300, umax = -1e300;
        for (i = 0; i < 4; i++) {
            y[i] = 0.0;
            for (j = 0; j < 4; j++) A[i][j] = 0.0;
        }
        for (k = 0; k < s->trk_n; k++) { /* newest first */
            const int idx = (s->trk_head - 1 - k + TRACK_POINTS) % TRACK_POINTS;
            const double u = s->trk_pt_logl[idx] - logref, w = age;
            const double phi[4] = {1.0, u, u * u, u * u * u};
            for (i = 0; i < 4; i++) {
                for (j = 0; j < 4; j++) A[i][j] += w * phi[i] * phi[j];
                y[i] += w * phi[i] * s->trk_pt_m[idx];
            }
            wsum += w;
            m1 += w * u;
            m2 += w * u * u;
            if (w >= TRACK_DATA_WEIGHT) {
                if (u < umin) umin = u;
                if (u > umax) umax = u;
            }
            age *= g;
        }
        if (wsum >= TRACK_MIN_WEIGHT) {
            const double mean = m1 / wsum;
            const double var = m2 / wsum - mean * mean;
            const double sd = var > 0.0 ? sqrt(var) : 0.0;
            const double margin = TRACK_MARGIN / exp(logref);
            const double lo = mean - TRACK_SPREAD_K * sd - margin;
            double hi = mean + TRACK_SPREAD_K * sd + margin;
            if (!s->trk_fitted && hi > umax + margin) hi = umax + margin; /* the onset: nothing above its data */
            for (i = 0; i < 4; i++) A[i][i] += 1e-12 * wsum;
            A[3][3] += TRACK_RIDGE * wsum;
            if (s->trk_fitted && !s->trk_after_reset && fabs(r_now) < 0.5 * TRACK_RESET_TOL) {
                /* tracking a maximum, the points span little more than the probe, whose curvature is lost in the
                 * friction's noise: without a prior the maximum wanders to the edges of the data. Not while the
                 * newest point is off the fit (a new surface may be starting: the fit must be free to bend) */
                A[2][2] += TRACK_CURVATURE_WEIGHT * wsum;
                y[2] -= TRACK_CURVATURE_WEIGHT * TRACK_CURVATURE * y[0];
            }
            if (tracker_solve4(A, y, x)) {
                const double c1 = x[1], c2 = x[2], c3 = x[3];
                double best = 0.0;
                bool have_max = false;
                for (i = 0; i < 4; i++) s->trk_coef[i] = x[i];
                s->trk_fit_logref = logref;
                s->trk_have_coef = true;
                s->trk_lmin = logref + umin - margin;
                s->trk_lmax = logref + umax + margin;
                /* the maxima among the stationary points of c0 + c1 u + c2 u^2 + c3 u^3, nearest the data's mean */
                if (fabs(c3) > 1e-12) {
                    const double disc = 4.0 * c2 * c2 - 12.0 * c3 * c1;
                    if (disc >= 0.0) {
                        const double sq = sqrt(disc);
                        const double roots[2] = {(-2.0 * c2 + sq) / (6.0 * c3), (-2.0 * c2 - sq) / (6.0 * c3)};
                        for (i = 0; i < 2; i++)
                            if (2.0 * c2 + 6.0 * c3 * roots[i] < 0.0 && (!have_max || fabs(roots[i] - mean) < fabs(best - mean))) {
                                best = roots[i];
                                have_max = true;
                            }
                    }
                } else if (c2 < -1e-12) {
                    best = -c1 / (2.0 * c2);
                    have_max = true;
                }
                /* in the onset a maximum above the data is the ramp's extrapolation, not the curve's peak */
                if (have_max && !s->trk_fitted && best > hi) have_max = false;
                if (have_max) {
                    if (best < lo) best = lo;
                    if (best > hi) best = hi;
                    target = TRACK_BELOW_PEAK * exp(logref + best);
                    s->trk_fitted = true;
                    s->trk_after_reset = false;
                    s->trk_down_only = false;
                } else {
                    const double slope = c1 + 2.0 * c2 * mean + 3.0 * c3 * mean * mean;
                    const double edge = exp(logref + (slope > 0.0 ? hi : lo));
                    target = slope > 0.0 ? (edge > target ? edge : target) : (edge < target ? edge : target);
                }
            }
        }
    }
    target = tracker_clip(v, target);
    if (!s->trk_have_c) {
        s->trk_c = target;
        s->trk_have_c = true;
    } else {
        const double step = TRACK_RATE * v->sample_period * TRACK_BLOCK;
        const double down = s->trk_down_only ? TRACK_DOWN_FAST * step : step; /* past the peak: come down quickly */
        double d = target - s->trk_c;
        if (d > step) d = step;
        if (d < -down) d = -down;
        s->trk_c += d;
    }
    s->trk_c_slow = s->trk_c_slow > 0.0 ? s->trk_c_slow + (1.0 - exp(-v->sample_period * TRACK_BLOCK / TRACK_HOLD_TAU)) * (s->trk_c - s->trk_c_slow) : s->trk_c;
}

/* The output below min_speed (only while trk_have_c): the lower of the centre and its recent mean, unprobed. */
static double tracker_held(const ModelState *s) {
    return s->trk_c < s->trk_c_slow ? s->trk_c : s->trk_c_slow;
}

/* A valid pair (lam, mu) at sample time t with the network's estimate hat: the tracked output. */
static double tracker_pair(const Variables *v, ModelState *s, double lam, double mu, double hat, double t) {
    double lam_mid;
    if (!(lam > -0.05 && lam < 1.0 && fabs(mu) <= TRACK_MU_LIMIT)) { /* a glitch: not fitted, the output goes on */
        s->trk_have_last = false;
        if (!s->trk_have_c) return hat;
        return tracker_clip(v, s->trk_c * (1.0 + v->probe_amplitude * sin(2.0 * 3.14159265358979323846 * v->probe_frequency * t)));
    }
    lam_mid = s->trk_have_last ? 0.5 * (lam + s->trk_lam_last) : lam;
    s->trk_lam_last = lam;
    s->trk_have_last = true;
    s->trk_acc_l += lam_mid;
    s->trk_acc_m += mu;
    s->trk_n_acc++;
    if (s->trk_n_acc >= TRACK_BLOCK || !s->trk_have_c) {
        const double l = s->trk_acc_l / s->trk_n_acc, m = s->trk_acc_m / s->trk_n_acc;
        s->trk_n_acc = 0;
        s->trk_acc_l = s->trk_acc_m = 0.0;
        tracker_block(v, s, l, m, hat);
    }
    return tracker_clip(v, s->trk_c * (1.0 + v->probe_amplitude * sin(2.0 * 3.14159265358979323846 * v->probe_frequency * t)));
}

#endif
