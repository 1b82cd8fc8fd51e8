/*
 * quarter_car -- the braking plant of Crocetti et al.:
 *   J dw/dt = r Fx - Tw,  M dv/dt = -Fx,  Fx = mu(slip) M g,  slip = (v - r w) / v,  dx/dt = v.
 * Integration scheme: docs/contracts.md "The plant integration scheme" (estimator/reference.py
 * implements the same scheme independently in NumPy). The wheel mode is stiff (r^2 M / J = 320),
 * so omega is implicit (safeguarded Newton on the bracket [0, v/r]); v and x are explicit.
 */
#include <math.h>

#include "model.h"
#include "friction_check.h"
#include "friction_table.h"

#define SUBSTEP_MAX 1e-4       /* longest internal substep, s */
/* h / SUBSTEP_MAX within this relative distance of an integer n takes n substeps: a time built by
 * repeated addition (h = 1e-3 + 2e-10) must not add a substep and make the results jump */
#define SUBSTEP_REL_TOL 1e-6
#define NEWTON_MAX_ITER 50
#define NEWTON_REL_TOL 1e-10
#define PEAK_GRID 200          /* Magic Formula peak: grid intervals on [0, 1] before golden section */
#define TWO_PI 6.283185307179586476925286766559
#define N_TABLES 4             /* tables held as parameters table1..table4 */

/* ---- friction curves ---- */

typedef struct {
    int model; /* 0 Burckhardt, 1 Magic Formula, 2 tabulated */
    double p[4];
    FrictionTable table; /* model 2: the table in force (rebuilt per call: O(64), no state to keep in step) */
} Friction;

/* Table k (1..N_TABLES) of the parameters: its point count (0 = not given) and its slip and mu arrays. */
static int table_params(const Variables *v, int k, const double **slip, const double **mu) {
    switch (k) {
    case 1: *slip = v->table1_slip; *mu = v->table1_mu; return v->table1_points;
    case 2: *slip = v->table2_slip; *mu = v->table2_mu; return v->table2_points;
    case 3: *slip = v->table3_slip; *mu = v->table3_mu; return v->table3_points;
    case 4: *slip = v->table4_slip; *mu = v->table4_mu; return v->table4_points;
    default: *slip = NULL; *mu = NULL; return 0;
    }
}

/* The table named by the input table_index: its number 1..N_TABLES, or 0 if it names no given table. */
static int table_number(const Variables *v) {
    const double *slip, *mu;
    const double x = v->table_index;
    const int k = x >= 1.0 && x <= N_TABLES && x == floor(x) ? (int)x : 0;
    return k && table_params(v, k, &slip, &mu) > 0 ? k : 0;
}

/* Build and check table k into t; NULL if valid, else the problem written into msg. */
static const char *table_problem(const Variables *v, int k, FrictionTable *t, char *msg, size_t size) {
    const double *slip, *mu;
    const int n = table_params(v, k, &slip, &mu);
    const char *why = friction_table_build(t, n, slip, mu);
    if (!why) return NULL;
    if (t->bad < 0) {
        snprintf(msg, size, "table %d (parameter table%d_points = %d): %s", k, k, n, why);
    } else {
        snprintf(msg, size, "table %d, point %d (table%d_slip_%d = %.17g, table%d_mu_%d = %.17g): %s", k, t->bad, k,
                 t->bad + 1, slip[t->bad], k, t->bad + 1, mu[t->bad], why);
    }
    return msg;
}

