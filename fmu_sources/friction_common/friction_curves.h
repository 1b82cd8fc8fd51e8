/*
 * friction_curves.h -- the friction curves mu(slip) of the C models (quarter_car, wheel): Burckhardt
 * (model 0), the Pacejka Magic Formula (model 1) and tabulated curves (model 2, friction_table.h), their
 * slope and their peak on 0 <= slip <= 1. The C twin of common/friction.py (Burckhardt, MagicFormula,
 * Tabulated). A model lists `include = ["friction_common"]`
 * in model.toml and includes this header; the functions are static inline, so a model that uses only some
 * of them compiles without unused-function warnings.
 *
 * A new curve family is one more `model` value: a branch in friction_mu and friction_peak (and in
 * friction_check.h), with the parameters in Friction.p.
 */
#ifndef OPTISLIP_FRICTION_CURVES_H
#define OPTISLIP_FRICTION_CURVES_H

#include <math.h>
#include <stdbool.h>

#include "friction_table.h"

#define FRICTION_PEAK_GRID 200 /* Magic Formula peak: grid intervals on [0, 1] before golden section */
#define FRICTION_PEAK_KEY 5    /* doubles of a peak-cache key: model, p[0..3] */

typedef struct {
    int model;   /* 0 Burckhardt (p = c1, c2, c3, 0), 1 Magic Formula (p = B, C, D, E), 2 tabulated */
    double p[4]; /* model 2: p = table number, 0, 0, 0 (the peak-cache key) */
    FrictionTable table; /* model 2 only: the table in force (friction_use_table) */
} Friction;

/* The curve selected by `model` from the friction inputs every braking model carries (same names as the
 * runway's outputs); the coefficients of the other family are ignored. */
static inline Friction friction_make(int model, double c1, double c2, double c3, double B, double C, double D,
                                     double E) {
    Friction f;
    f.model = model;
    if (model == 0) {
        f.p[0] = c1;
        f.p[1] = c2;
        f.p[2] = c3;
        f.p[3] = 0.0;
    } else {
        f.p[0] = B;
        f.p[1] = C;
        f.p[2] = D;
        f.p[3] = E;
    }
    return f;
}

/* Model 2: the curve of table number `number`, already built and checked (friction_table_problem). */
static inline void friction_use_table(Friction *f, const FrictionTable *t, int number) {
    f->model = 2;
    f->p[0] = (double)number;
    f->p[1] = f->p[2] = f->p[3] = 0.0;
    f->table = *t;
}

/* ---- model 2: the friction tables a model holds as parameters ---- */

#define FRICTION_TABLES 4 /* tables table1..table4 of a model (parameters table<k>_points, _slip, _mu) */

/* A model's tables, read from its Variables by FRICTION_TABLE_SET (a view for one call: never kept). */
typedef struct {
    int points[FRICTION_TABLES]; /* 0: table not given */
    const double *slip[FRICTION_TABLES];
    const double *mu[FRICTION_TABLES];
} FrictionTableSet;

/* The tables of a Variables struct with the fields table<k>_points, table<k>_slip[], table<k>_mu[] (model.toml
 * rows with size = FRICTION_TABLE_MAX_POINTS; quarter_car and wheel carry the same rows). */
#define FRICTION_TABLE_SET(v)                                                                                     \
    {{(int)(v)->table1_points, (int)(v)->table2_points, (int)(v)->table3_points, (int)(v)->table4_points},        \
     {(v)->table1_slip, (v)->table2_slip, (v)->table3_slip, (v)->table4_slip},                                    \
     {(v)->table1_mu, (v)->table2_mu, (v)->table3_mu, (v)->table4_mu}}

/* Build table k (1..FRICTION_TABLES) into t; NULL, or the problem (table, point, reason) in msg. */
static inline const char *friction_table_set_build(const FrictionTableSet *ts, int k, FrictionTable *t, char *msg,
                                                   size_t size) {
    return friction_table_problem(t, k, ts->points[k - 1], ts->slip[k - 1], ts->mu[k - 1], msg, size);
}

/* The friction parameters of a plant at initialization: the model number is 0..2, every given table is valid
 * (checked even when the model runs a formula: it is what the importer asked for) and model 2 has one: NULL, or
 * the first problem in msg. */
