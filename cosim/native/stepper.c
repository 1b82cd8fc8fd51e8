/*
 * stepper.c -- the native stepping kernel of cosim/master.py (backend "native").
 *
 * A generic interpreter of a flat op list that cosim/native.py builds from the master's plan: the same
 * FMI calls, in the same order, with the same value transfers as the Python loop that Master generates,
 * so that both backends give bit-identical results. Nothing here knows the braking system; the list
 * holds the FMUs' function pointers, instance handles, value-reference arrays and bus offsets.
 *
 * The bus is one array of doubles (outputs read, inputs set). The record is a row-major array of rows of
 * n_bus doubles (one row per communication point k). No allocation, no global state: two threads may run
 * two lists at once.
 *
 * Compiled once per machine by cosim/native.py with: cc -O2 -std=c99 -fPIC -shared -Wall -Wextra -Werror.
 */
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

/* Op codes (mirrored in cosim/native.py). */
enum {
    OP_GET_REAL2 = 1,  /* fmi2GetReal(handle, vr, n, bus + off) */
    OP_GET_REAL3 = 2,  /* fmi3GetFloat64(handle, vr, n, bus + off, n) */
    OP_GET_INT2 = 3,   /* fmi2GetInteger into int buf[n], then bus[slots[j]] = buf[j] */
    OP_GET_INT3 = 4,   /* fmi3GetInt32 into int32 buf[n], then bus[slots[j]] = buf[j] */
    OP_GET_BOOL2 = 5,  /* fmi2GetBoolean into int buf[n] (fmi2Boolean is int), converted as an int */
    OP_GET_BOOL3 = 6,  /* fmi3GetBoolean into bool buf[n], then bus[slots[j]] = buf[j] ? 1.0 : 0.0 */
    OP_COPY = 7,       /* bus[off] = bus[src] */
    OP_SET_REAL2 = 8,  /* fmi2SetReal(handle, vr, n, bus + off) */
    OP_SET_REAL3 = 9,  /* fmi3SetFloat64(handle, vr, n, bus + off, n) */
    OP_DOSTEP2 = 10,   /* fmi2DoStep(handle, k * h, h, fmi2True) */
    OP_DOSTEP3 = 11,   /* fmi3DoStep(handle, k * h, h, true, &eventHandlingNeeded, &terminate, &early, &last) */
    OP_STOP = 12,      /* if the Boolean at buf (n bytes wide: 4 = int, 1 = bool) is true: [record row k,] stop */
    OP_END = 13,       /* if k >= kend: [record row k,] return */
    OP_RECORD = 14,    /* record row k = the bus */
    OP_INC = 15        /* k += 1 */
};

/* Return codes of optislip_run (mirrored in cosim/native.py). */
enum {
    RUN_END = 0,       /* k reached kend (or a list run once, without looping, is done) */
    RUN_STOPPED = 1,   /* the stop signal was true */
    RUN_FAILED = 2,    /* an FMI call returned a status above Warning: *fail_op, *fail_status, *k_io */
    RUN_OVERFLOW = 3,  /* a record row outside the record buffer was asked for (a bug of the caller) */
    RUN_BAD_OP = 4     /* an unknown op code (a bug of the caller): *fail_op */
};

typedef void (*any_fn)(void);

/* One op; the layout is mirrored by a ctypes Structure in cosim/native.py (checked by optislip_op_size). */
typedef struct {
    int32_t code;
    int32_t n;              /* values in the call; OP_STOP: width of the Boolean in bytes */
    int64_t off;            /* bus offset: GET_REAL destination block, SET_REAL source block, COPY destination */
    int64_t src;            /* OP_COPY: source slot; OP_STOP / OP_END: 1 = record the row before returning */
    any_fn fn;              /* the FMI function */
    void *handle;           /* the FMU instance */
    const uint32_t *vr;     /* n value references */
    void *buf;              /* GET_INT / GET_BOOL: n values; OP_STOP: the Boolean to test */
    const int64_t *slots;   /* GET_INT / GET_BOOL: the bus slot of each value */
} optislip_op;

typedef int (*get_real2_t)(void *, const uint32_t *, size_t, double *);
typedef int (*get_int2_t)(void *, const uint32_t *, size_t, int *);
typedef int (*set_real2_t)(void *, const uint32_t *, size_t, const double *);
typedef int (*do_step2_t)(void *, double, double, int);
typedef int (*get_real3_t)(void *, const uint32_t *, size_t, double *, size_t);
typedef int (*get_int3_t)(void *, const uint32_t *, size_t, int32_t *, size_t);
typedef int (*get_bool3_t)(void *, const uint32_t *, size_t, bool *, size_t);
typedef int (*set_real3_t)(void *, const uint32_t *, size_t, const double *, size_t);
typedef int (*do_step3_t)(void *, double, double, bool, bool *, bool *, bool *, double *);

/* sizeof(optislip_op), so that Python can refuse a kernel whose layout differs from its Structure. */
int64_t optislip_op_size(void) { return (int64_t)sizeof(optislip_op); }

/*
 * Run ops[0 .. n_ops) from row *k_io on; with loop != 0 the list repeats until an OP_END / OP_STOP returns.
 * h is the communication step: the time of a doStep is (double)k * h, as Python's k * h (never summed).
 * On return *k_io is the current k. A status above Warning (1) stops the run at once (RUN_FAILED).
 */