/* The curve of the current friction inputs; NULL, or the problem written into msg (model 2 only). */
static const char *current_friction(const Variables *v, Friction *out, char *msg, size_t size) {
    Friction *f = out;
    f->model = v->friction_model;
    if (f->model == 2) {
        const int k = table_number(v);
        f->p[0] = v->table_index;
        f->p[1] = f->p[2] = f->p[3] = 0.0;
        if (!k) {
            snprintf(msg, size, "input table_index = %.17g: expected the number of a given table (1..%d with "
                     "table<k>_points > 0)", v->table_index, N_TABLES);
            return msg;
        }
        return table_problem(v, k, &f->table, msg, size);
    }
    if (f->model == 0) {
        f->p[0] = v->c1;
        f->p[1] = v->c2;
        f->p[2] = v->c3;
        f->p[3] = 0.0;
    } else {
        f->p[0] = v->mf_B;
        f->p[1] = v->mf_C;
        f->p[2] = v->mf_D;
        f->p[3] = v->mf_E;
    }
    return NULL;
}

/* mu(lam) and, if dmu != NULL, d mu / d lam. */
static double friction_mu(const Friction *f, double lam, double *dmu) {
    if (f->model == 2) return friction_table_mu(&f->table, lam, dmu);
    if (f->model == 0) {
        const double c1 = f->p[0], c2 = f->p[1], c3 = f->p[2];
        const double e = exp(-c2 * lam);
        if (dmu) *dmu = c1 * c2 * e - c3;
        return c1 * (1.0 - e) - c3 * lam;
    } else {
        const double B = f->p[0], C = f->p[1], D = f->p[2], E = f->p[3];
        const double bl = B * lam;
        const double phi = bl - E * (bl - atan(bl));
        const double a = atan(phi);
        if (dmu) {
            const double dphi = B - E * (B - B / (1.0 + bl * bl));
            *dmu = D * cos(C * a) * C / (1.0 + phi * phi) * dphi;
        }
        return D * sin(C * a);
    }
}

/* Peak of the curve on [0, 1]: closed form for Burckhardt (clamped), grid + golden section for
 * the Magic Formula. */
static void friction_peak(const Friction *f, double *lam_star, double *mu_star) {
    double lam;
    if (f->model == 2) {
        friction_table_peak(&f->table, lam_star, mu_star);
        return;
    }
    if (f->model == 0) {
        const double c1 = f->p[0], c2 = f->p[1], c3 = f->p[2];
        if (c3 <= 0.0) {
            lam = 1.0; /* monotone curve (ice): the peak is at full slip */
        } else if (c1 * c2 <= c3) {
            lam = 0.0;
        } else {
            lam = log(c1 * c2 / c3) / c2;
            if (lam > 1.0) lam = 1.0;
            if (lam < 0.0) lam = 0.0;
        }
    } else {
        int i, best = 0;
        double best_mu = friction_mu(f, 0.0, NULL);
        double a, b, x1, x2, f1, f2;
        const double gr = 0.6180339887498948482;
        for (i = 1; i <= PEAK_GRID; i++) {
            const double m = friction_mu(f, (double)i / PEAK_GRID, NULL);
            if (m > best_mu) {
                best_mu = m;
                best = i;
            }
        }
        a = best > 0 ? (double)(best - 1) / PEAK_GRID : 0.0;
        b = best < PEAK_GRID ? (double)(best + 1) / PEAK_GRID : 1.0;
        x1 = b - gr * (b - a);
        x2 = a + gr * (b - a);
        f1 = friction_mu(f, x1, NULL);
        f2 = friction_mu(f, x2, NULL);
        for (i = 0; i < 100 && b - a > 1e-12; i++) {
            if (f1 < f2) {
                a = x1;
                x1 = x2;
                f1 = f2;
                x2 = a + gr * (b - a);
                f2 = friction_mu(f, x2, NULL);
            } else {
                b = x2;
                x2 = x1;
                f2 = f1;
                x1 = b - gr * (b - a);
                f1 = friction_mu(f, x1, NULL);
            }
        }
        lam = 0.5 * (a + b);
        /* the grid end points can beat an interior point of a monotone curve */
        if (friction_mu(f, (double)best / PEAK_GRID, NULL) > friction_mu(f, lam, NULL)) lam = (double)best / PEAK_GRID;
    }
    *lam_star = lam;
    *mu_star = friction_mu(f, lam, NULL);
}

