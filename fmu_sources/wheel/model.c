/*
 * wheel -- one braked wheel of an airframe (issue 15):
 *   J dw/dt = r Fx - Tb,  Fx = mu(slip) Fz,  slip = (v - r w) / v,
 *   Tb' = clamp((cmd - Tb) / tau, -rate, rate),  0 <= Tb <= torque_max.
 * v (axle ground speed) and Fz (normal force) are inputs held over the step: there is no vehicle equation.
 * Scheme: docs/contracts.md "Wheel FMU"; the spin substep is quarter_car's (wheel_common/wheel_physics.h).
 */
#include <math.h>

#include "model.h"
#include "friction_check.h"
#include "friction_curves.h"
#include "sensor_noise.h"
#include "wheel_physics.h"

/* The curve of the current friction inputs (friction_curves.h; a table is rebuilt per call, O(64), so nothing
 * of it lives in the state); NULL, or the problem in msg. */
static const char *current_friction(const Variables *v, Friction *f, char *msg, size_t size) {
    return FRICTION_FROM_VARIABLES(v, f, msg, size);
}

/* omega0 = 0: the wheel touches down free rolling at the ground speed of its first step */
static double start_omega(const Variables *v) { return v->omega0 > 0.0 ? v->omega0 : v->v_ground / v->radius; }

static double quantise(double x, double q) { return q > 0.0 ? q * floor(x / q + 0.5) : x; }

/* One actuator substep: the exact lag response over dt (decay = exp(-dt / tau), 0 without lag), its change
 * limited to rate dt, the result clamped to [0, torque_max]. */
static double actuator_substep(const Variables *p, double tb, double cmd, double decay, double dt) {
    double next = cmd + (tb - cmd) * decay;
    if (p->torque_rate_max > 0.0) {
        const double limit = p->torque_rate_max * dt;
        if (next > tb + limit) next = tb + limit;
        if (next < tb - limit) next = tb - limit;
    }
    if (next > p->torque_max) next = p->torque_max;
    if (next < 0.0) next = 0.0;
    return next;
}

/* ---- model interface ---- */

void model_reset(ModelInstance *inst) {
    ModelState *s = model_state(inst);
    s->peak_valid = false;
}

ModelStatus model_initialize(ModelInstance *inst) {
    Variables *v = model_variables(inst);
    ModelState *s = model_state(inst);
    /* min/max in model.toml already guard single values; this catches what ranges cannot */
    if (!(v->inertia > 0.0) || !(v->radius > 0.0) || !(v->min_speed > 0.0)) {
        model_log_error(inst, "wheel: parameters inertia = %g kg.m2, radius = %g m, min_speed = %g m/s must be > 0",
                        v->inertia, v->radius, v->min_speed);
        return MODEL_ERROR;
    }
    {
        const FrictionTableSet ts = FRICTION_TABLE_SET(v);
        char problem[512];
        if (friction_parameters_problem(&ts, (int)v->friction_model, problem, sizeof problem)) {
            model_log_error(inst, "wheel: %s", problem);
            return MODEL_ERROR;
        }
    }
    s->omega = v->omega0;
    s->started = false;
    /* the actuator starts settled at the command of the initialization (0 by default) */
    s->torque = fmin(v->brake_torque_cmd, v->torque_max);
    s->fx_mean = 0.0;
    s->rng = (uint64_t)(uint32_t)v->seed;
    s->peak_valid = false;
    sensor_noise_normal_pair(&s->rng, s->noise);
    return MODEL_OK;
}

