/*
 * estimator_sampling.h -- the sampling and model inversion every estimator FMU shares
 * (docs/contracts.md "Estimator FMU interface"; estimator/inversion.py is the Python reference of
 * exactly this). A model lists `include = ["estimator_common"]` in model.toml and includes this
 * header once, after model.h; it then implements only
 *
 *     static ModelStatus take_sample(ModelInstance *inst, double t);
 *
 * on top of invert_sample(), and gets model_calculate_outputs() and model_do_step() from here.
 *
 * The model's Variables need v_meas, omega_meas, brake_torque, mass, inertia, radius, g,
 * sample_period, min_speed, derivative_tau, fallback_slip_opt, slip_opt_hat, slip_meas, mu_meas,
 * valid; its ModelState next_index, fresh_point, have_prev, t_prev, w_prev, have_d, d,
 * torque_int, torque_time, n_invalid.
 */
#ifndef OPTISLIP_ESTIMATOR_SAMPLING_H
#define OPTISLIP_ESTIMATOR_SAMPLING_H

#include <math.h>

#define SCHEDULE_EPS 1e-9 /* same as estimator/inversion.py: tolerance on n Ts, relative to Ts */

typedef enum {
    SAMPLE_INVALID, /* unusable inputs: warning logged, output falls back, inversion restarted */
    SAMPLE_HELD,    /* below min_speed: no sample, outputs held */
    SAMPLE_FIRST,   /* first usable sample: it only starts the inversion (slip_meas set) */
    SAMPLE_PAIR     /* a new pair (lambda, mu); slip_meas and mu_meas set */
} SampleKind;

static ModelStatus take_sample(ModelInstance *inst, double t);

static bool sample_due(const Variables *v, const ModelState *s, double t) {
    return t >= s->next_index * v->sample_period - SCHEDULE_EPS * v->sample_period;
}

static void restart_inversion(ModelState *s) {
    s->have_prev = false;
    s->have_d = false;
    s->d = 0.0;
    s->torque_int = 0.0;
    s->torque_time = 0.0;
}

/* Parameters every estimator validates at the end of initialisation (logs the problem). */
static bool output_range_valid(ModelInstance *inst) {
    const Variables *v = model_variables(inst);
    if (v->slip_opt_min > v->slip_opt_max) {
        model_log_error(inst, "slip_opt_min = %g must not exceed slip_opt_max = %g", v->slip_opt_min,
                        v->slip_opt_max);
        return false;
    }
    return true;
}

/* The sampling and inversion state at instantiation / reset: first sample due at t = 0. */
static void reset_sampling(Variables *v, ModelState *s) {
    restart_inversion(s);
    s->next_index = 0.0;
    s->fresh_point = false;
    s->t_prev = 0.0;
    s->w_prev = 0.0;
    s->n_invalid = 0;
    v->slip_meas = 0.0;
    v->mu_meas = 0.0;
    v->window_fill = 0;
}

/* An unusable sample (what = the reason): warning, fallback output, the inversion restarts from here. */
static SampleKind drop_sample(ModelInstance *inst, double t, const char *what, double vm, double wm, double tbar) {
    Variables *v = model_variables(inst);
    ModelState *s = model_state(inst);
    s->n_invalid++;
    model_log_warning(inst,
                      "estimator inputs at t = %.6g s are not usable (v_meas = %g m/s, omega_meas = %g rad/s, "
                      "mean brake_torque = %g N.m; %s): sample dropped, output falls back to %g",
                      t, vm, wm, tbar, what, v->fallback_slip_opt);
    restart_inversion(s);
    v->valid = false;
    v->slip_opt_hat = v->fallback_slip_opt;
    return SAMPLE_INVALID;
}

/* The sample due at t: schedule the next one, and invert v_meas, omega_meas and the mean torque since
 * the last sample into (lambda, mu) = (*lam, *mu) when the kind is SAMPLE_PAIR. */
static SampleKind invert_sample(ModelInstance *inst, double t, double *lam, double *mu) {
    Variables *v = model_variables(inst);
    ModelState *s = model_state(inst);
    const double vm = v->v_meas, wm = v->omega_meas;
    const double tbar = s->torque_time > 0.0 ? s->torque_int / s->torque_time : 0.0;

    s->next_index = floor(t / v->sample_period + SCHEDULE_EPS) + 1.0;
    if (!isfinite(vm) || !isfinite(wm) || !isfinite(tbar) || vm < 0.0 || wm < 0.0 || tbar < 0.0) {
        /* never let these values near the estimate; the inversion restarts from here */
        return drop_sample(inst, t, "expected finite values >= 0", vm, wm, tbar);
    }
    if (vm < v->min_speed || vm == 0.0) return SAMPLE_HELD;

    *lam = (vm - v->radius * wm) / vm;
    /* huge (finite) inputs can overflow the inversion: its outputs must stay finite */
    if (!isfinite(*lam)) return drop_sample(inst, t, "the slip (v - r omega) / v is not finite", vm, wm, tbar);
    v->slip_meas = *lam;
    if (!s->have_prev) {
        s->have_prev = true;
        s->t_prev = t;
        s->w_prev = wm;
        s->torque_int = 0.0;
        s->torque_time = 0.0;
        return SAMPLE_FIRST;
    }
    {
        const double dt = t - s->t_prev;
        const double raw = (wm - s->w_prev) / dt;
        const double d = !s->have_d ? raw : s->d + dt / (v->derivative_tau + dt) * (raw - s->d);
        const double m = (v->inertia * d + tbar) / (v->radius * v->mass * v->g);
        if (!isfinite(m)) return drop_sample(inst, t, "the friction (J domega/dt + Tw) / (r M g) is not finite", vm, wm, tbar);
        s->d = d;
        s->have_d = true;
        *mu = m;
        s->t_prev = t;
        s->w_prev = wm;
        s->torque_int = 0.0;
        s->torque_time = 0.0;
        v->mu_meas = *mu;
    }
    return SAMPLE_PAIR;
}

ModelStatus model_calculate_outputs(ModelInstance *inst) {
    ModelState *s = model_state(inst);
    const double t = model_time(inst);
    if (s->fresh_point) { /* the framework's own call at a new point: inputs not set yet */
        s->fresh_point = false;
        return MODEL_OK;
    }
    if (sample_due(model_variables(inst), s, t)) return take_sample(inst, t);
    return MODEL_OK;
}

ModelStatus model_do_step(ModelInstance *inst, double t, double h) {
    Variables *v = model_variables(inst);
    ModelState *s = model_state(inst);
    ModelStatus status = MODEL_OK;
    s->fresh_point = false;
    if (sample_due(v, s, t)) status = take_sample(inst, t);
    /* the mean torque between samples: the input is held over [t, t + h] */
    s->torque_int += v->brake_torque * h;
    s->torque_time += h;
    s->fresh_point = true;
    return status;
}

#endif /* OPTISLIP_ESTIMATOR_SAMPLING_H */