/* ---- sensor noise: splitmix64 + Box-Muller, the generator state lives in ModelState ---- */

static uint64_t splitmix64(uint64_t *s) {
    uint64_t z = (*s += UINT64_C(0x9E3779B97F4A7C15));
    z = (z ^ (z >> 30)) * UINT64_C(0xBF58476D1CE4E5B9);
    z = (z ^ (z >> 27)) * UINT64_C(0x94D049BB133111EB);
    return z ^ (z >> 31);
}

static void draw_noise(ModelState *s) {
    /* uniform in (0, 1]: never log(0) */
    const double u1 = ((double)(splitmix64(&s->rng) >> 11) + 1.0) * (1.0 / 9007199254740992.0);
    const double u2 = ((double)(splitmix64(&s->rng) >> 11) + 1.0) * (1.0 / 9007199254740992.0);
    const double r = sqrt(-2.0 * log(u1));
    s->noise[0] = r * cos(TWO_PI * u2);
    s->noise[1] = r * sin(TWO_PI * u2);
}

/* ---- implicit wheel update ---- */

typedef struct {
    const Friction *f;
    double K, A, r, v, w, Tw;
} Residual;

/* R(w1) = J (w1 - w)/dt - r mu(lam(w1)) M g + Tw and its derivative, lam(w1) = (v - r w1)/v. */
static double residual(const Residual *q, double w1, double *dR) {
    double dmu;
    const double mu = friction_mu(q->f, (q->v - q->r * w1) / q->v, &dmu);
    if (dR) *dR = q->K + q->A * dmu * q->r / q->v;
    return q->K * (w1 - q->w) - q->A * mu + q->Tw;
}

