/*
 * slip_estimator -- the data-driven optimal-slip estimator of Crocetti et al. as a co-simulation model.
 *
 * At each sample (docs/contracts.md "Estimator FMU interface"; estimator/inversion.py is the Python
 * reference of exactly this):
 *   lambda = (v - r omega) / v,  mu = (J domega/dt + mean Tw) / (r M g)
 * and the pair goes into a window of the last P pairs; once it holds EST_MIN_WINDOW_PAIRS pairs (P, unless
 * the model was trained on partial windows) the generated MLP (network.h, from the ONNX file) maps
 * x = (lambda_1, mu_1, ..., lambda_P, mu_P), oldest first, to the optimal slip; a partial window is padded
 * at its old end with copies of its oldest pair. estimator_config.h (written by cosim/export.py) gives P,
 * the minimum fill and the training envelope (documented; the FMU checks physical plausibility instead).
 *
 * Plausibility (estimator/inversion.py classify_pair is the Python reference): a pair is
 *   locked        lambda >= LOCK_SLIP: every locked pair is (1, Tw/(r N)) whatever the surface, so it is not
 *                 entered; the last valid estimate is held;
 * and, judged on the medians (lambda_bar, mu_bar) over this pair and the PLAUSIBILITY_PAIRS - 1 window pairs before
 * it (a single pair's mu carries J times the differentiated wheel-speed noise, which on a noisy encoder crosses
 * MU_MAX or MU_FREE every few hundred pairs, and one glitch or the step into and out of a lock gives one huge
 * value: neither moves a median, while a wrong parameter moves them all),
 *   implausible   mu_bar > MU_MAX (no tyre), or mu_bar < MU_BRAKING_MIN while braking (mu_torque > MU_TORQUE_BRAKING):
 *                 wrong mass, inertia, radius or normal_force;
 *   inconsistent  lambda_bar < -SLIP_NOISE (an unpowered wheel never turns faster than the ground), or
 *                 lambda_bar > SLIP_NOISE while no friction force acts (|mu_bar| < MU_FREE): radius wrong.
 * A bad pair invalidates the estimate while it is in the window (as the old envelope check did). A fault score
 * (+FAULT_HIT per bad pair, -1 per plausible pair, floor 0) reaching FAULT_LATCH latches the reason (a
 * parameter error: 5 bad pairs in a row, or more than 1 in 11 for long) until reset: the output stays at the
 * fallback. Isolated noisy pairs never latch.
 *
 * Sampling: a sample is due at the first communication point t >= n Ts (n = 0, 1, ...). It is taken by
 * the first model_calculate_outputs after the importer set inputs at that point, or at the start of
 * model_do_step, whichever comes first. The framework also calls model_calculate_outputs right after
 * exitInitializationMode and after every step, before the importer had a chance to set the inputs of
 * the new point; `fresh_point` marks that call so it never samples stale inputs.
 */
#include <math.h>

#include "model.h"
#include "network.h"
#include "estimator_config.h"
#include "estimator_sampling.h"
#include "peak_tracking.h"


#ifndef EST_MIN_WINDOW_PAIRS
#define EST_MIN_WINDOW_PAIRS EST_WINDOW_PAIRS
#endif
#if EST_MIN_WINDOW_PAIRS < 1 || EST_MIN_WINDOW_PAIRS > EST_WINDOW_PAIRS
#error "EST_MIN_WINDOW_PAIRS must lie in 1 .. EST_WINDOW_PAIRS"
#endif

#define LOCK_SLIP 0.98
#define MU_MAX 1.3
#define MU_BRAKING_MIN (-0.1)
#define MU_TORQUE_BRAKING 0.02
#define SLIP_NOISE 0.05
#define MU_FREE 0.01
#define PLAUSIBILITY_PAIRS 10 /* pairs (this one and the window's latest) whose medians are judged */
#define FAULT_HIT 10   /* fault score added per bad pair */
#define FAULT_LATCH 50 /* score that latches the fault: 5 bad pairs in a row, or a bad rate above 1/11 */

#define WINDOW_CAPACITY ((int)(sizeof(((ModelState *)0)->window_lam) / sizeof(double)))

