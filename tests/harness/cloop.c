/*
 * cloop.c -- a small C co-simulation master for memory checking (valgrind) of the optislip FMUs.
 *
 * It dlopens each FMU binary (FMI 2.0 or 3.0 co-simulation) and runs a closed loop described by a plan
 * file written by tests/test_valgrind.py:
 *
 *   step 0.001
 *   maxsteps 100000
 *   fmu <version 2|3> <binary .so> <token> <resource URI>        (instance index = order of appearance)
 *   start <instance> <r|i|b> <vr> <value>                         (before initialisation)
 *   conn <src instance> <src vr> <dst instance> <dst vr>         (Float64 / Real)
 *   stop <instance> <vr>                                          (Boolean output: end of the run)
 *   watch <instance> <vr>                                         (Float64 output printed along the run)
 *
 * Coupling: Jacobi (every instance steps, then every connection is transferred), with one transfer after
 * initialisation. Besides the plain loop it exercises every memory path of the framework once per
 * instance: at the middle of the run get/serialize/deserialize/set/free FMU state; at the end
 * terminate, reset, re-initialise and free. Prints "steps <n>" and "out <instance> <vr> <value>" lines
 * (%.17g) for the connection sources and watched outputs at the end, "at <step> <instance> <vr> <value>" for
 * the watched outputs every 250 steps, and exits 0; any FMI error exits 2.
 */
#ifdef _WIN32
/* the same driver cross-compiled for Windows (tests/test_platforms.py runs it under wine64) */
#include <windows.h>
#define dlopen(path, flags) ((void *)LoadLibraryA(path))
#define dlsym(lib, name) ((void *)GetProcAddress((HMODULE)(lib), (name)))
#define dlclose(lib) FreeLibrary((HMODULE)(lib))
#define dlerror() "LoadLibraryA failed"
#else
#include <dlfcn.h>
#endif
#include <stdarg.h>
#include <stdbool.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define MAX_FMUS 8
#define MAX_LINES 512

typedef void *Handle;

typedef struct {
    void (*logger)(void *, const char *, int, const char *, const char *, ...);
    void *(*allocateMemory)(size_t, size_t);
    void (*freeMemory)(void *);
    void *stepFinished;
    void *componentEnvironment;
} Fmi2Callbacks;

typedef struct {
    int version;
    void *lib;
    Handle inst;
    char so[1024], token[256], resource[1024];
    /* FMI 2 */
    Handle (*i2)(const char *, int, const char *, const char *, const Fmi2Callbacks *, int, int);
    int (*setup2)(Handle, int, double, double, int, double);
    int (*getr2)(Handle, const uint32_t *, size_t, double *);
    int (*setr2)(Handle, const uint32_t *, size_t, const double *);
    int (*seti2)(Handle, const uint32_t *, size_t, const int *);
    int (*getb2)(Handle, const uint32_t *, size_t, int *);
    int (*setb2)(Handle, const uint32_t *, size_t, const int *);
    int (*step2)(Handle, double, double, int);
    /* FMI 3 */
    Handle (*i3)(const char *, const char *, const char *, bool, bool, bool, bool, const uint32_t *, size_t, void *,
                 void (*)(void *, int, const char *, const char *), void *);
    int (*enter3)(Handle, bool, double, double, bool, double);
    int (*getr3)(Handle, const uint32_t *, size_t, double *, size_t);
    int (*setr3)(Handle, const uint32_t *, size_t, const double *, size_t);
    int (*seti3)(Handle, const uint32_t *, size_t, const int32_t *, size_t);
    int (*getb3)(Handle, const uint32_t *, size_t, bool *, size_t);
    int (*setb3)(Handle, const uint32_t *, size_t, const bool *, size_t);
    int (*step3)(Handle, double, double, bool, bool *, bool *, bool *, double *);
    /* both */
    int (*enter2)(Handle);
    int (*exit_)(Handle);
    int (*term)(Handle);
    int (*reset)(Handle);
    void (*free_)(Handle);
    int (*gets)(Handle, void **);
    int (*sets)(Handle, void *);
    int (*frees)(Handle, void **);
    int (*size)(Handle, void *, size_t *);
    int (*ser)(Handle, void *, unsigned char *, size_t);
    int (*deser)(Handle, const unsigned char *, size_t, void **);
} Fmu;

