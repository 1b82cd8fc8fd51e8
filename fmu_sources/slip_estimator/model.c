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
 * the minimum fill and the training envelope.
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
    for (i = 0; i < WINDOW_CAPACITY; i++) {
        s->window_lam[i] = 0.0;
        s->window_mu[i] = 0.0;
    }
    v->slip_opt_hat = v->fallback_slip_opt;
    v->valid = false;
}

ModelStatus model_initialize(ModelInstance *inst) {
    if (!output_range_valid(inst)) return MODEL_ERROR;
    model_reset(inst);
    /* the framework's calculate right after initialization must not take the t0 sample */
    model_state(inst)->fresh_point = true;
    return MODEL_OK;
}

/* Inside the training envelope (or, without one, physically plausible)? */
static bool pair_in_envelope(double lam, double mu) {
#if EST_HAS_ENVELOPE
    return lam >= EST_LAMBDA_MIN && lam <= EST_LAMBDA_MAX && mu >= EST_MU_MIN && mu <= EST_MU_MAX;
#else
    return lam >= 0.0 && lam <= 1.0 && mu >= 0.0;
#endif
}

/* The window holds at least EST_MIN_WINDOW_PAIRS pairs: run the network on it (oldest pair first; the
 * positions a partial window lacks hold its oldest pair) and set the outputs. */
static void estimate(Variables *v, ModelState *s) {
    network_real_t x[NETWORK_INPUTS], y[NETWORK_OUTPUTS];
    bool inside = true;
    /* until the ring is full its pairs sit at 0 .. fill-1 (oldest at 0); then head is the oldest */
    const int oldest = s->fill < EST_WINDOW_PAIRS ? 0 : s->head;
    const int missing = EST_WINDOW_PAIRS - s->fill;
    int i;
    for (i = 0; i < EST_WINDOW_PAIRS; i++) {
        int j = (oldest + (i < missing ? 0 : i - missing)) % EST_WINDOW_PAIRS;
        x[2 * i] = (network_real_t)s->window_lam[j];
        x[2 * i + 1] = (network_real_t)s->window_mu[j];
        if (!pair_in_envelope(s->window_lam[j], s->window_mu[j])) inside = false;
    }
    network_forward(x, y);
    if (inside && isfinite((double)y[0])) {
        double lam_opt = (double)y[0];
        if (lam_opt < v->slip_opt_min) lam_opt = v->slip_opt_min;
        if (lam_opt > v->slip_opt_max) lam_opt = v->slip_opt_max;
        v->slip_opt_hat = lam_opt;
        v->valid = true;
    } else {
        v->slip_opt_hat = v->fallback_slip_opt;
        v->valid = false;
    }
}

static ModelStatus take_sample(ModelInstance *inst, double t) {
    Variables *v = model_variables(inst);
    ModelState *s = model_state(inst);
    double lam = 0.0, mu = 0.0;
    switch (invert_sample(inst, t, &lam, &mu)) {
    case SAMPLE_INVALID:
        return MODEL_WARNING;
    case SAMPLE_HELD:
    case SAMPLE_FIRST: /* slip_opt_hat and valid held: they change with the next pair */
        return MODEL_OK;
    case SAMPLE_PAIR:
        break;
    }
    s->window_lam[s->head] = lam;
    s->window_mu[s->head] = mu;
    s->head = (s->head + 1) % EST_WINDOW_PAIRS;
    if (s->fill < EST_WINDOW_PAIRS) s->fill++;
    v->window_fill = s->fill;
    if (s->fill < EST_MIN_WINDOW_PAIRS) {
        v->valid = false;
        v->slip_opt_hat = v->fallback_slip_opt;
    } else {
        estimate(v, s);
    }
    return MODEL_OK;
}

const char *model_state_problem(const Variables *v, const ModelState *s) {
    (void)v;
    if (s->head < 0 || s->head >= EST_WINDOW_PAIRS) return "window head outside 0..P-1";
    if (s->fill < 0 || s->fill > EST_WINDOW_PAIRS) return "window fill outside 0..P";
    if (s->fill < EST_WINDOW_PAIRS && s->head != s->fill) return "window head differs from fill before the window is full";
    return NULL;
}
