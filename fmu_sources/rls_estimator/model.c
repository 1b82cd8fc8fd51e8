/*
 * rls_estimator -- the RLS optimal-slip baseline (de Castro et al. 2011/2012, reconstructed in
 * algorithms.md §3.2-§3.3) behind the estimator FMU interface of docs/contracts.md.
 *
 * Sampling and model inversion are those of slip_estimator (the same rules; estimator/inversion.py is the
 * Python reference of both). Each pair (lambda, mu) updates the linear parameterisation
 *   mu(lambda) ~ theta . phi(lambda),  phi = [1 - exp(-a1 lambda), 1 - exp(-a2 lambda), lambda]
 * by exponentially weighted RLS, in exactly the order of estimator/rls.py (its docstring lists the steps);
 * the first maximiser of the fitted curve on the grid 0.020, 0.021, ..., 0.300 is the new peak and the
 * estimate moves towards it by at most rate_limit * sample_period.
 *
 * Plausibility (estimator_common/plausibility.h, as slip_estimator): a locked pair does not update the fit and the
 * estimate is held; an implausible or inconsistent pair (judged on medians with the latest non-locked pairs) does not
 * update it and blocks the estimate (fallback_slip_opt, valid false) while it is among the judged pairs; a
 * persistent one latches the fault until reset.
 */
#include <math.h>

#include "model.h"
#include "estimator_sampling.h"
#include "plausibility.h"

#define GRID_LO 0.02
#define GRID_STEP 0.001
#define GRID_N 281 /* 0.020 ... 0.300 */
/* the grid tables of ModelState (model.toml, size of grid_phi1/2) hold exactly the grid */
typedef char grid_tables_fit[(sizeof(((ModelState *)0)->grid_phi1) == GRID_N * sizeof(double)) ? 1 : -1];
#define TWO_PI 6.283185307179586476925286766559
#define PLAUS_RING ((int)(sizeof(((ModelState *)0)->plaus_lam) / sizeof(double)))
/* the ring of ModelState (model.toml, size of plaus_lam) holds the pairs judged with a new one */
typedef char plausibility_ring_fits[(PLAUS_RING == PLAUSIBILITY_PAIRS - 1) ? 1 : -1];

static double clip_output(const Variables *v, double value) {
    if (!isfinite(value)) return v->fallback_slip_opt;
    if (value < v->slip_opt_min) value = v->slip_opt_min;
    if (value > v->slip_opt_max) value = v->slip_opt_max;
    return value;
}

void model_reset(ModelInstance *inst) {
    ModelState *s = model_state(inst);
    Variables *v = model_variables(inst);
    int i;
    reset_sampling(v, s);
    s->theta[0] = v->theta0_1;
    s->theta[1] = v->theta0_2;
    s->theta[2] = v->theta0_3;
    for (i = 0; i < 9; i++) s->P[i] = (i % 4 == 0) ? v->p0 : 0.0;
    /* the basis on the grid depends only on the fixed rates: evaluate it once, not at every sample */
    for (i = 0; i < GRID_N; i++) {
        const double g = GRID_LO + GRID_STEP * i;
        s->grid_phi1[i] = 1.0 - exp(-v->rate_a1 * g);
        s->grid_phi2[i] = 1.0 - exp(-v->rate_a2 * g);
    }
    s->lam_hat = v->initial_slip_opt;
    s->updates = 0;
    for (i = 0; i < PLAUS_RING; i++) s->plaus_lam[i] = s->plaus_mu[i] = 0.0;
    s->plaus_head = 0;
    s->plaus_fill = 0;
    plausibility_reset(s);
    v->slip_opt_hat = clip_output(v, s->lam_hat);
    v->valid = true;
    v->status = STATUS_ESTIMATING;
}

ModelStatus model_initialize(ModelInstance *inst) {
    Variables *v = model_variables(inst);
    if (!output_range_valid(inst)) return MODEL_ERROR;
    if (!isfinite(v->theta0_1) || !isfinite(v->theta0_2) || !isfinite(v->theta0_3)) {
        model_log_error(inst, "theta0 = (%g, %g, %g): expected finite values", v->theta0_1, v->theta0_2, v->theta0_3);
        return MODEL_ERROR;
    }
    model_reset(inst); /* parameters may have changed since instantiation */
    model_state(inst)->fresh_point = true; /* the framework's calculate after init must not sample */
    return MODEL_OK;
}

static void output(Variables *v, const ModelState *s, double t) {
    const double d = v->dither ? v->dither_amplitude * sin(TWO_PI * v->dither_frequency * t) : 0.0;
    v->slip_opt_hat = clip_output(v, s->lam_hat + d);
}