static inline const char *friction_parameters_problem(const FrictionTableSet *ts, int model, char *msg, size_t size) {
    FrictionTable t;
    int k, given = 0;
    if (model < 0 || model > 2) {
        snprintf(msg, size, "parameter friction_model = %d: expected 0 (Burckhardt), 1 (Magic Formula) or 2 "
                 "(tabulated)", model);
        return msg;
    }
    for (k = 1; k <= FRICTION_TABLES; k++) {
        if (ts->points[k - 1] == 0) continue;
        given++;
        if (friction_table_set_build(ts, k, &t, msg, size)) return msg;
    }
    if (model == 2 && !given) {
        snprintf(msg, size, "parameter friction_model = 2 (tabulated) but no table is given: expected "
                 "table<k>_points >= 2 for some k in 1..%d", FRICTION_TABLES);
        return msg;
    }
    return NULL;
}

/* Model 2: the curve of the table that the input `index` names (a Real holding 1..FRICTION_TABLES, since
 * connections are real-valued), built into f; NULL, or the problem in msg. Rebuilt per call (O(64)). */
static inline const char *friction_make_table(Friction *f, const FrictionTableSet *ts, double index, char *msg,
                                              size_t size) {
    FrictionTable t;
    const int k = index >= 1.0 && index <= FRICTION_TABLES && index == floor(index) ? (int)index : 0;
    if (!k || ts->points[k - 1] == 0) {
        snprintf(msg, size, "input table_index = %.17g: expected the number of a given table (1..%d with "
                 "table<k>_points > 0)", index, FRICTION_TABLES);
        return msg;
    }
    if (friction_table_set_build(ts, k, &t, msg, size)) return msg;
    friction_use_table(f, &t, k);
    return NULL;
}

/* The curve of the friction inputs into f: models 0 and 1 from the coefficients, model 2 the table `index`
 * names; NULL, or the problem in msg. */
static inline const char *friction_from_inputs(Friction *f, int model, double c1, double c2, double c3, double B,
                                               double C, double D, double E, double index,
                                               const FrictionTableSet *ts, char *msg, size_t size) {
    if (model == 2) return friction_make_table(f, ts, index, msg, size);
    *f = friction_make(model, c1, c2, c3, B, C, D, E);
    return NULL;
}

/* friction_from_inputs of a Variables struct v with the friction variables of quarter_car and wheel
 * (friction_model, c1..c3, mf_B..mf_E, table_index and the tables). */
#define FRICTION_FROM_VARIABLES(v, f, msg, size)                                                                  \
    friction_from_inputs((f), (v)->friction_model, (v)->c1, (v)->c2, (v)->c3, (v)->mf_B, (v)->mf_C, (v)->mf_D,  \
                         (v)->mf_E, (v)->table_index, &(const FrictionTableSet)FRICTION_TABLE_SET(v), (msg), (size))

/* mu(lam) and, if dmu != NULL, d mu / d lam. */
static inline double friction_mu(const Friction *f, double lam, double *dmu) {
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

/* Peak of the curve on [0, 1]: closed form for Burckhardt (clamped), grid + golden section for the
 * Magic Formula. */
static inline void friction_peak(const Friction *f, double *lam_star, double *mu_star) {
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
        for (i = 1; i <= FRICTION_PEAK_GRID; i++) {
            const double m = friction_mu(f, (double)i / FRICTION_PEAK_GRID, NULL);
            if (m > best_mu) {
                best_mu = m;
                best = i;
            }
        }
        a = best > 0 ? (double)(best - 1) / FRICTION_PEAK_GRID : 0.0;
        b = best < FRICTION_PEAK_GRID ? (double)(best + 1) / FRICTION_PEAK_GRID : 1.0;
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
        if (friction_mu(f, (double)best / FRICTION_PEAK_GRID, NULL) > friction_mu(f, lam, NULL)) {
            lam = (double)best / FRICTION_PEAK_GRID;
        }
    }
    *lam_star = lam;
    *mu_star = friction_mu(f, lam, NULL);
}

/* The peak cache of a model: its ModelState holds key[FRICTION_PEAK_KEY] and a valid flag, because the
 * numeric peak costs ~300 curve evaluations and the inputs change only at surface changes. */
static inline bool friction_key_matches(const Friction *f, const double key[FRICTION_PEAK_KEY], bool valid) {
    const double k[FRICTION_PEAK_KEY] = {(double)f->model, f->p[0], f->p[1], f->p[2], f->p[3]};
    int i;
    for (i = 0; i < FRICTION_PEAK_KEY && valid; i++) valid = k[i] == key[i];
    return valid;
}

static inline void friction_key_store(const Friction *f, double key[FRICTION_PEAK_KEY]) {
    key[0] = (double)f->model;
    key[1] = f->p[0];
    key[2] = f->p[1];
    key[3] = f->p[2];
    key[4] = f->p[3];
}

#endif /* OPTISLIP_FRICTION_CURVES_H */
