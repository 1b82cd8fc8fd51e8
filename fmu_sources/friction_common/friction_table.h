/*
 * friction_table.h -- a tabulated friction curve mu(slip): a measured curve simulated as measured.
 * The C twin of common/friction.py Tabulated (same checks, same messages, same floating-point operations
 * in the same order, so both give the same numbers to the last bits). Self-contained C99, static inline
 * functions (a model that uses some of them compiles without unused-function warnings), no pointers inside
 * the struct (it may live in an FMU state). friction_curves.h dispatches model 2 to it.
 *
 * Points (slip_i, mu_i), i = 0..n-1, 2 <= n <= FRICTION_TABLE_MAX_POINTS, are refused unless: finite,
 * 0 <= slip <= 1 strictly increasing, 0 <= mu <= FRICTION_TABLE_MAX_MU, and exactly one peak: with p the
 * first point of largest mu, mu never decreases up to p and never increases after it. Plateaus are allowed
 * (equal neighbours on either side, a flat top too); two maxima with a dip between them are two peaks.
 *
 * Interpolation: monotone piecewise-cubic Hermite with Fritsch-Carlson slopes (Fritsch & Carlson 1980:
 * three-point average slopes, 0 where the secants change sign or vanish, then each interval's pair scaled
 * into the circle alpha^2 + beta^2 <= 9). Each interval is then monotone like its two points, so the curve
 * rises up to the peak point, falls after it, and its maximum is the peak point itself (slope 0 there).
 * mu(0): a table whose first slip is > 0 is anchored at the origin, the point (0, 0) is added in front (a
 * free-rolling tyre carries no force; holding mu_0 down to slip 0 would brake a wheel with no brake torque).
 * A table that gives slip_0 = 0 keeps its mu_0. Beyond the last point the last mu is held (slope 0); a NaN
 * slip reads the first point.
 */
#ifndef OPTISLIP_FRICTION_TABLE_H
#define OPTISLIP_FRICTION_TABLE_H

#include <math.h>
#include <stdio.h>

#define FRICTION_TABLE_MAX_POINTS 64
/* a larger friction coefficient is a unit error (as common/curve_csv.py MAX_MU) */
#define FRICTION_TABLE_MAX_MU 3.0

typedef struct {
    int n;    /* points held, the origin anchor included: 2..FRICTION_TABLE_MAX_POINTS + 1 */
    int peak; /* index of the peak point in slip/mu */
    int bad;  /* after a refusal: the given point (0-based) the message is about, -1 for the count */
    double slip[FRICTION_TABLE_MAX_POINTS + 1];
    double mu[FRICTION_TABLE_MAX_POINTS + 1];
    double slope[FRICTION_TABLE_MAX_POINTS + 1]; /* d mu / d slip at each point */
} FrictionTable;

