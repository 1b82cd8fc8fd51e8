/*
 * plausibility.h -- the physical plausibility checks of an estimator's (slip, friction) pairs, shared by
 * slip_estimator and rls_estimator (estimator/inversion.py classify_pair and PlausibilityMonitor are the Python
 * reference of exactly this; docs/contracts.md "Status").
 *
 * A pair is
 *   locked        lambda >= LOCK_SLIP: every locked pair is (1, Tw/(r N)) whatever the surface, so it carries no
 *                 information on lambda*: not used, the last estimate is held;
 * and, judged on the medians (lambda_bar, mu_bar) over this pair and the latest PLAUSIBILITY_PAIRS - 1 pairs
 * before it (a single pair's mu carries J times the differentiated wheel-speed noise, which on a noisy encoder
 * crosses MU_MAX or MU_FREE every few hundred pairs, and one glitch or the step into and out of a lock gives one
 * huge value: neither moves a median, while a wrong parameter moves them all),
 *   implausible   mu_bar > MU_MAX (no tyre), or mu_bar < MU_BRAKING_MIN while braking (mu_torque > MU_TORQUE_BRAKING):
 *                 wrong mass, inertia, radius or normal_force;
 *   inconsistent  lambda_bar < -SLIP_NOISE (an unpowered wheel never turns faster than the ground), or
 *                 lambda_bar > SLIP_NOISE while no friction force acts (|mu_bar| < MU_FREE): radius wrong.
 * A bad pair invalidates the estimate for a number of pairs the model chooses (while it can still act on the
 * estimate). A fault score (+FAULT_HIT per bad pair, -1 per plausible pair, floor 0) reaching FAULT_LATCH latches
 * the reason (a parameter error: 5 bad pairs in a row, or more than 1 in 11 for long) until reset: the output stays
 * at the fallback. Isolated noisy pairs never latch.
 *
 * The model includes this after estimator_sampling.h; its ModelState needs bad_left, bad_status, bad_run and fault
 * (Int32).
 */
#ifndef OPTISLIP_PLAUSIBILITY_H
#define OPTISLIP_PLAUSIBILITY_H

#include <math.h>

#define LOCK_SLIP 0.98
#define MU_MAX 1.3
#define MU_BRAKING_MIN (-0.1)
#define MU_TORQUE_BRAKING 0.02
#define SLIP_NOISE 0.05
#define MU_FREE 0.01
#define PLAUSIBILITY_PAIRS 10 /* pairs (this one and the latest before it) whose medians are judged */
#define FAULT_HIT 10   /* fault score added per bad pair */
#define FAULT_LATCH 50 /* score that latches the fault: 5 bad pairs in a row, or a bad rate above 1/11 */

/* No bad pair seen (model_reset). */
static void plausibility_reset(ModelState *s) {
    s->bad_left = 0;
    s->bad_status = STATUS_ESTIMATING;
    s->bad_run = 0;
    s->fault = STATUS_ESTIMATING;
}

/* Median of x[0..n-1] (n >= 1; sorted in place, insertion sort: n <= PLAUSIBILITY_PAIRS). */
static double plausibility_median(double *x, int n) {
    int i, j;
    for (i = 1; i < n; i++) {
        const double key = x[i];
        for (j = i - 1; j >= 0 && x[j] > key; j--) x[j + 1] = x[j];
        x[j + 1] = key;
    }
    return n % 2 ? x[n / 2] : 0.5 * (x[n / 2 - 1] + x[n / 2]);
}

/* The class of a new pair (STATUS_ESTIMATING: plausible); mu_torque = Tw / (r N) of the pair. The earlier pairs are
 * a ring ring_lam/ring_mu of `capacity` slots holding `fill` pairs, the next to be written at `head` (before the
 * ring is full head == fill, so the latest are always just before head). */
static int plausibility_class(double lam, double mu, double mu_torque, const double *ring_lam, const double *ring_mu,
                              int head, int fill, int capacity) {
    const int earlier = fill < PLAUSIBILITY_PAIRS - 1 ? fill : PLAUSIBILITY_PAIRS - 1;
    double lams[PLAUSIBILITY_PAIRS], mus[PLAUSIBILITY_PAIRS];
    int i;
    if (lam >= LOCK_SLIP) return STATUS_WHEEL_LOCKED;
    lams[0] = lam;
    mus[0] = mu;
    for (i = 0; i < earlier; i++) {
        const int j = (head - 1 - i + capacity) % capacity;
        lams[i + 1] = ring_lam[j];
        mus[i + 1] = ring_mu[j];
    }
    lam = plausibility_median(lams, earlier + 1);
    mu = plausibility_median(mus, earlier + 1);
    if (mu > MU_MAX || (mu < MU_BRAKING_MIN && mu_torque > MU_TORQUE_BRAKING)) return STATUS_IMPLAUSIBLE_FRICTION;
    /* an unpowered wheel never turns faster than the ground, and one that transmits no friction force
     * rolls freely: otherwise the radius (or a speed signal) is wrong */
    if (lam < -SLIP_NOISE || (lam > SLIP_NOISE && fabs(mu) < MU_FREE)) return STATUS_SLIP_INCONSISTENT;
    return STATUS_ESTIMATING;
}

/* Book a non-locked pair of class cls: a bad one blocks the estimate for `block_pairs` pairs and scores towards the
 * latched fault (logged once, when it latches); a plausible one works both off. */
static void plausibility_note(ModelInstance *inst, ModelState *s, double t, int cls, double lam, double mu,
                              int block_pairs, double fallback) {
    if (cls != STATUS_ESTIMATING) {
        s->bad_left = block_pairs;
        s->bad_status = cls;
        if (s->bad_run < FAULT_LATCH) s->bad_run += FAULT_HIT;
        if (s->bad_run >= FAULT_LATCH && s->fault == STATUS_ESTIMATING) {
            s->fault = cls;
            model_log_warning(inst, "t = %.6g s: implausible (slip, friction) pairs persist, the latest (%g, %g): "
                              "%s; the output stays at fallback_slip_opt = %g until reset", t, lam, mu,
                              status_text(cls), fallback);
        }
    } else {
        if (s->bad_run > 0) s->bad_run--;
        if (s->bad_left > 0) s->bad_left--;
    }
}

/* Whether the estimate is blocked (a latched fault, or a bad pair still within its block), and the status then. */
static bool plausibility_blocked(const ModelState *s, int *status) {
    if (s->fault != STATUS_ESTIMATING) {
        *status = s->fault;
        return true;
    }
    if (s->bad_left > 0) {
        *status = s->bad_status;
        return true;
    }
    return false;
}

/* The state checks of the fields above (model_state_problem); block_max is the largest block_pairs used. */
static const char *plausibility_state_problem(const ModelState *s, int block_max) {
    if (s->bad_left < 0 || s->bad_left > block_max) return "bad_left outside its range";
    if (s->bad_run < 0 || s->bad_run > FAULT_LATCH + FAULT_HIT) return "fault score outside its range";
    if (s->fault < STATUS_ESTIMATING || s->fault > STATUS_HELD_STATIC) return "fault status outside the enumeration";
    if (s->bad_status < STATUS_ESTIMATING || s->bad_status > STATUS_HELD_STATIC) return "bad status outside the enumeration";
    return NULL;
}

#endif
