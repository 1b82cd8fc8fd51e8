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
 * The model's Variables need v_meas, omega_meas, brake_torque, normal_force, mass, inertia, radius, g,
 * sample_period, min_speed, derivative_tau, brake_torque_continuous, fallback_slip_opt, slip_opt_hat, slip_meas,
 * mu_meas, valid, status; its ModelState next_index, fresh_point, have_prev, t_prev, w_prev, have_d, d,
 * torque_int, torque_time, tb_prev, t_tb_prev, have_tb_prev, n_invalid, step_warned, log_status, log_t,
 * log_suppressed.
 *
 * brake_torque_continuous: a held torque (false) is integrated as a step function (the value set before doStep
 * at t acts over [t, t + h]); a sampled continuous one (true: a measured torque, an actuator's state) as the
 * straight line between its values at consecutive points. Behind an actuator the held reading is off by about
 * dTb/dt h / 2 in every pair, and that error moves with the slip: it tilts a window's friction slope (on snow
 * from -0.065 to +0.15). A continuous torque's last value is known only once doStep is called, so its samples
 * are taken there.
 *
 * normal_force: the wheel's load on the ground (N). 0 (its start value) means "not connected": the
 * inversion then uses mass * g, the behaviour before the input existed.
 */
#ifndef OPTISLIP_ESTIMATOR_SAMPLING_H
#define OPTISLIP_ESTIMATOR_SAMPLING_H

#include <math.h>

#define SCHEDULE_EPS 1e-9 /* same as estimator/inversion.py: tolerance on n Ts, relative to Ts */
#define STATUS_LOG_INTERVAL 0.25 /* s of simulated time between two logged changes of valid (rate limit) */

/* The `status` output (estimator/inversion.py STATUS_*; model description and documentation list them). */
enum {
    STATUS_ESTIMATING = 0,        /* valid: slip_opt_hat is the estimator's own value */
    STATUS_FILLING = 1,           /* window filling (too few pairs yet) */
    STATUS_BELOW_MIN_SPEED = 2,   /* v_meas < min_speed: no sample, outputs held */
    STATUS_INPUT_NOT_USABLE = 3,  /* NaN, Inf or negative input: sample dropped */
    STATUS_IMPLAUSIBLE_FRICTION = 4, /* mu no tyre reaches: check mass, inertia, radius, normal_force */
    STATUS_SLIP_INCONSISTENT = 5, /* slip contradicts the friction: check radius (and the speed signals) */
    STATUS_WHEEL_LOCKED = 6,      /* lambda ~ 1: lambda* not identifiable, last estimate held */
    STATUS_STEP_TOO_LONG = 7,     /* valid, but stepped slower than sample_period: estimate degraded */
    STATUS_HELD_STATIC = 8        /* valid, the last estimate held: the window's slips barely move */
};

static const char *status_text(int status) {
    switch (status) {
    case STATUS_ESTIMATING: return "estimating";
    case STATUS_FILLING: return "filling the window";
    case STATUS_BELOW_MIN_SPEED: return "below min_speed";
    case STATUS_INPUT_NOT_USABLE: return "input not usable";
    case STATUS_IMPLAUSIBLE_FRICTION: return "implausible friction: check mass, inertia, radius and normal_force";
    case STATUS_SLIP_INCONSISTENT: return "slip inconsistent with the friction: check radius and the speed signals";
    case STATUS_WHEEL_LOCKED: return "wheel locked: optimal slip not identifiable, last estimate held";
    case STATUS_STEP_TOO_LONG: return "communication step longer than sample_period: estimate degraded";
    case STATUS_HELD_STATIC: return "estimate held: the window carries no new information (slip spread below hold_slip_spread)";
    default: return "unknown";
    }
}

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
    s->have_tb_prev = false;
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
    s->tb_prev = 0.0;
    s->t_tb_prev = 0.0;
    s->n_invalid = 0;
    s->step_warned = false;
    s->log_valid = -1;
    s->log_t = -INFINITY;
    s->log_suppressed = 0;
    v->slip_meas = 0.0;
    v->mu_meas = 0.0;
    v->window_fill = 0;
}

/* Set valid and status; log a change of valid with its reason, at most once per STATUS_LOG_INTERVAL of
 * simulated time (changes in between are counted and reported with the next logged one). */
static void set_validity(ModelInstance *inst, double t, bool valid, int status) {
    Variables *v = model_variables(inst);
    ModelState *s = model_state(inst);
    const int32_t now = valid ? 1 : 0;
    v->valid = valid;
    v->status = status;
    if (now == s->log_valid) return;
    s->log_valid = now;
    if (t - s->log_t >= STATUS_LOG_INTERVAL) {
        if (s->log_suppressed > 0)
            model_log_info(inst, "t = %.6g s: valid = %s, status %d (%s); %d earlier change(s) of valid not logged "
                           "(at most one message per %g s)", t, valid ? "true" : "false", status, status_text(status),
                           (int)s->log_suppressed, STATUS_LOG_INTERVAL);
        else
            model_log_info(inst, "t = %.6g s: valid = %s, status %d (%s)", t, valid ? "true" : "false", status,
                           status_text(status));
        s->log_t = t;
        s->log_suppressed = 0;
    } else if (s->log_suppressed < INT32_MAX) {
        s->log_suppressed++;
    }
}

