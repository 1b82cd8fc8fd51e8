/*
 * friction_curves.h -- the friction curves mu(slip) of the C models (quarter_car, wheel): Burckhardt
 * (model 0) and the Pacejka Magic Formula (model 1), their slope and their peak on 0 <= slip <= 1.
 * The C twin of common/friction.py (Burckhardt, MagicFormula). A model lists `include = ["friction_common"]`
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

#define FRICTION_PEAK_GRID 200 /* Magic Formula peak: grid intervals on [0, 1] before golden section */
#define FRICTION_PEAK_KEY 5    /* doubles of a peak-cache key: model, p[0..3] */

typedef struct {
    int model;   /* 0 Burckhardt (p = c1, c2, c3, 0), 1 Magic Formula (p = B, C, D, E) */
    double p[4];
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

/* mu(lam) and, if dmu != NULL, d mu / d lam. */
static inline double friction_mu(const Friction *f, double lam, double *dmu) {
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
