/*
 * friction_check.h -- is a friction curve non-negative on the whole slip range 0 <= slip <= 1?
 * The C twin of common/friction_check.py (negative_friction_problems): the same criterion, the same
 * order of floating-point operations, so both refuse exactly the same parameter sets. A model lists
 * `include = ["friction_common"]` in model.toml and includes this header once.
 *
 * Burckhardt mu(l) = c1 (1 - exp(-c2 l)) - c3 l with c1, c2 >= 0 is concave with mu(0) = 0, so its
 * minimum on [0, 1] is at an end point: mu >= 0 on [0, 1]  <=>  mu(1) = c1 (1 - exp(-c2)) - c3 >= 0 (exact).
 *
 * Magic Formula mu(l) = D sin(C atan(phi(B l))), phi(b) = b - E (b - atan b), with B, C, D >= 0.
 * phi(0) = 0 and phi'(b) = 1 - E + E / (1 + b^2): for E <= 1 phi' > 0 (phi rises on [0, B]); for E > 1 phi
 * rises up to b0 = sqrt(1 / (E - 1)) and falls after it. So the image of [0, 1] under atan(phi(B l)) is the
 * interval [min(0, a_end), a_max], a_end = atan(phi(B)), a_max = atan(phi(min(B, b0))). With B, C, D > 0,
 * mu >= 0 on [0, 1] <=> sin(C a) >= 0 on that interval <=> a_end >= 0 and C a_max <= pi (exact; a grid
 * of 1001 points is not needed). B = 0, C = 0 or D = 0 give mu = 0 everywhere.
 */
#ifndef OPTISLIP_FRICTION_CHECK_H
#define OPTISLIP_FRICTION_CHECK_H

#include <math.h>
#include <stdbool.h>
#include <stdio.h>

#define FRICTION_CHECK_PI 3.14159265358979323846

static double friction_check_phi(double b, double E) { return b - E * (b - atan(b)); }

/* NULL-free: writes the first problem of the curve (model 0 Burckhardt: p = c1, c2, c3; model 1 Magic
 * Formula: p = B, C, D, E) into msg and returns true, or returns false if mu >= 0 on 0 <= slip <= 1. */
static bool friction_negative_problem(int model, const double p[4], char *msg, size_t n) {
    int i;
    for (i = 0; i < (model == 0 ? 3 : 4); i++) {
        if (!isfinite(p[i])) {
            snprintf(msg, n, "friction coefficient %d = %g: expected a finite value", i + 1, p[i]);
            return true;
        }
    }
    if (model == 0) {
        const double c1 = p[0], c2 = p[1], c3 = p[2];
        double mu1;
        if (c1 < 0.0 || c2 < 0.0) {
            snprintf(msg, n, "Burckhardt c1 = %.17g, c2 = %.17g: expected c1 >= 0 and c2 >= 0", c1, c2);
            return true;
        }
        mu1 = c1 * (1.0 - exp(-c2)) - c3;
        if (mu1 < 0.0) {
            snprintf(msg, n,
                     "Burckhardt c1 = %.17g, c2 = %.17g, c3 = %.17g give mu(slip = 1) = %.6g < 0 (negative friction "
                     "accelerates the vehicle): expected c3 <= c1 (1 - exp(-c2))", c1, c2, c3, mu1);
            return true;
        }
        return false;
    } else {
        const double B = p[0], C = p[1], D = p[2], E = p[3];
        double a_end, a_max, bm;
        if (B < 0.0 || C < 0.0 || D < 0.0) {
            snprintf(msg, n, "Magic Formula B = %.17g, C = %.17g, D = %.17g: expected B, C, D >= 0", B, C, D);
            return true;
        }
        if (B == 0.0 || C == 0.0 || D == 0.0) return false; /* mu = 0 everywhere */
        a_end = atan(friction_check_phi(B, E));
        if (a_end < 0.0) {
            snprintf(msg, n,
                     "Magic Formula B = %.17g, E = %.17g: phi(slip = 1) = B - E (B - atan B) < 0, so mu < 0 near full "
                     "slip (negative friction accelerates the vehicle): expected E <= B / (B - atan B)", B, E);
            return true;
        }
        bm = B;
        if (E > 1.0) {
            const double b0 = sqrt(1.0 / (E - 1.0));
            if (b0 < bm) bm = b0;
        }
        a_max = atan(friction_check_phi(bm, E));
        if (C * a_max > FRICTION_CHECK_PI) {
            snprintf(msg, n,
                     "Magic Formula B = %.17g, C = %.17g, E = %.17g: C atan(phi) reaches %.6g > pi on 0 <= slip <= 1, "
                     "so mu = D sin(C atan(phi)) < 0 there (negative friction accelerates the vehicle): expected "
                     "C atan(phi) <= pi", B, C, E, C * a_max);
            return true;
        }
        return false;
    }
}

#endif /* OPTISLIP_FRICTION_CHECK_H */