/* Solve R(w1) = 0 on w1 in [0, v/r]: safeguarded Newton (bisection when a step leaves the bracket). */
static double solve_omega(const Friction *f, const Variables *p, double v, double w, double dt, double Tw) {
    Residual q;
    double a, b, Ra, Rb, x, tol;
    int it;
    q.f = f;
    q.K = p->inertia / dt;
    q.A = p->radius * p->mass * p->g;
    q.r = p->radius;
    q.v = v;
    q.w = w;
    q.Tw = Tw;
    a = 0.0;
    b = v / p->radius;
    tol = NEWTON_REL_TOL * q.K * fmax(1.0, w);
    Ra = residual(&q, a, NULL);
    /* the residual keeps its sign over the bracket: the solution is a bracket end */
    if (Ra >= 0.0) return a; /* locked wheel: even w+ = 0 has too little friction torque */
    Rb = residual(&q, b, NULL);
    if (Rb <= 0.0) return b; /* free rolling: slip 0 */
    x = w < a ? a : (w > b ? b : w);
    for (it = 0; it < NEWTON_MAX_ITER; it++) {
        double dR, xn;
        const double R = residual(&q, x, &dR);
        if (fabs(R) <= tol) break;
        if (R < 0.0) a = x; /* R(a) < 0 < R(b) is kept */
        else b = x;
        xn = dR > 0.0 ? x - R / dR : -1.0;
        if (!(xn > a && xn < b)) xn = 0.5 * (a + b); /* bisection when Newton leaves the bracket */
        x = xn;
    }
    return x;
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
    if (v->friction_model < 0 || v->friction_model > 2) {
        model_log_error(inst, "quarter_car: parameter friction_model = %d: expected 0 (Burckhardt), 1 (Magic Formula) "
                        "or 2 (tabulated)", (int)v->friction_model);
        return MODEL_ERROR;
    }
    {
        int k, given = 0;
        for (k = 1; k <= N_TABLES; k++) {
            const double *slip, *mu;
            FrictionTable t;
            char problem[512];
            if (table_params(v, k, &slip, &mu) == 0) continue; /* table k not given */
            given++;
            if (table_problem(v, k, &t, problem, sizeof problem)) {
                model_log_error(inst, "quarter_car: %s", problem);
                return MODEL_ERROR;
            }
        }
        if (v->friction_model == 2 && !given) {
            model_log_error(inst, "quarter_car: parameter friction_model = 2 (tabulated) but no table is given: "
                            "expected table<k>_points >= 2 for some k in 1..%d", N_TABLES);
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
    draw_noise(s);
    return MODEL_OK;
}

ModelStatus model_calculate_outputs(ModelInstance *inst) {
    Variables *v = model_variables(inst);
    ModelState *s = model_state(inst);
    Friction f;
    char why[512];
    double key[5];
    int i;
    bool same = s->peak_valid;
    if (current_friction(v, &f, why, sizeof why)) {
        s->peak_valid = false;
        model_log_error(inst, "quarter_car: %s", why);
        return MODEL_ERROR;
    }
    key[0] = (double)f.model;
    for (i = 0; i < 4; i++) key[i + 1] = f.p[i];
    v->v = s->v;
    v->omega = s->omega;
    v->x = s->x;
    v->slip = s->v > 0.0 ? (s->v - v->radius * s->omega) / s->v : 0.0;
    v->mu = friction_mu(&f, v->slip, NULL);
    v->v_meas = s->v + v->speed_noise_std * s->noise[0];
    v->omega_meas = s->omega + v->wheel_speed_noise_std * s->noise[1];
    v->stopped = s->stopped;
    /* the peak is recomputed only when the friction inputs change (the numeric one costs ~300 evaluations) */
    for (i = 0; i < 5 && same; i++) same = key[i] == s->peak_key[i];
    if (!same) {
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
        for (i = 0; i < 5; i++) s->peak_key[i] = key[i];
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
    const double ratio = h / SUBSTEP_MAX;
    const double nearest = floor(ratio + 0.5);
    /* ceil(ratio), except that a ratio within SUBSTEP_REL_TOL of an integer is that integer */
    const double nd = fmax(1.0, fabs(ratio - nearest) <= SUBSTEP_REL_TOL * ratio ? nearest : ceil(ratio));
    int n, k;
    double dt;
    if (s->stopped) return MODEL_OK;
    if (current_friction(p, &f, why, sizeof why)) { /* outputs were calculated first: only a restored state */
        model_log_error(inst, "quarter_car: %s", why);
        return MODEL_ERROR;
    }
    if (nd > 1e8) { /* also keeps the int conversion defined */
        model_log_error(inst, "quarter_car: communication step %g s needs %g substeps of 1e-4 s: expected h <= 1e4 s",
                        h, nd);
        return MODEL_ERROR;
    }
    n = (int)nd;
    dt = h / n;
    for (k = 0; k < n; k++) {
        const double v = s->v;
        const double w1 = solve_omega(&f, p, v, s->omega, dt, Tw);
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
    draw_noise(s);
    return MODEL_OK;
}

const char *model_state_problem(const Variables *v, const ModelState *s) {
    char problem[512];
    Friction f;
    int k;
    (void)s;
    /* no index or size in the state; a NaN anywhere surfaces as a non-finite output (framework check), but a
     * restored curve with mu < 0 could be integrated without being recalculated first */
    if (v->friction_model < 0 || v->friction_model > 2) return "friction_model outside 0..2";
    for (k = 1; k <= N_TABLES; k++) {
        const double *slip, *mu;
        if (table_params(v, k, &slip, &mu) != 0 && table_problem(v, k, &f.table, problem, sizeof problem))
            return "a given friction table is invalid";
    }
    if (current_friction(v, &f, problem, sizeof problem)) return "table_index names no given table";
    if (f.model != 2 && friction_negative_problem(f.model, f.p, problem, sizeof problem))
        return "friction inputs give mu < 0 on 0 <= slip <= 1";
    return NULL;
}