typedef struct { int inst; char type; uint32_t vr; double value; } Start;
typedef struct { int src; uint32_t svr; int dst; uint32_t dvr; } Conn;

static Fmu fmus[MAX_FMUS];
static int n_fmus;
static Start starts[MAX_LINES];
static int n_starts;
static Conn conns[MAX_LINES];
static int n_conns;
static Conn watches[MAX_LINES]; /* src, svr: the watched output */
static int n_watches;
static int stop_inst = -1;
static uint32_t stop_vr;
static double step = 1e-3;
static long max_steps = 100000;

static void logger2(void *env, const char *name, int status, const char *cat, const char *msg, ...) {
    (void)env;
    (void)cat;
    if (status >= 3) fprintf(stderr, "[%s] status %d: %s\n", name, status, msg);
}

static void logger3(void *env, int status, const char *cat, const char *msg) {
    (void)env;
    (void)cat;
    if (status >= 3) fprintf(stderr, "[fmi3] status %d: %s\n", status, msg);
}

static const Fmi2Callbacks callbacks = {logger2, calloc, free, NULL, NULL};

static void *sym(Fmu *f, const char *name) {
    void *p = dlsym(f->lib, name);
    if (!p) {
        fprintf(stderr, "%s: missing symbol %s\n", f->so, name);
        exit(2);
    }
    return p;
}

static void check(int status, const char *what, int i) {
    if (status > 1) {
        fprintf(stderr, "instance %d: %s returned status %d\n", i, what, status);
        exit(2);
    }
}

static void load(Fmu *f) {
    const int v3 = f->version == 3;
    f->lib = dlopen(f->so, RTLD_NOW | RTLD_LOCAL);
    if (!f->lib) {
        fprintf(stderr, "dlopen %s: %s\n", f->so, dlerror());
        exit(2);
    }
#define S(field, n2, n3) *(void **)(&f->field) = sym(f, v3 ? n3 : n2)
    if (v3) {
        *(void **)(&f->i3) = sym(f, "fmi3InstantiateCoSimulation");
        *(void **)(&f->enter3) = sym(f, "fmi3EnterInitializationMode");
        *(void **)(&f->getr3) = sym(f, "fmi3GetFloat64");
        *(void **)(&f->setr3) = sym(f, "fmi3SetFloat64");
        *(void **)(&f->seti3) = sym(f, "fmi3SetInt32");
        *(void **)(&f->getb3) = sym(f, "fmi3GetBoolean");
        *(void **)(&f->setb3) = sym(f, "fmi3SetBoolean");
        *(void **)(&f->step3) = sym(f, "fmi3DoStep");
    } else {
        *(void **)(&f->i2) = sym(f, "fmi2Instantiate");
        *(void **)(&f->setup2) = sym(f, "fmi2SetupExperiment");
        *(void **)(&f->enter2) = sym(f, "fmi2EnterInitializationMode");
        *(void **)(&f->getr2) = sym(f, "fmi2GetReal");
        *(void **)(&f->setr2) = sym(f, "fmi2SetReal");
        *(void **)(&f->seti2) = sym(f, "fmi2SetInteger");
        *(void **)(&f->getb2) = sym(f, "fmi2GetBoolean");
        *(void **)(&f->setb2) = sym(f, "fmi2SetBoolean");
        *(void **)(&f->step2) = sym(f, "fmi2DoStep");
    }
    S(exit_, "fmi2ExitInitializationMode", "fmi3ExitInitializationMode");
    S(term, "fmi2Terminate", "fmi3Terminate");
    S(reset, "fmi2Reset", "fmi3Reset");
    S(free_, "fmi2FreeInstance", "fmi3FreeInstance");
    S(gets, "fmi2GetFMUstate", "fmi3GetFMUState");
    S(sets, "fmi2SetFMUstate", "fmi3SetFMUState");
    S(frees, "fmi2FreeFMUstate", "fmi3FreeFMUState");
    S(size, "fmi2SerializedFMUstateSize", "fmi3SerializedFMUStateSize");
    S(ser, "fmi2SerializeFMUstate", "fmi3SerializeFMUState");
    S(deser, "fmi2DeSerializeFMUstate", "fmi3DeserializeFMUState");
#undef S
}