#if NETWORK_INPUTS != 2 * EST_WINDOW_PAIRS
#error "network.h and estimator_config.h disagree on the window: NETWORK_INPUTS must be 2 * EST_WINDOW_PAIRS"
#endif
#if NETWORK_OUTPUTS != 1
#error "the estimator network must have exactly one output (the optimal slip)"
#endif

/* compile-time check: the window fits the ring buffers of ModelState (model.toml, size of window_lam) */
typedef char window_fits_in_state[(EST_WINDOW_PAIRS <= WINDOW_CAPACITY) ? 1 : -1];

void model_reset(ModelInstance *inst) {
    ModelState *s = model_state(inst);
    Variables *v = model_variables(inst);
    int i;
    reset_sampling(v, s);
    s->head = 0;
    s->fill = 0;
    s->bad_left = 0;
    s->bad_status = STATUS_ESTIMATING;
    s->bad_run = 0;
    s->fault = STATUS_ESTIMATING;
    s->have_hat = false;
    s->last_hat = v->fallback_slip_opt;
    v->status = STATUS_FILLING;
    for (i = 0; i < WINDOW_CAPACITY; i++) {
        s->window_lam[i] = 0.0;
        s->window_mu[i] = 0.0;
    }
    v->slip_opt_hat = v->fallback_slip_opt;
    v->valid = false;
    tracker_reset(s);
    s->trk_load_warned = false;
}

ModelStatus model_initialize(ModelInstance *inst) {
    if (!output_range_valid(inst)) return MODEL_ERROR;
    model_reset(inst);
    /* the framework's calculate right after initialization must not take the t0 sample */
    model_state(inst)->fresh_point = true;
    return MODEL_OK;
}

/* Median of x[0..n-1] (n >= 1; sorted in place, insertion sort: n <= PLAUSIBILITY_PAIRS). */
static double median_of(double *x, int n) {
    int i, j;
    for (i = 1; i < n; i++) {
        const double key = x[i];
        for (j = i - 1; j >= 0 && x[j] > key; j--) x[j + 1] = x[j];
        x[j + 1] = key;
    }
    return n % 2 ? x[n / 2] : 0.5 * (x[n / 2 - 1] + x[n / 2]);
}

/* The plausibility class of a new pair (STATUS_ESTIMATING: plausible); mu_torque = Tw / (r N) of the pair. The
 * lock is judged on the pair, the rest on the medians over it and the window's latest PLAUSIBILITY_PAIRS - 1
 * pairs. */
static int classify_pair(const ModelState *s, double lam, double mu, double mu_torque) {
    const int earlier = s->fill < PLAUSIBILITY_PAIRS - 1 ? s->fill : PLAUSIBILITY_PAIRS - 1;
    double lams[PLAUSIBILITY_PAIRS], mus[PLAUSIBILITY_PAIRS];
    int i;
    if (lam >= LOCK_SLIP) return STATUS_WHEEL_LOCKED;
    lams[0] = lam;
    mus[0] = mu;
    for (i = 0; i < earlier; i++) { /* before the ring is full head == fill, so this reads 0 .. fill-1 */
        const int j = (s->head - 1 - i + EST_WINDOW_PAIRS) % EST_WINDOW_PAIRS;
        lams[i + 1] = s->window_lam[j];
        mus[i + 1] = s->window_mu[j];
    }
    lam = median_of(lams, earlier + 1);
    mu = median_of(mus, earlier + 1);
    if (mu > MU_MAX || (mu < MU_BRAKING_MIN && mu_torque > MU_TORQUE_BRAKING)) return STATUS_IMPLAUSIBLE_FRICTION;
    /* an unpowered wheel never turns faster than the ground, and one that transmits no friction force
     * rolls freely: otherwise the radius (or a speed signal) is wrong */
    if (lam < -SLIP_NOISE || (lam > SLIP_NOISE && fabs(mu) < MU_FREE)) return STATUS_SLIP_INCONSISTENT;
    return STATUS_ESTIMATING;
}

/* Whether a full window's slips all lie within hold_slip_spread: its slope features are then float round-off
 * (open loop at a constant torque settles at one slip), so the last estimate is worth more than a new one. */
