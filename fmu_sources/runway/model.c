/*
 * runway -- friction-surface schedule (docs/contracts.md "runway FMU").
 * Segment i (1..n_segments) is in force until t >= seg{i}_end (end_kind 1, time) or
 * x >= seg{i}_end (end_kind 2, distance); the index only moves forward. Outputs are the
 * coefficients of the segment in force; the other family's outputs keep their start values (model.toml).
 * Every output is calculated at initialization (never initial="exact" in the model description).
 * Evaluated on every get after x is set (direct feedthrough on x) and at the end of each step.
 */
#include <math.h>

#include "model.h"
#include "friction_check.h"

#define MAX_SEGMENTS 8
/* time-ended segments: accept the master's roundoff in t = k h (as the framework's time check) */
#define TIME_REL_TOL 1e-9

typedef struct {
    int32_t model;
    int32_t table;
    double p[4];
    int32_t end_kind;
    double end;
} Segment;

#define SEGMENT_CASE(i)                                                                                           \
    case i:                                                                                                       \
        s.model = v->seg##i##_model;                                                                              \
        s.table = v->seg##i##_table;                                                                              \
        s.p[0] = v->seg##i##_p1;                                                                                  \
        s.p[1] = v->seg##i##_p2;                                                                                  \
        s.p[2] = v->seg##i##_p3;                                                                                  \
        s.p[3] = v->seg##i##_p4;                                                                                  \
        s.end_kind = v->seg##i##_end_kind;                                                                        \
        s.end = v->seg##i##_end;                                                                                  \
        break;

static Segment get_segment(const Variables *v, int i) {
    Segment s = {0, 1, {0.0, 0.0, 0.0, 0.0}, 0, 0.0};
    switch (i) {
        SEGMENT_CASE(1)
        SEGMENT_CASE(2)
        SEGMENT_CASE(3)
        SEGMENT_CASE(4)
        SEGMENT_CASE(5)
        SEGMENT_CASE(6)
        SEGMENT_CASE(7)
        SEGMENT_CASE(8)
    default: break;
    }
    return s;
}

static bool segment_ended(const Segment *s, double t, double x) {
    if (s->end_kind == 1) return t >= s->end - TIME_REL_TOL * fmax(1.0, fabs(s->end));
    if (s->end_kind == 2) return x >= s->end;
    return false;
}

void model_reset(ModelInstance *inst) { model_state(inst)->segment = 1; }

ModelStatus model_initialize(ModelInstance *inst) {
    const Variables *v = model_variables(inst);
    int i;
    if (v->n_segments < 1 || v->n_segments > MAX_SEGMENTS) {
        model_log_error(inst, "runway: parameter n_segments = %d: expected 1..%d", (int)v->n_segments, MAX_SEGMENTS);
        return MODEL_ERROR;
    }
    for (i = 1; i <= v->n_segments; i++) {
        const Segment s = get_segment(v, i);
        int j;
        if (s.model < 0 || s.model > 2) {
            model_log_error(inst, "runway: parameter seg%d_model = %d: expected 0 (Burckhardt), 1 (Magic Formula) or 2 "
                            "(tabulated)", i, (int)s.model);
            return MODEL_ERROR;
        }
        for (j = 0; j < 4; j++) {
            if (!isfinite(s.p[j])) {
                model_log_error(inst, "runway: parameter seg%d_p%d = %g must be finite", i, j + 1, s.p[j]);
                return MODEL_ERROR;
            }
        }
        if (s.model == 0 && (s.p[0] < 0.0 || s.p[1] < 0.0 || s.p[2] < 0.0)) {
            model_log_error(inst, "runway: Burckhardt segment %d: c1, c2, c3 = %g, %g, %g must be >= 0", i, s.p[0],
                            s.p[1], s.p[2]);
            return MODEL_ERROR;
        }
        if (s.model == 1 && (s.p[0] < 0.0 || s.p[1] < 0.0 || s.p[2] < 0.0)) {
            model_log_error(inst, "runway: Magic Formula segment %d: B, C, D = %g, %g, %g must be >= 0", i, s.p[0],
                            s.p[1], s.p[2]);
            return MODEL_ERROR;
        }
        if (s.model != 2) {
            char problem[512];
            /* the plant refuses such a curve too; refusing the schedule names the segment */
            if (friction_negative_problem(s.model, s.p, problem, sizeof problem)) {
                model_log_error(inst, "runway: segment %d (parameters seg%d_p1..p4): %s", i, i, problem);
                return MODEL_ERROR;
            }
        }
        if (i < v->n_segments && s.end_kind == 0) {
            model_log_error(inst,
                            "runway: parameter seg%d_end_kind = 0 (never ends) but segment %d of %d is not the last: "
                            "expected 1 (time) or 2 (distance)", i, i, (int)v->n_segments);
            return MODEL_ERROR;
        }
        if (s.end_kind != 0 && !(isfinite(s.end) && s.end >= 0.0)) {
            model_log_error(inst, "runway: parameter seg%d_end = %g must be finite and >= 0", i, s.end);
            return MODEL_ERROR;
        }
    }
    model_state(inst)->segment = 1;
    return MODEL_OK;
}

ModelStatus model_calculate_outputs(ModelInstance *inst) {
    Variables *v = model_variables(inst);
    ModelState *st = model_state(inst);
    const double t = model_time(inst);
    Segment s;
    while (st->segment < v->n_segments) {
        const Segment cur = get_segment(v, st->segment);
        if (!segment_ended(&cur, t, v->x)) break;
        st->segment++;
    }
    s = get_segment(v, st->segment);
    if (s.model == 2) {
        v->table_index = (double)s.table;
    } else if (s.model == 0) {
        v->c1 = s.p[0];
        v->c2 = s.p[1];
        v->c3 = s.p[2];
    } else {
        v->mf_B = s.p[0];
        v->mf_C = s.p[1];
        v->mf_D = s.p[2];
        v->mf_E = s.p[3];
    }
    v->segment = st->segment;
    return MODEL_OK;
}

ModelStatus model_do_step(ModelInstance *inst, double t, double h) {
    /* nothing integrates: the schedule is re-evaluated at t + h by model_calculate_outputs */
    (void)inst;
    (void)t;
    (void)h;
    return MODEL_OK;
}

const char *model_state_problem(const Variables *v, const ModelState *s) {
    if (v->n_segments < 1 || v->n_segments > MAX_SEGMENTS) return "n_segments outside 1..8";
    if (s->segment < 1 || s->segment > v->n_segments) return "segment index outside 1..n_segments";
    return NULL;
}