/* Not valid (status says why): the output falls back to fallback_slip_opt. */
static void fall_back(ModelInstance *inst, double t, int status) {
    model_variables(inst)->slip_opt_hat = model_variables(inst)->fallback_slip_opt;
    set_validity(inst, t, false, status);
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
    fall_back(inst, t, STATUS_INPUT_NOT_USABLE);
    return SAMPLE_INVALID;
}

/* The sample due at t: schedule the next one, and invert v_meas, omega_meas and the mean torque since
 * the last sample into (lambda, mu) = (*lam, *mu) when the kind is SAMPLE_PAIR. */
static SampleKind invert_sample(ModelInstance *inst, double t, double *lam, double *mu) {
    Variables *v = model_variables(inst);
    ModelState *s = model_state(inst);
    const double vm = v->v_meas, wm = v->omega_meas, fn = v->normal_force;
    const double tbar = s->torque_time > 0.0 ? s->torque_int / s->torque_time : 0.0;

    s->next_index = floor(t / v->sample_period + SCHEDULE_EPS) + 1.0;
    if (!isfinite(vm) || !isfinite(wm) || !isfinite(tbar) || vm < 0.0 || wm < 0.0 || tbar < 0.0) {
        /* never let these values near the estimate; the inversion restarts from here */
        return drop_sample(inst, t, "expected finite values >= 0", vm, wm, tbar);
    }
    if (!isfinite(fn) || fn < 0.0) {
        model_log_warning(inst, "normal_force = %g N at t = %.6g s is not usable: expected a finite load >= 0 "
                          "(0: not connected, mass * g is used)", fn, t);
        return drop_sample(inst, t, "normal_force not usable", vm, wm, tbar);
    }
    if (vm < v->min_speed || vm == 0.0) {
        v->status = STATUS_BELOW_MIN_SPEED;
        return SAMPLE_HELD;
    }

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
        /* the wheel's load: the normal_force input when connected (> 0), else the static mass * g */
        const double load = fn > 0.0 ? fn : v->mass * v->g;
        const double m = (v->inertia * d + tbar) / (v->radius * load);
        if (!isfinite(m)) return drop_sample(inst, t, "the friction (J domega/dt + Tw) / (r M g) is not finite", vm, wm, tbar);
        s->d = d;
        s->have_d = true;
        *mu = m;
        s->mu_torque = tbar / (v->radius * load);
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
    if (model_variables(inst)->brake_torque_continuous) return MODEL_OK; /* sampled in doStep */
    if (sample_due(model_variables(inst), s, t)) return take_sample(inst, t);
    return MODEL_OK;
}

ModelStatus model_do_step(ModelInstance *inst, double t, double h) {
    Variables *v = model_variables(inst);
    ModelState *s = model_state(inst);
    ModelStatus status = MODEL_OK;
    s->fresh_point = false;
    if (h > v->sample_period * (1.0 + SCHEDULE_EPS) && !s->step_warned) {
        /* once: the window then spans P steps, not P sample periods, which the estimator was not made for */
        s->step_warned = true;
        model_log_warning(inst, "communication step %g s at t = %.6g s is longer than sample_period = %g s: the "
                          "estimate degrades (status %d); step the FMU at most every sample_period (fmpy: "
                          "simulate_fmu(..., output_interval=sample_period))", h, t, v->sample_period,
                          STATUS_STEP_TOO_LONG);
        if (v->valid) v->status = STATUS_STEP_TOO_LONG;
    }
    if (v->brake_torque_continuous) {
        /* the piece [t_tb_prev, t] of the torque's straight-line interpolation, then the sample at t */
        if (s->have_tb_prev && t > s->t_tb_prev) {
            s->torque_int += 0.5 * (s->tb_prev + v->brake_torque) * (t - s->t_tb_prev);
            s->torque_time += t - s->t_tb_prev;
        }
        s->tb_prev = v->brake_torque;
        s->t_tb_prev = t;
        s->have_tb_prev = true;
        if (sample_due(v, s, t)) status = take_sample(inst, t);
    } else {
        if (sample_due(v, s, t)) status = take_sample(inst, t);
        /* the mean torque between samples: the input is held over [t, t + h] */
        s->torque_int += v->brake_torque * h;
        s->torque_time += h;
    }
    s->fresh_point = true;
    return status;
}

#endif /* OPTISLIP_ESTIMATOR_SAMPLING_H */
