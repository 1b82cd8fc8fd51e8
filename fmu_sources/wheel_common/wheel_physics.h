/*
 * wheel_physics.h -- the spin of one braked wheel, shared by quarter_car and wheel:
 *   J dw/dt = r Fx - Tw,  Fx = mu(lam) Fz,  lam = (v - r w) / v,  w in [0, v/r].
 * The wheel mode is stiff (r^2 Fz / (J v) dmu/dlam is ~1e4 1/s), so each substep is implicit Euler in w with
 * v frozen, solved by safeguarded Newton on the bracket [0, v/r] (docs/contracts.md "The plant integration
 * scheme"). The normal force enters only as the product rfz = r Fz (friction torque at mu = 1): quarter_car
 * passes r M g, the wheel FMU r * normal_force. Needs `include = ["friction_common", "wheel_common"]`.
 */
#ifndef OPTISLIP_WHEEL_PHYSICS_H
#define OPTISLIP_WHEEL_PHYSICS_H

#include <math.h>

#include "friction_curves.h"

#define WHEEL_SUBSTEP_MAX 1e-4 /* longest internal substep, s */
/* h / WHEEL_SUBSTEP_MAX within this relative distance of an integer n takes n substeps: a time built by
 * repeated addition (h = 1e-3 + 2e-10) must not add a substep and make the results jump */
#define WHEEL_SUBSTEP_REL_TOL 1e-6
#define WHEEL_SUBSTEPS_LIMIT 1e8 /* more substeps than this: the step is refused (keeps the int conversion defined) */
#define WHEEL_NEWTON_MAX_ITER 50
#define WHEEL_NEWTON_REL_TOL 1e-10

/* Number of substeps of one communication step h (as a double, >= 1): ceil(h / WHEEL_SUBSTEP_MAX), except
 * that a ratio within WHEEL_SUBSTEP_REL_TOL of an integer is that integer. The caller refuses a result above
 * WHEEL_SUBSTEPS_LIMIT. */
static inline double wheel_substeps(double h) {
    const double ratio = h / WHEEL_SUBSTEP_MAX;
    const double nearest = floor(ratio + 0.5);
    return fmax(1.0, fabs(ratio - nearest) <= WHEEL_SUBSTEP_REL_TOL * ratio ? nearest : ceil(ratio));
}

typedef struct {
    const Friction *f;
    double K, A, r, v, w, Tw;
} WheelResidual;

/* R(w1) = J (w1 - w)/dt - r mu(lam(w1)) Fz + Tw and its derivative, lam(w1) = (v - r w1)/v. */
static inline double wheel_residual(const WheelResidual *q, double w1, double *dR) {
    double dmu;
    const double mu = friction_mu(q->f, (q->v - q->r * w1) / q->v, &dmu);
    if (dR) *dR = q->K + q->A * dmu * q->r / q->v;
    return q->K * (w1 - q->w) - q->A * mu + q->Tw;
}

/* The implicit-Euler wheel speed after one substep dt from w, with ground speed v > 0 and brake torque
 * Tw >= 0: the root of R on [0, v/r] (safeguarded Newton, bisection when a step leaves the bracket). */
static inline double wheel_solve_omega(const Friction *f, double inertia, double radius, double rfz, double v,
                                       double w, double dt, double Tw) {
    WheelResidual q;
    double a, b, Ra, Rb, x, tol;
    int it;
    q.f = f;
    q.K = inertia / dt;
    q.A = rfz;
    q.r = radius;
    q.v = v;
    q.w = w;
    q.Tw = Tw;
    a = 0.0;
    b = v / radius;
    tol = WHEEL_NEWTON_REL_TOL * q.K * fmax(1.0, w);
    Ra = wheel_residual(&q, a, NULL);
    /* the residual keeps its sign over the bracket: the solution is a bracket end */
    if (Ra >= 0.0) return a; /* locked wheel: even w+ = 0 has too little friction torque */
    Rb = wheel_residual(&q, b, NULL);
    if (Rb <= 0.0) return b; /* free rolling: slip 0 */
    x = w < a ? a : (w > b ? b : w);
    for (it = 0; it < WHEEL_NEWTON_MAX_ITER; it++) {
        double dR, xn;
        const double R = wheel_residual(&q, x, &dR);
        if (fabs(R) <= tol) break;
        if (R < 0.0) a = x; /* R(a) < 0 < R(b) is kept */
        else b = x;
        xn = dR > 0.0 ? x - R / dR : -1.0;
        if (!(xn > a && xn < b)) xn = 0.5 * (a + b); /* bisection when Newton leaves the bracket */
        x = xn;
    }
    return x;
}

#endif /* OPTISLIP_WHEEL_PHYSICS_H */