static bool window_static(const Variables *v, const ModelState *s) {
    double lo, hi;
    int i;
    if (!(v->hold_slip_spread > 0.0) || s->fill < EST_WINDOW_PAIRS || !s->have_hat) return false;
    lo = hi = s->window_lam[0];
    for (i = 1; i < EST_WINDOW_PAIRS; i++) {
        if (s->window_lam[i] < lo) lo = s->window_lam[i];
        if (s->window_lam[i] > hi) hi = s->window_lam[i];
    }
    return hi - lo < v->hold_slip_spread;
}

/* The window holds at least EST_MIN_WINDOW_PAIRS pairs: run the network on it (oldest pair first; the
 * positions a partial window lacks hold its oldest pair) and set the outputs. */
static void estimate(ModelInstance *inst, double t) {
    Variables *v = model_variables(inst);
    ModelState *s = model_state(inst);
    network_real_t x[NETWORK_INPUTS], y[NETWORK_OUTPUTS];
    /* until the ring is full its pairs sit at 0 .. fill-1 (oldest at 0); then head is the oldest */
    const int oldest = s->fill < EST_WINDOW_PAIRS ? 0 : s->head;
    const int missing = EST_WINDOW_PAIRS - s->fill;
    int i;
    if (window_static(v, s)) {
        v->slip_opt_hat = s->last_hat;
        set_validity(inst, t, true, s->step_warned ? STATUS_STEP_TOO_LONG : STATUS_HELD_STATIC);
        return;
    }
    for (i = 0; i < EST_WINDOW_PAIRS; i++) {
        int j = (oldest + (i < missing ? 0 : i - missing)) % EST_WINDOW_PAIRS;
        x[2 * i] = (network_real_t)s->window_lam[j];
        x[2 * i + 1] = (network_real_t)s->window_mu[j];
    }
    network_forward(x, y);
    if (isfinite((double)y[0])) {
        double lam_opt = (double)y[0];
        if (lam_opt < v->slip_opt_min) lam_opt = v->slip_opt_min;
        if (lam_opt > v->slip_opt_max) lam_opt = v->slip_opt_max;
        if (v->output_tau > 0.0 && s->have_hat) /* low-pass over samples: a jittery set-point excites a delayed loop */
            lam_opt = s->last_hat + v->sample_period / (v->output_tau + v->sample_period) * (lam_opt - s->last_hat);
        v->slip_opt_hat = lam_opt;
        s->last_hat = lam_opt;
        s->have_hat = true;
        set_validity(inst, t, true, s->step_warned ? STATUS_STEP_TOO_LONG : STATUS_ESTIMATING);
    } else {
        v->slip_opt_hat = v->fallback_slip_opt;
        set_validity(inst, t, false, STATUS_IMPLAUSIBLE_FRICTION);
    }
}

