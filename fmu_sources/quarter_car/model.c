/*
 * quarter_car -- the braking plant of Crocetti et al.:
 *   J dw/dt = r Fx - Tw,  M dv/dt = -Fx,  Fx = mu(slip) M g,  slip = (v - r w) / v,  dx/dt = v.
 * Integration scheme: docs/contracts.md "The plant integration scheme" (estimator/reference.py
 * implements the same scheme independently in NumPy). The wheel mode is stiff (r^2 M / J = 320),
 * so omega is implicit (wheel_common/wheel_physics.h, shared with the wheel FMU); v and x are explicit.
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

/* ---- model interface ---- */

void model_reset(ModelInstance *inst) {
    ModelState *s = model_state(inst);
    s->peak_valid = false;
}

ModelStatus model_initialize(ModelInstance *inst) {
    Variables *v = model_variables(inst);
    ModelState *s = model_state(inst);
    /* min/max in model.toml already guard single values; this catches what ranges cannot */
    if (!(v->mass > 0.0)) {
        model_log_error(inst, "quarter_car: parameter mass = %g kg must be > 0", v->mass);
        return MODEL_ERROR;
    }
    if (!(v->inertia > 0.0)) {
        model_log_error(inst, "quarter_car: parameter inertia = %g kg.m2 must be > 0", v->inertia);
        return MODEL_ERROR;
    }
    if (!(v->radius > 0.0)) {
        model_log_error(inst, "quarter_car: parameter radius = %g m must be > 0", v->radius);
        return MODEL_ERROR;
    }
    if (!(v->g > 0.0)) {
        model_log_error(inst, "quarter_car: parameter g = %g m/s2 must be > 0", v->g);
        return MODEL_ERROR;
    }
    if (!(v->stop_speed > 0.0)) {
        model_log_error(inst, "quarter_car: parameter stop_speed = %g m/s must be > 0", v->stop_speed);
        return MODEL_ERROR;
    }
    if (!(v->v0 >= 0.0)) {
        model_log_error(inst, "quarter_car: parameter v0 = %g m/s must be >= 0", v->v0);
        return MODEL_ERROR;
    }
    if (!(v->slip0 >= 0.0 && v->slip0 <= 1.0)) {
        model_log_error(inst, "quarter_car: parameter slip0 = %g must be in [0, 1]", v->slip0);
        return MODEL_ERROR;
    }
    {
        const FrictionTableSet ts = FRICTION_TABLE_SET(v);
        char problem[512];
        if (friction_parameters_problem(&ts, (int)v->friction_model, problem, sizeof problem)) {
            model_log_error(inst, "quarter_car: %s", problem);
            return MODEL_ERROR;
        }
    }
    if (!(v->speed_noise_std >= 0.0) || !(v->wheel_speed_noise_std >= 0.0)) {
        model_log_error(inst, "quarter_car: parameters speed_noise_std = %g, wheel_speed_noise_std = %g must be >= 0",
                        v->speed_noise_std, v->wheel_speed_noise_std);
        return MODEL_ERROR;
    }
    s->v = v->v0;
    s->omega = v->v0 * (1.0 - v->slip0) / v->radius;
    s->x = 0.0;
    s->stopped = v->v0 < v->stop_speed;
    s->rng = (uint64_t)(uint32_t)v->noise_seed;
    s->peak_valid = false;
    sensor_noise_normal_pair(&s->rng, s->noise);
    return MODEL_OK;
}

