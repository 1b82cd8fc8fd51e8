/*
 * slip_controller -- Tw = Tb u with u in [0, 1], e = slip_ref - slip (docs/contracts.md
 * "Slip controller equations"; estimator/reference.py implements the same law in NumPy):
 *   mode 0: u = 1
 *   mode 1: PI, u = clip(kp rho e + ki rho I, 0, 1); I integrates e only when that does not wind up
 *   mode 2: SMC with conditional integrator, s = e + k0 sigma, u = 1/2 + beta sat(s / eps_s),
 *           sigma' = -k0 sigma + eps_s sat(s / eps_s), eps_s = eps / rho
 * rho = clamp(v / schedule_speed, schedule_min_ratio, 1) with gain scheduling, else 1: the plant
 * gain grows as 1/v, so a 1 ms loop needs the loop gain to fall with speed.
 * The sign is "+" because more torque means more slip (algorithms.md section 4.1).
 * Outputs are computed from the inputs at t (direct feedthrough); doStep advances the integrator
 * with explicit Euler using the same inputs.
 */
#include <math.h>

#include "model.h"

static double clamp(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

static double sat(double x) { return clamp(x, -1.0, 1.0); }

static double schedule_ratio(const Variables *p) {
    if (!p->gain_scheduling) return 1.0;
    return clamp(p->v / p->schedule_speed, p->schedule_min_ratio, 1.0);
}

/* The unclipped command of the current mode. */
static double raw_command(const Variables *p, const ModelState *s, double rho) {
    const double e = p->slip_ref - p->slip;
    switch (p->mode) {
    case 1: return p->kp * rho * e + p->ki * rho * s->integral;
    case 2: {
        const double eps = p->smc_eps / rho;
        return 0.5 + p->smc_beta * sat((e + p->smc_k0 * s->sigma) / eps);
    }
    default: return 1.0;
    }
}

void model_reset(ModelInstance *inst) {
    ModelState *s = model_state(inst);
    s->integral = 0.0;
    s->sigma = 0.0;
}

ModelStatus model_initialize(ModelInstance *inst) {
    const Variables *p = model_variables(inst);
    ModelState *s = model_state(inst);
    if (p->mode < 0 || p->mode > 2) {
        model_log_error(inst, "slip_controller: parameter mode = %d: expected 0 (pass-through), 1 (PI) or 2 (SMC)",
                        (int)p->mode);
        return MODEL_ERROR;
    }
    if (!(p->smc_eps > 0.0)) {
        model_log_error(inst, "slip_controller: parameter smc_eps = %g must be > 0", p->smc_eps);
        return MODEL_ERROR;
    }
    if (!(p->schedule_speed > 0.0) || !(p->schedule_min_ratio > 0.0 && p->schedule_min_ratio <= 1.0)) {
        model_log_error(inst,
                        "slip_controller: parameters schedule_speed = %g (expected > 0), schedule_min_ratio = %g "
                        "(expected in (0, 1])", p->schedule_speed, p->schedule_min_ratio);
        return MODEL_ERROR;
    }
    s->integral = 0.0;
    s->sigma = 0.0;
    return MODEL_OK;
}

ModelStatus model_calculate_outputs(ModelInstance *inst) {
    Variables *p = model_variables(inst);
    const ModelState *s = model_state(inst);
    p->u = clamp(raw_command(p, s, schedule_ratio(p)), 0.0, 1.0);
    p->brake_torque = p->brake_request * p->u;
    return MODEL_OK;
}

ModelStatus model_do_step(ModelInstance *inst, double t, double h) {
    const Variables *p = model_variables(inst);
    ModelState *s = model_state(inst);
    const double rho = schedule_ratio(p);
    const double e = p->slip_ref - p->slip;
    if (p->mode == 1) {
        /* conditional integration: only when unsaturated, or when the error drives out of saturation */
        const double u_raw = raw_command(p, s, rho);
        if ((u_raw > 0.0 && u_raw < 1.0) || (u_raw >= 1.0 && e < 0.0) || (u_raw <= 0.0 && e > 0.0))
            s->integral += e * h;
    } else if (p->mode == 2) {
        const double eps = p->smc_eps / rho;
        const double sl = e + p->smc_k0 * s->sigma;
        s->sigma += h * (-p->smc_k0 * s->sigma + eps * sat(sl / eps));
    }
    /* a huge step can overflow the integrators: an error, not a state that later turns the output NaN */
    if (!isfinite(s->integral) || !isfinite(s->sigma)) {
        model_log_error(inst,
                        "slip_controller: integrator state (integral = %g, sigma = %g) is not finite after the step "
                        "t = %g s, h = %g s (slip = %g, slip_ref = %g): expected a shorter communication step",
                        s->integral, s->sigma, t, h, p->slip, p->slip_ref);
        return MODEL_ERROR;
    }
    return MODEL_OK;
}

const char *model_state_problem(const Variables *v, const ModelState *s) {
    (void)v;
    (void)s;
    return NULL; /* no index or size in the state: every bit pattern is safe to run on */
}