static void instantiate(Fmu *f, int i) {
    char name[32];
    snprintf(name, sizeof name, "inst%d", i);
    if (f->version == 3)
        f->inst = f->i3(name, f->token, f->resource, false, false, false, false, NULL, 0, NULL, logger3, NULL);
    else
        f->inst = f->i2(name, 1, f->token, f->resource, &callbacks, 0, 0);
    if (!f->inst) {
        fprintf(stderr, "instance %d: instantiation failed\n", i);
        exit(2);
    }
}

static void set_starts(int i) {
    int k;
    Fmu *f = &fmus[i];
    for (k = 0; k < n_starts; k++) {
        const Start *s = &starts[k];
        if (s->inst != i) continue;
        if (s->type == 'r') {
            check(f->version == 3 ? f->setr3(f->inst, &s->vr, 1, &s->value, 1) : f->setr2(f->inst, &s->vr, 1, &s->value),
                  "set start (real)", i);
        } else if (s->type == 'i') {
            int32_t x = (int32_t)s->value;
            int y = (int)s->value;
            check(f->version == 3 ? f->seti3(f->inst, &s->vr, 1, &x, 1) : f->seti2(f->inst, &s->vr, 1, &y),
                  "set start (integer)", i);
        } else {
            bool x = s->value != 0.0;
            int y = s->value != 0.0;
            check(f->version == 3 ? f->setb3(f->inst, &s->vr, 1, &x, 1) : f->setb2(f->inst, &s->vr, 1, &y),
                  "set start (boolean)", i);
        }
    }
}

static void initialise(int i) {
    Fmu *f = &fmus[i];
    if (f->version == 3) {
        check(f->enter3(f->inst, false, 0.0, 0.0, false, 0.0), "enterInitializationMode", i);
    } else {
        check(f->setup2(f->inst, 0, 0.0, 0.0, 0, 0.0), "setupExperiment", i);
        check(f->enter2(f->inst), "enterInitializationMode", i);
    }
    check(f->exit_(f->inst), "exitInitializationMode", i);
}

static double get_real(int i, uint32_t vr) {
    double x = 0.0;
    Fmu *f = &fmus[i];
    check(f->version == 3 ? f->getr3(f->inst, &vr, 1, &x, 1) : f->getr2(f->inst, &vr, 1, &x), "get real", i);
    return x;
}

static void transfer(void) {
    double values[MAX_LINES];
    int k;
    for (k = 0; k < n_conns; k++) values[k] = get_real(conns[k].src, conns[k].svr);
    for (k = 0; k < n_conns; k++) {
        Fmu *f = &fmus[conns[k].dst];
        check(f->version == 3 ? f->setr3(f->inst, &conns[k].dvr, 1, &values[k], 1)
                              : f->setr2(f->inst, &conns[k].dvr, 1, &values[k]),
              "set input", conns[k].dst);
    }
}

static bool stopped(void) {
    Fmu *f;
    if (stop_inst < 0) return false;
    f = &fmus[stop_inst];
    if (f->version == 3) {
        bool b = false;
        check(f->getb3(f->inst, &stop_vr, 1, &b, 1), "get stop signal", stop_inst);
        return b;
    } else {
        int b = 0;
        check(f->getb2(f->inst, &stop_vr, 1, &b), "get stop signal", stop_inst);
        return b != 0;
    }
}

static void do_step(int i, double t) {
    Fmu *f = &fmus[i];
    if (f->version == 3) {
        bool ev = false, term = false, early = false;
        double last = 0.0;
        check(f->step3(f->inst, t, step, true, &ev, &term, &early, &last), "doStep", i);
    } else {
        check(f->step2(f->inst, t, step, 1), "doStep", i);
    }
}

/* get -> serialize -> deserialize -> set -> free (both states): the state paths, exactly restoring. */
static void state_round_trip(int i) {
    Fmu *f = &fmus[i];
    void *s1 = NULL, *s2 = NULL;
    size_t n = 0;
    unsigned char *bytes;
    check(f->gets(f->inst, &s1), "getFMUState", i);
    check(f->size(f->inst, s1, &n), "serializedFMUStateSize", i);
    bytes = (unsigned char *)malloc(n);
    check(f->ser(f->inst, s1, bytes, n), "serializeFMUState", i);
    if (f->deser(f->inst, bytes, n > 8 ? n - 8 : 0, &s2) < 3) { /* truncated: must be refused */
        fprintf(stderr, "instance %d: truncated state accepted\n", i);
        exit(2);
    }
    check(f->deser(f->inst, bytes, n, &s2), "deserializeFMUState", i);
    check(f->sets(f->inst, s2), "setFMUState", i);
    check(f->gets(f->inst, &s1), "getFMUState (reuse)", i); /* overwrite an existing state */
    check(f->frees(f->inst, &s1), "freeFMUState", i);
    check(f->frees(f->inst, &s2), "freeFMUState", i);
    free(bytes);
}