ModelStatus model_calculate_outputs(ModelInstance *inst) {
    Variables *v = model_variables(inst);
    ModelState *s = model_state(inst);
    Friction f;
    char why[512];
    if (current_friction(v, &f, why, sizeof why)) {
        s->peak_valid = false;
        model_log_error(inst, "quarter_car: %s", why);
        return MODEL_ERROR;
    }
    v->v = s->v;
    v->omega = s->omega;
    v->x = s->x;
    v->slip = s->v > 0.0 ? (s->v - v->radius * s->omega) / s->v : 0.0;
    v->mu = friction_mu(&f, v->slip, NULL);
    v->v_meas = s->v + v->speed_noise_std * s->noise[0];
    v->omega_meas = s->omega + v->wheel_speed_noise_std * s->noise[1];
    v->stopped = s->stopped;
    /* the peak is recomputed only when the friction inputs change (the numeric one costs ~300 evaluations) */
    if (!friction_key_matches(&f, s->peak_key, s->peak_valid)) {
        char problem[512];
        /* checked once per new curve, like the peak: mu < 0 would accelerate the car while braking (a table
         * was checked as it was built) */
        if (f.model != 2 && friction_negative_problem(f.model, f.p, problem, sizeof problem)) {
            s->peak_valid = false;
            model_log_error(inst, "quarter_car: inputs %s (friction_model = %d): %s",
                            f.model == 0 ? "c1, c2, c3" : "mf_B, mf_C, mf_D, mf_E", (int)f.model, problem);
            return MODEL_ERROR;
        }
        friction_peak(&f, &s->peak_slip, &s->peak_mu);
        friction_key_store(&f, s->peak_key);
        s->peak_valid = true;
    }
    v->slip_opt_true = s->peak_slip;
    v->mu_opt_true = s->peak_mu;
    return MODEL_OK;
}

ModelStatus model_do_step(ModelInstance *inst, double t, double h) {
    const Variables *p = model_variables(inst);
    ModelState *s = model_state(inst);
    Friction f;
    char why[512];
    const double Tw = p->brake_torque; /* finite and >= 0: checked by the framework on set */
    const double nd = wheel_substeps(h);
    int n, k;
    double dt;
    if (s->stopped) return MODEL_OK;
    if (current_friction(p, &f, why, sizeof why)) { /* outputs are calculated first: only a restored state */
        model_log_error(inst, "quarter_car: %s", why);
        return MODEL_ERROR;
    }
    if (nd > WHEEL_SUBSTEPS_LIMIT) {
        model_log_error(inst, "quarter_car: communication step %g s needs %g substeps of 1e-4 s: expected h <= 1e4 s",
                        h, nd);
        return MODEL_ERROR;
    }
    n = (int)nd;
    dt = h / n;
    for (k = 0; k < n; k++) {
        const double v = s->v;
        const double w1 = wheel_solve_omega(&f, p->inertia, p->radius, p->radius * p->mass * p->g, v,
                                            s->omega, dt, Tw);
        const double lam = (v - p->radius * w1) / v;
        /* Fx / M = mu g */
        double v1 = v - dt * friction_mu(&f, lam, NULL) * p->g;
        if (v1 < 0.0) v1 = 0.0; /* only reachable with a stop_speed below one substep's speed loss */
        s->x += dt * (v + v1) / 2.0;
        s->omega = w1;
        s->v = v1;
        if (v1 < p->stop_speed) {
            s->stopped = true;
            model_log_info(inst, "quarter_car: stopped at t = %.6f s, x = %.6f m (v = %.6f m/s < stop_speed)",
                           t + (k + 1) * dt, s->x, s->v);
            break;
        }
    }
    sensor_noise_normal_pair(&s->rng, s->noise);
    return MODEL_OK;
}

const char *model_state_problem(const Variables *v, const ModelState *s) {
    char problem[512];
    Friction f;
    const FrictionTableSet ts = FRICTION_TABLE_SET(v);
    (void)s;
    /* no index or size in the state; a NaN anywhere surfaces as a non-finite output (framework check), but a
     * restored curve with mu < 0 (or a broken table) could be integrated without being recalculated first */
    if (v->friction_model < 0 || v->friction_model > 2) return "friction_model outside 0..2";
    if (friction_parameters_problem(&ts, (int)v->friction_model, problem, sizeof problem))
        return "a friction table is invalid";
    if (current_friction(v, &f, problem, sizeof problem)) return "table_index names no given table";
    if (f.model != 2 && friction_negative_problem(f.model, f.p, problem, sizeof problem))
        return "friction inputs give mu < 0 on 0 <= slip <= 1";
    return NULL;
}