static ModelStatus take_sample(ModelInstance *inst, double t) {
    Variables *v = model_variables(inst);
    ModelState *s = model_state(inst);
    double lam = 0.0, mu = 0.0;
    switch (invert_sample(inst, t, &lam, &mu)) {
    case SAMPLE_INVALID:
        tracker_interrupt(s);
        return MODEL_WARNING;
    case SAMPLE_HELD:
    case SAMPLE_FIRST: /* slip_opt_hat and valid held: they change with the next pair */
        return MODEL_OK;
    case SAMPLE_PAIR:
        break;
    }
    {
        const int cls = classify_pair(s, lam, mu, s->mu_torque);
        if (cls == STATUS_WHEEL_LOCKED) { /* no information on lambda*: hold, keep the window as it is */
            v->slip_opt_hat = s->have_hat ? s->last_hat : v->fallback_slip_opt;
            if (v->peak_tracking) {
                tracker_lock(v, s);
                if (s->trk_have_c) v->slip_opt_hat = s->trk_c; /* the tracked centre, backed off and unprobed */
            }
            set_validity(inst, t, false, s->fault != STATUS_ESTIMATING ? s->fault : STATUS_WHEEL_LOCKED);
            if (s->fault != STATUS_ESTIMATING) v->slip_opt_hat = v->fallback_slip_opt;
            return MODEL_OK;
        }
        if (cls != STATUS_ESTIMATING) {
            s->bad_left = EST_WINDOW_PAIRS; /* invalid until this pair has left the window */
            s->bad_status = cls;
            if (s->bad_run < FAULT_LATCH) s->bad_run += FAULT_HIT;
            if (s->bad_run >= FAULT_LATCH && s->fault == STATUS_ESTIMATING) {
                s->fault = cls;
                model_log_warning(inst, "t = %.6g s: implausible (slip, friction) pairs persist, the latest (%g, %g): "
                                  "%s; the output stays at fallback_slip_opt = %g until reset", t, lam, mu,
                                  status_text(cls), v->fallback_slip_opt);
            }
        } else {
            if (s->bad_run > 0) s->bad_run--;
            if (s->bad_left > 0) s->bad_left--;
        }
    }
    s->window_lam[s->head] = lam;
    s->window_mu[s->head] = mu;
    s->head = (s->head + 1) % EST_WINDOW_PAIRS;
    if (s->fill < EST_WINDOW_PAIRS) s->fill++;
    v->window_fill = s->fill;
    if (s->fault != STATUS_ESTIMATING || s->bad_left > 0) {
        v->slip_opt_hat = v->fallback_slip_opt;
        set_validity(inst, t, false, s->fault != STATUS_ESTIMATING ? s->fault : s->bad_status);
    } else if (s->fill < EST_MIN_WINDOW_PAIRS) {
        v->slip_opt_hat = v->fallback_slip_opt;
        set_validity(inst, t, false, STATUS_FILLING);
    } else {
        estimate(inst, t);
    }
    if (v->peak_tracking) {
        if (!(v->normal_force > 0.0)) { /* not connected: a varying load would read as friction moving with the slip */
            if (!s->trk_load_warned) {
                s->trk_load_warned = true;
                model_log_warning(inst, "t = %.6g s: peak_tracking needs the wheel's load: normal_force is not "
                                  "connected, so the network's estimate is output untracked", t);
            }
            tracker_interrupt(s);
        } else if (v->valid) {
            v->slip_opt_hat = tracker_pair(v, s, lam, mu, v->slip_opt_hat, t);
        } else {
            tracker_interrupt(s);
        }
    }
    return MODEL_OK;
}

const char *model_state_problem(const Variables *v, const ModelState *s) {
    (void)v;
    if (s->head < 0 || s->head >= EST_WINDOW_PAIRS) return "window head outside 0..P-1";
    if (s->fill < 0 || s->fill > EST_WINDOW_PAIRS) return "window fill outside 0..P";
    if (s->fill < EST_WINDOW_PAIRS && s->head != s->fill) return "window head differs from fill before the window is full";
    if (s->bad_left < 0 || s->bad_left > EST_WINDOW_PAIRS) return "bad_left outside 0..P";
    if (s->bad_run < 0 || s->bad_run > FAULT_LATCH + FAULT_HIT) return "fault score outside its range";
    if (s->fault < STATUS_ESTIMATING || s->fault > STATUS_HELD_STATIC) return "fault status outside the enumeration";
    if (s->bad_status < STATUS_ESTIMATING || s->bad_status > STATUS_HELD_STATIC) return "bad status outside the enumeration";
    if (s->trk_n_acc < 0 || s->trk_n_acc >= TRACK_BLOCK) return "peak tracker block count outside 0..TRACK_BLOCK-1";
    if (s->trk_bad < 0 || s->trk_bad >= TRACK_RESET_N) return "peak tracker misfit count outside 0..TRACK_RESET_N-1";
    if (s->trk_n < 0 || s->trk_n > TRACK_POINTS) return "peak tracker point count outside 0..TRACK_POINTS";
    if (s->trk_head < 0 || s->trk_head >= TRACK_POINTS) return "peak tracker point head outside 0..TRACK_POINTS-1";
    if (s->trk_n < TRACK_POINTS && s->trk_head != s->trk_n) return "peak tracker point head differs from its count";
    if (s->trk_have_coef && !isfinite(s->trk_fit_logref)) return "peak tracker fit reference not finite";
    if (s->trk_have_c && !isfinite(s->trk_c)) return "peak tracker centre not finite";
    return NULL;
}