static int read_plan(const char *path) {
    char line[4096];
    FILE *fp = fopen(path, "r");
    if (!fp) {
        perror(path);
        return -1;
    }
    while (fgets(line, sizeof line, fp)) {
        char kw[32];
        if (sscanf(line, "%31s", kw) != 1) continue;
        if (!strcmp(kw, "step")) {
            sscanf(line, "%*s %lf", &step);
        } else if (!strcmp(kw, "maxsteps")) {
            sscanf(line, "%*s %ld", &max_steps);
        } else if (!strcmp(kw, "fmu") && n_fmus < MAX_FMUS) {
            Fmu *f = &fmus[n_fmus++];
            memset(f, 0, sizeof *f);
            if (sscanf(line, "%*s %d %1023s %255s %1023s", &f->version, f->so, f->token, f->resource) != 4) goto bad;
        } else if (!strcmp(kw, "start") && n_starts < MAX_LINES) {
            Start *s = &starts[n_starts++];
            unsigned vr;
            if (sscanf(line, "%*s %d %c %u %lf", &s->inst, &s->type, &vr, &s->value) != 4) goto bad;
            s->vr = vr;
        } else if (!strcmp(kw, "conn") && n_conns < MAX_LINES) {
            Conn *c = &conns[n_conns++];
            unsigned a, b;
            if (sscanf(line, "%*s %d %u %d %u", &c->src, &a, &c->dst, &b) != 4) goto bad;
            c->svr = a;
            c->dvr = b;
        } else if (!strcmp(kw, "watch") && n_watches < MAX_LINES) {
            unsigned vr;
            if (sscanf(line, "%*s %d %u", &watches[n_watches].src, &vr) != 2) goto bad;
            watches[n_watches++].svr = vr;
        } else if (!strcmp(kw, "stop")) {
            unsigned vr;
            if (sscanf(line, "%*s %d %u", &stop_inst, &vr) != 2) goto bad;
            stop_vr = vr;
        } else {
            goto bad;
        }
    }
    fclose(fp);
    return 0;
bad:
    fprintf(stderr, "%s: cannot parse line: %s", path, line);
    fclose(fp);
    return -1;
}

int main(int argc, char **argv) {
    int i, k;
    long n;
    if (argc != 2) {
        fprintf(stderr, "usage: %s PLAN\n", argv[0]);
        return 2;
    }
    if (read_plan(argv[1]) != 0) return 2;
    for (i = 0; i < n_fmus; i++) {
        load(&fmus[i]);
        instantiate(&fmus[i], i);
        set_starts(i);
    }
    for (i = 0; i < n_fmus; i++) initialise(i);
    transfer();
    for (n = 0; n < max_steps; n++) {
        const double t = (double)n * step;
        if (stopped()) break;
        if (n % 250 == 0)
            for (k = 0; k < n_watches; k++)
                printf("at %ld %d %u %.17g\n", n, watches[k].src, watches[k].svr, get_real(watches[k].src, watches[k].svr));
        for (i = 0; i < n_fmus; i++) do_step(i, t);
        transfer();
        if (n == 1000)
            for (i = 0; i < n_fmus; i++) state_round_trip(i);
    }
    printf("steps %ld\n", n);
    for (k = 0; k < n_conns; k++) printf("out %d %u %.17g\n", conns[k].src, conns[k].svr, get_real(conns[k].src, conns[k].svr));
    for (k = 0; k < n_watches; k++)
        printf("out %d %u %.17g\n", watches[k].src, watches[k].svr, get_real(watches[k].src, watches[k].svr));
    for (i = 0; i < n_fmus; i++) { /* the remaining life-cycle paths: terminate, reset, again, free */
        Fmu *f = &fmus[i];
        check(f->term(f->inst), "terminate", i);
        check(f->reset(f->inst), "reset", i);
        set_starts(i);
        initialise(i);
        do_step(i, 0.0);
        check(f->term(f->inst), "terminate", i);
        f->free_(f->inst);
        dlclose(f->lib);
    }
    return 0;
}