ModelStatus model_calculate_outputs(ModelInstance *inst) {
    Variables *v = model_variables(inst);
    ModelState *s = model_state(inst);
    Friction f;
    char why[512];
    const double omega = s->started ? s->omega : start_omega(v);
    double slip = 0.0;
    if (current_friction(v, &f, why, sizeof why)) {
        s->peak_valid = false;
        model_log_error(inst, "wheel: %s", why);
        return MODEL_ERROR;
    }
    if (v->v_ground >= v->min_speed) {
        slip = (v->v_ground - v->radius * omega) / v->v_ground;
        if (slip < 0.0) slip = 0.0; /* v fell below r omega since the last step */
        if (slip > 1.0) slip = 1.0;
    }
    /* checked once per new curve, like the peak: mu < 0 would push the aircraft while braking */
    if (!friction_key_matches(&f, s->peak_key, s->peak_valid)) {
        char problem[512];
        if (f.model != 2 && friction_negative_problem(f.model, f.p, problem, sizeof problem)) { /* tables: built */
            s->peak_valid = false;
            model_log_error(inst, "wheel: inputs %s (friction_model = %d): %s",
                            f.model == 0 ? "c1, c2, c3" : "mf_B, mf_C, mf_D, mf_E", (int)f.model, problem);
            return MODEL_ERROR;
        }
        friction_peak(&f, &s->peak_slip, &s->peak_mu);
        friction_key_store(&f, s->peak_key);
        s->peak_valid = true;
    }
    v->omega = omega;
    v->slip = slip;
    v->mu = friction_mu(&f, slip, NULL);
    v->fx = v->mu * v->normal_force;
    v->fx_mean = s->fx_mean;
    v->brake_torque = s->torque;
    v->omega_meas = quantise(omega + v->omega_noise_std * s->noise[0], v->omega_quantum);
    v->brake_torque_meas = quantise(s->torque + v->torque_noise_std * s->noise[1], v->torque_quantum);
    v->slip_opt_true = s->peak_slip;
    return MODEL_OK;
}

ModelStatus model_do_step(ModelInstance *inst, double t, double h) {
    const Variables *p = model_variables(inst);
    ModelState *s = model_state(inst);
    Friction f;
    char why[512];
    const double v = p->v_ground, cmd = p->brake_torque_cmd; /* finite, >= 0: checked by the framework on set */
    const double rfz = p->radius * p->normal_force;
    const double nd = wheel_substeps(h);
    const bool rolling = v < p->min_speed;
    double dt, decay, fx_sum = 0.0;
    int n, k;
    (void)t;
    if (current_friction(p, &f, why, sizeof why)) { /* outputs are calculated first: only a restored state */
        model_log_error(inst, "wheel: %s", why);
        return MODEL_ERROR;
    }
    if (nd > WHEEL_SUBSTEPS_LIMIT) {
        model_log_error(inst, "wheel: communication step %g s needs %g substeps of 1e-4 s: expected h <= 1e4 s", h, nd);
        return MODEL_ERROR;
    }
    if (!s->started) {
        s->omega = start_omega(p);
        s->started = true;
    }
    n = (int)nd;
    dt = h / n;
    decay = p->actuator_tau > 0.0 ? exp(-dt / p->actuator_tau) : 0.0;
    for (k = 0; k < n; k++) {
        s->torque = actuator_substep(p, s->torque, cmd, decay, dt);
        if (!rolling) {
            const double w1 = wheel_solve_omega(&f, p->inertia, p->radius, rfz, v, s->omega, dt, s->torque);
            fx_sum += friction_mu(&f, (v - p->radius * w1) / v, NULL) * p->normal_force;
            s->omega = w1;
        }
    }
    if (rolling) s->omega = v / p->radius; /* below min_speed: no slip, no tyre force */
    s->fx_mean = fx_sum / n;
    sensor_noise_normal_pair(&s->rng, s->noise);
    return MODEL_OK;
}

const char *model_state_problem(const Variables *v, const ModelState *s) {
    char problem[512];
    Friction f;
    const FrictionTableSet ts = FRICTION_TABLE_SET(v);
    /* no index or size in the state; a restored curve with mu < 0 (or a broken table) could be integrated without
     * a recalculation, and a negative torque or wheel speed would leave the documented ranges */
    if (v->friction_model < 0 || v->friction_model > 2) return "friction_model outside 0..2";
    if (friction_parameters_problem(&ts, (int)v->friction_model, problem, sizeof problem))
        return "a friction table is invalid";
    if (current_friction(v, &f, problem, sizeof problem)) return "table_index names no given table";
    if (f.model != 2 && friction_negative_problem(f.model, f.p, problem, sizeof problem)) {
        return "friction inputs give mu < 0 on 0 <= slip <= 1";
    }
    if (!(s->torque >= 0.0 && s->torque <= v->torque_max)) return "applied brake torque outside [0, torque_max]";
    if (!(s->omega >= 0.0)) return "wheel speed negative or NaN";
    return NULL;
}
