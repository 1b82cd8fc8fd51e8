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
 * Plausibility (estimator_common/plausibility.h): a locked pair is not entered and the last valid estimate is
 * held; an implausible or inconsistent pair (judged on medians with the window's latest pairs) invalidates the
 * estimate while it is in the window (as the old envelope check did); a persistent one latches the fault.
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
#include "plausibility.h"
#include "peak_tracking.h"


#ifndef EST_MIN_WINDOW_PAIRS
#define EST_MIN_WINDOW_PAIRS EST_WINDOW_PAIRS
#endif
#if EST_MIN_WINDOW_PAIRS < 1 || EST_MIN_WINDOW_PAIRS > EST_WINDOW_PAIRS
#error "EST_MIN_WINDOW_PAIRS must lie in 1 .. EST_WINDOW_PAIRS"
#endif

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
    plausibility_reset(s);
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
        fall_back(inst, t, STATUS_IMPLAUSIBLE_FRICTION);
    }
}

static ModelStatus take_sample(ModelInstance *inst, double t) {
    Variables *v = model_variables(inst);
    ModelState *s = model_state(inst);
    double lam = 0.0, mu = 0.0;
    int blocked_status = STATUS_ESTIMATING;
    switch (invert_sample(inst, t, &lam, &mu)) {
    case SAMPLE_INVALID:
        tracker_interrupt(s);
        return MODEL_WARNING;
    case SAMPLE_HELD: /* tracking: the centre's hold, unprobed (peak_tracking.h) */
        if (v->peak_tracking && s->trk_have_c) v->slip_opt_hat = tracker_held(s);
        return MODEL_OK;
    case SAMPLE_FIRST: /* slip_opt_hat and valid held: they change with the next pair */
        return MODEL_OK;
    case SAMPLE_PAIR:
        break;
    }
    {
        const int cls = plausibility_class(lam, mu, s->mu_torque, s->window_lam, s->window_mu, s->head, s->fill,
                                           EST_WINDOW_PAIRS);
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
        plausibility_note(inst, s, t, cls, lam, mu, EST_WINDOW_PAIRS, v->fallback_slip_opt); /* invalid until it has left the window */
    }
    s->window_lam[s->head] = lam;
    s->window_mu[s->head] = mu;
    s->head = (s->head + 1) % EST_WINDOW_PAIRS;
    if (s->fill < EST_WINDOW_PAIRS) s->fill++;
    v->window_fill = s->fill;
    if (plausibility_blocked(s, &blocked_status)) {
        fall_back(inst, t, blocked_status);
    } else if (s->fill < EST_MIN_WINDOW_PAIRS) {
        fall_back(inst, t, STATUS_FILLING);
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
    {
        const char *problem = plausibility_state_problem(s, EST_WINDOW_PAIRS);
        if (problem) return problem;
    }
    if (s->trk_n_acc < 0 || s->trk_n_acc >= TRACK_BLOCK) return "peak tracker block count outside 0..TRACK_BLOCK-1";
    if (s->trk_bad < 0 || s->trk_bad >= TRACK_RESET_N) return "peak tracker misfit count outside 0..TRACK_RESET_N-1";
    if (s->trk_n < 0 || s->trk_n > TRACK_POINTS) return "peak tracker point count outside 0..TRACK_POINTS";
    if (s->trk_head < 0 || s->trk_head >= TRACK_POINTS) return "peak tracker point head outside 0..TRACK_POINTS-1";
    if (s->trk_n < TRACK_POINTS && s->trk_head != s->trk_n) return "peak tracker point head differs from its count";
    if (s->trk_have_coef && !isfinite(s->trk_fit_logref)) return "peak tracker fit reference not finite";
    if (s->trk_have_c && !isfinite(s->trk_c)) return "peak tracker centre not finite";
    return NULL;
}