/* One RLS update with the pair (lam, mu): estimator/rls.py steps 2-7. */
static void rls_update(Variables *v, ModelState *s, double lam, double mu) {
    double phi[3], pphi[3], K[3], den, err, tr, best = -INFINITY, lam_new = GRID_LO, step;
    int i, j, best_i = 0;
    phi[0] = 1.0 - exp(-v->rate_a1 * lam);
    phi[1] = 1.0 - exp(-v->rate_a2 * lam);
    phi[2] = lam;
    for (i = 0; i < 3; i++) pphi[i] = s->P[3 * i] * phi[0] + s->P[3 * i + 1] * phi[1] + s->P[3 * i + 2] * phi[2];
    den = v->forgetting + (phi[0] * pphi[0] + phi[1] * pphi[1] + phi[2] * pphi[2]);
    for (i = 0; i < 3; i++) K[i] = pphi[i] / den;
    err = mu - (phi[0] * s->theta[0] + phi[1] * s->theta[1] + phi[2] * s->theta[2]);
    for (i = 0; i < 3; i++) s->theta[i] = s->theta[i] + K[i] * err;
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) s->P[3 * i + j] = (s->P[3 * i + j] - K[i] * pphi[j]) / v->forgetting;
    tr = s->P[0] + s->P[4] + s->P[8];
    if (tr > v->trace_max) {
        const double scale = v->trace_max / tr;
        for (i = 0; i < 9; i++) s->P[i] = s->P[i] * scale;
    }
    /* peak of the fitted curve: the first maximiser on the grid */
    for (i = 0; i < GRID_N; i++) {
        const double g = GRID_LO + GRID_STEP * i;
        const double f = s->grid_phi1[i] * s->theta[0] + s->grid_phi2[i] * s->theta[1] + g * s->theta[2];
        if (f > best) {
            best = f;
            best_i = i;
        }
    }
    lam_new = GRID_LO + GRID_STEP * best_i;
    step = v->rate_limit * v->sample_period;
    {
        double delta = lam_new - s->lam_hat;
        if (delta < -step) delta = -step;
        if (delta > step) delta = step;
        s->lam_hat += delta;
    }
    if (s->updates < INT32_MAX) s->updates++;
}

static ModelStatus take_sample(ModelInstance *inst, double t) {
    Variables *v = model_variables(inst);
    ModelState *s = model_state(inst);
    double lam = 0.0, mu = 0.0;
    switch (invert_sample(inst, t, &lam, &mu)) {
    case SAMPLE_INVALID:
        return MODEL_WARNING;
    case SAMPLE_HELD:
        return MODEL_OK;
    case SAMPLE_FIRST:
        if (s->fault != STATUS_ESTIMATING) {
            fall_back(inst, t, s->fault);
            return MODEL_OK;
        }
        set_validity(inst, t, true, s->step_warned ? STATUS_STEP_TOO_LONG : STATUS_ESTIMATING);
        break;
    case SAMPLE_PAIR: {
        const int cls = plausibility_class(lam, mu, s->mu_torque, s->plaus_lam, s->plaus_mu, s->plaus_head,
                                           s->plaus_fill, PLAUS_RING);
        int blocked_status = STATUS_ESTIMATING;
        if (cls == STATUS_WHEEL_LOCKED) { /* no information on lambda*: no update, the estimate held */
            if (s->fault != STATUS_ESTIMATING) {
                fall_back(inst, t, s->fault);
                return MODEL_OK;
            }
            set_validity(inst, t, false, STATUS_WHEEL_LOCKED);
            break;
        }
        plausibility_note(inst, s, t, cls, lam, mu, PLAUSIBILITY_PAIRS, v->fallback_slip_opt);
        s->plaus_lam[s->plaus_head] = lam;
        s->plaus_mu[s->plaus_head] = mu;
        s->plaus_head = (s->plaus_head + 1) % PLAUS_RING;
        if (s->plaus_fill < PLAUS_RING) s->plaus_fill++;
        if (cls == STATUS_ESTIMATING && s->fault == STATUS_ESTIMATING && lam >= v->lambda_min) rls_update(v, s, lam, mu);
        v->window_fill = s->updates;
        if (plausibility_blocked(s, &blocked_status)) { /* a bad pair among the judged ones, or a latched fault */
            fall_back(inst, t, blocked_status);
            return MODEL_OK;
        }
        set_validity(inst, t, true, s->step_warned ? STATUS_STEP_TOO_LONG : STATUS_ESTIMATING);
        break;
    }
    }
    output(v, s, t);
    return MODEL_OK;
}

const char *model_state_problem(const Variables *v, const ModelState *s) {
    (void)v;
    if (s->plaus_fill < 0 || s->plaus_fill > PLAUS_RING) return "plausibility ring fill outside 0..9";
    if (s->plaus_head < 0 || s->plaus_head >= PLAUS_RING) return "plausibility ring head outside 0..8";
    if (s->plaus_fill < PLAUS_RING && s->plaus_head != s->plaus_fill) return "plausibility ring head differs from its fill";
    return plausibility_state_problem(s, PLAUSIBILITY_PAIRS);
}