/* Validate the n points and build t; NULL when valid, else a static message (t->bad names the point). */
static inline const char *friction_table_build(FrictionTable *t, int n, const double *slip, const double *mu) {
    double d[FRICTION_TABLE_MAX_POINTS];
    int i, k, off, m;
    t->n = 0;
    t->peak = 0;
    t->bad = -1;
    if (n < 2 || n > FRICTION_TABLE_MAX_POINTS) return "expected 2 to 64 points";
    for (i = 0; i < n; i++) {
        t->bad = i;
        if (!isfinite(slip[i]) || !isfinite(mu[i])) return "slip and mu must be finite numbers";
        if (slip[i] < 0.0 || slip[i] > 1.0) return "slip must lie in [0, 1]";
        if (i > 0 && !(slip[i] > slip[i - 1])) return "slip must be strictly increasing";
        if (mu[i] < 0.0) return "mu must be >= 0 (negative friction accelerates the vehicle)";
        if (mu[i] > FRICTION_TABLE_MAX_MU) return "mu must be <= 3 (a larger value is a unit error)";
    }
    k = 0;
    for (i = 1; i < n; i++)
        if (mu[i] > mu[k]) k = i;
    for (i = 1; i < n; i++) {
        t->bad = i;
        if (i <= k && mu[i] < mu[i - 1]) return "more than one peak: mu falls before the largest value";
        if (i > k && mu[i] > mu[i - 1]) return "more than one peak: mu rises after the largest value";
    }
    t->bad = -1;
    off = slip[0] > 0.0 ? 1 : 0;
    if (off) {
        t->slip[0] = 0.0;
        t->mu[0] = 0.0;
    }
    for (i = 0; i < n; i++) {
        t->slip[i + off] = slip[i];
        t->mu[i + off] = mu[i];
    }
    m = n + off;
    for (i = 0; i < m - 1; i++) d[i] = (t->mu[i + 1] - t->mu[i]) / (t->slip[i + 1] - t->slip[i]);
    t->slope[0] = d[0];
    t->slope[m - 1] = d[m - 2];
    for (i = 1; i < m - 1; i++) t->slope[i] = d[i - 1] * d[i] <= 0.0 ? 0.0 : 0.5 * (d[i - 1] + d[i]);
    for (i = 0; i < m - 1; i++) {
        if (d[i] == 0.0) {
            t->slope[i] = 0.0;
            t->slope[i + 1] = 0.0;
        } else {
            const double a = t->slope[i] / d[i], b = t->slope[i + 1] / d[i];
            const double r = a * a + b * b;
            if (r > 9.0) {
                const double tau = 3.0 / sqrt(r);
                t->slope[i] = tau * a * d[i];
                t->slope[i + 1] = tau * b * d[i];
            }
        }
    }
    t->n = m;
    t->peak = k + off;
    return NULL;
}

/* mu(lam) and, if dmu != NULL, d mu / d lam (a built table). */
static inline double friction_table_mu(const FrictionTable *t, double lam, double *dmu) {
    int lo = 0, hi = t->n - 1;
    double h, s, u, y0, y1, m0, m1;
    if (!(lam >= t->slip[0])) { /* below the first point (only a negative or NaN slip when anchored) */
        if (dmu) *dmu = 0.0;
        return t->mu[0];
    }
    if (lam >= t->slip[hi]) {
        if (dmu) *dmu = 0.0;
        return t->mu[hi];
    }
    while (hi - lo > 1) {
        const int mid = (lo + hi) / 2;
        if (t->slip[mid] <= lam) lo = mid;
        else hi = mid;
    }
    h = t->slip[lo + 1] - t->slip[lo];
    s = (lam - t->slip[lo]) / h;
    u = 1.0 - s;
    y0 = t->mu[lo];
    y1 = t->mu[lo + 1];
    m0 = t->slope[lo];
    m1 = t->slope[lo + 1];
    if (dmu) *dmu = 6.0 * s * u * (y1 - y0) / h + u * (1.0 - 3.0 * s) * m0 + s * (3.0 * s - 2.0) * m1;
    return y0 * ((1.0 + 2.0 * s) * u * u) + h * m0 * (s * u * u) + y1 * (s * s * (3.0 - 2.0 * s)) -
           h * m1 * (s * s * u);
}

/* The peak: the first point of largest mu (the interpolant never exceeds it). */
static inline void friction_table_peak(const FrictionTable *t, double *lam_star, double *mu_star) {
    *lam_star = t->slip[t->peak];
    *mu_star = t->mu[t->peak];
}

/* Build table number k (1-based, for the message) of a model's parameters table<k>_points, table<k>_slip_<i>,
 * table<k>_mu_<i> into t; NULL if valid, else msg filled with the problem naming the table and the point. */
static inline const char *friction_table_problem(FrictionTable *t, int k, int n, const double *slip, const double *mu,
                                                 char *msg, size_t size) {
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

#endif /* OPTISLIP_FRICTION_TABLE_H */