int optislip_run(const optislip_op *ops, int64_t n_ops, int loop, double *bus, int64_t n_bus, double h,
                 double *rec, int64_t rec_rows, int64_t *k_io, int64_t kend, int64_t *fail_op, int *fail_status) {
    int64_t k = *k_io;
    const size_t row_bytes = (size_t)n_bus * sizeof(double);
    /* fmi3DoStep's out-arguments: the Python loop ignores them too (no event mode in co-simulation here). */
    bool event_needed = false, terminate = false, early_return = false;
    double last_time = 0.0;
    int st = 0;
    int64_t i = 0;

#define RECORD_ROW()                                                         \
    do {                                                                     \
        if (k < 0 || k >= rec_rows) { *k_io = k; *fail_op = i; return RUN_OVERFLOW; } \
        memcpy(rec + k * n_bus, bus, row_bytes);                             \
    } while (0)

    for (;;) {
        for (i = 0; i < n_ops; i++) {
            const optislip_op *op = &ops[i];
            switch (op->code) {
            case OP_GET_REAL2:
                st = ((get_real2_t)op->fn)(op->handle, op->vr, (size_t)op->n, bus + op->off);
                break;
            case OP_GET_REAL3:
                st = ((get_real3_t)op->fn)(op->handle, op->vr, (size_t)op->n, bus + op->off, (size_t)op->n);
                break;
            case OP_GET_INT2:
            case OP_GET_BOOL2: {
                int *b = (int *)op->buf;
                st = ((get_int2_t)op->fn)(op->handle, op->vr, (size_t)op->n, b);
                if (st > 1) break;
                for (int32_t j = 0; j < op->n; j++) bus[op->slots[j]] = (double)b[j];
                break;
            }
            case OP_GET_INT3: {
                int32_t *b = (int32_t *)op->buf;
                st = ((get_int3_t)op->fn)(op->handle, op->vr, (size_t)op->n, b, (size_t)op->n);
                if (st > 1) break;
                for (int32_t j = 0; j < op->n; j++) bus[op->slots[j]] = (double)b[j];
                break;
            }
            case OP_GET_BOOL3: {
                st = ((get_bool3_t)op->fn)(op->handle, op->vr, (size_t)op->n, (bool *)op->buf, (size_t)op->n);
                if (st > 1) break;
                /* read as bytes: ctypes' c_bool reads a byte and tests it for non-zero */
                const unsigned char *b = (const unsigned char *)op->buf;
                for (int32_t j = 0; j < op->n; j++) bus[op->slots[j]] = b[j] ? 1.0 : 0.0;
                break;
            }
            case OP_COPY:
                bus[op->off] = bus[op->src];
                st = 0;
                break;
            case OP_SET_REAL2:
                st = ((set_real2_t)op->fn)(op->handle, op->vr, (size_t)op->n, bus + op->off);
                break;
            case OP_SET_REAL3:
                st = ((set_real3_t)op->fn)(op->handle, op->vr, (size_t)op->n, bus + op->off, (size_t)op->n);
                break;
            case OP_DOSTEP2:
                st = ((do_step2_t)op->fn)(op->handle, (double)k * h, h, 1);
                break;
            case OP_DOSTEP3:
                st = ((do_step3_t)op->fn)(op->handle, (double)k * h, h, true, &event_needed, &terminate,
                                          &early_return, &last_time);
                break;
            case OP_STOP: {
                const unsigned char *p = (const unsigned char *)op->buf;
                bool on = false;
                for (int32_t j = 0; j < op->n; j++) on = on || p[j] != 0;  /* any byte set = non-zero */
                if (on) {
                    if (op->src) RECORD_ROW();
                    *k_io = k;
                    return RUN_STOPPED;
                }
                st = 0;
                break;
            }
            case OP_END:
                if (k >= kend) {
                    if (op->src) RECORD_ROW();
                    *k_io = k;
                    return RUN_END;
                }
                st = 0;
                break;
            case OP_RECORD:
                RECORD_ROW();
                st = 0;
                break;
            case OP_INC:
                k += 1;
                st = 0;
                break;
            default:
                *k_io = k;
                *fail_op = i;
                return RUN_BAD_OP;
            }
            if (st > 1) {
                *k_io = k;
                *fail_op = i;
                *fail_status = st;
                return RUN_FAILED;
            }
        }
        if (!loop) break;
    }
#undef RECORD_ROW
    *k_io = k;
    return RUN_END;
}

/* The arguments of optislip_run in one struct (layout mirrored by RunArgs in cosim/native.py): a caller that
 * runs a short list once per step from Python (cosim/rollout.py) passes one pointer; ctypes converting the 12
 * arguments of optislip_run costs ~3 us a call. */
typedef struct {
    const optislip_op *ops;
    int64_t n_ops;
    int64_t loop;
    double *bus;
    int64_t n_bus;
    double h;
    double *rec;
    int64_t rec_rows;
    int64_t *k_io;
    int64_t kend;
    int64_t *fail_op;
    int *fail_status;
} optislip_args;

int64_t optislip_args_size(void) { return (int64_t)sizeof(optislip_args); }

int optislip_run_args(const optislip_args *a) {
    return optislip_run(a->ops, a->n_ops, (int)a->loop, a->bus, a->n_bus, a->h, a->rec, a->rec_rows, a->k_io, a->kend,
                        a->fail_op, a->fail_status);
}
