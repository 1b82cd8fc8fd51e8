/*
 * framework.c -- the FMI-version independent part of the optislip framework: instance life
 * cycle, the call-state machine, logging, the generic get/set driven by the generated variable
 * table, and FMU state get/set/serialize (a memcpy of the pointer-free FmuCore).
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define FRAMEWORK_VARIABLE_TABLE /* variables.h: emit the table and the start values here only */
#include "framework.h"

/* Roundoff allowed between the master's communication point and the FMU's own time. */
#define TIME_REL_TOL 1e-9

static const char *state_name(uint32_t s) {
    switch (s) {
    case ST_INSTANTIATED: return "Instantiated";
    case ST_INIT: return "InitializationMode";
    case ST_STEP: return "StepMode";
    case ST_EVENT: return "EventMode";
    case ST_TERMINATED: return "Terminated";
    case ST_ERROR: return "Error";
    case ST_FATAL: return "Fatal";
    default: return "unknown";
    }
}

uint32_t fw_token_hash(const char *token) {
    /* FNV-1a: ties a serialized state to the model that wrote it. */
    uint32_t h = 2166136261u;
    const unsigned char *p = (const unsigned char *)token;
    while (*p) {
        h ^= *p++;
        h *= 16777619u;
    }
    return h;
}

static void fw_vlog(ModelInstance *inst, int status, const char *category, const char *fmt, va_list ap) {
    char buf[1024];
    if (!inst || !inst->log) return;
    if (status < FW_ERROR) {
        /* Errors always reach the importer; the rest only when logging and the category are on. */
        uint32_t cat = status == FW_WARNING ? LOG_CAT_WARNING : LOG_CAT_EVENTS;
        if (!inst->logging_on || !(inst->log_categories & cat)) return;
    }
    vsnprintf(buf, sizeof buf, fmt, ap);
    inst->log(inst, status, category, buf);
}

void fw_log(ModelInstance *inst, int status, const char *category, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    fw_vlog(inst, status, category, fmt, ap);
    va_end(ap);
}

void model_log_error(ModelInstance *inst, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    fw_vlog(inst, FW_ERROR, "logStatusError", fmt, ap);
    va_end(ap);
}

void model_log_warning(ModelInstance *inst, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    fw_vlog(inst, FW_WARNING, "logStatusWarning", fmt, ap);
    va_end(ap);
}

void model_log_info(ModelInstance *inst, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    fw_vlog(inst, FW_OK, "logEvents", fmt, ap);
    va_end(ap);
}

Variables *model_variables(ModelInstance *inst) { return &inst->core.v; }
ModelState *model_state(ModelInstance *inst) { return &inst->core.m; }
double model_time(const ModelInstance *inst) { return inst->core.time; }

bool fw_allowed(ModelInstance *inst, const char *function, uint32_t mask) {
    if (!inst) return false; /* nothing to log to; the caller returns an error */
    if (!(inst->core.machine_state & mask)) {
        fw_log(inst, FW_ERROR, "logStatusError", "%s: not allowed in state %s", function,
               state_name(inst->core.machine_state));
        if (inst->core.machine_state != ST_FATAL) inst->core.machine_state = ST_ERROR;
        return false;
    }
    return true;
}

int fw_result(ModelInstance *inst, int status) {
    if (inst && status >= FW_ERROR && inst->core.machine_state != ST_FATAL)
        inst->core.machine_state = status == FW_FATAL ? ST_FATAL : ST_ERROR;
    return status;
}

static void core_init(ModelInstance *inst, uint32_t machine_state) {
    FmuCore *c = &inst->core;
    memset(c, 0, sizeof *c);
    c->magic = FW_MAGIC;
    c->version = FW_STATE_VERSION;
    c->size = (uint32_t)sizeof(FmuCore);
    c->token_hash = fw_token_hash(INSTANTIATION_TOKEN);
    c->machine_state = machine_state;
    c->outputs_dirty = 1;
    c->time = DEFAULT_START_TIME;
    c->start_time = DEFAULT_START_TIME;
    variables_set_start(&c->v);
    model_reset(inst);
}

ModelInstance *fw_create(const char *instance_name, const char *token, int fmi_version, bool logging_on,
                         void *environment, fw_log_fn log, void (*fmi2_logger)(void), void (*fmi3_logger)(void),
                         void *(*alloc_memory)(size_t, size_t), void (*free_memory)(void *)) {
    ModelInstance *inst;
    void *mem = alloc_memory ? alloc_memory(1, sizeof(ModelInstance)) : calloc(1, sizeof(ModelInstance));
    if (!mem) return NULL;
    inst = (ModelInstance *)mem;
    memset(inst, 0, sizeof *inst);
    inst->fmi_version = fmi_version;
    inst->logging_on = logging_on;
    inst->log_categories = LOG_CAT_ALL;
    inst->environment = environment;
    inst->log = log;
    inst->fmi2_logger = fmi2_logger;
    inst->fmi3_logger = fmi3_logger;
    inst->alloc_memory = alloc_memory;
    inst->free_memory = free_memory;
    if (instance_name) {
        strncpy(inst->instance_name, instance_name, sizeof inst->instance_name - 1);
    } else {
        strcpy(inst->instance_name, "?");
    }
    if (!instance_name || !instance_name[0]) {
        fw_log(inst, FW_ERROR, "logStatusError", "instantiate: instanceName must be a non-empty string");
        fw_destroy(inst);
        return NULL;
    }
    if (!token || strcmp(token, INSTANTIATION_TOKEN) != 0) {
        fw_log(inst, FW_ERROR, "logStatusError", "instantiate: instantiation token '%s' does not match '%s'",
               token ? token : "(null)", INSTANTIATION_TOKEN);
        fw_destroy(inst);
        return NULL;
    }
    core_init(inst, ST_INSTANTIATED);
    return inst;
}

void fw_destroy(ModelInstance *inst) {
    if (!inst) return;
    if (inst->free_memory) {
        inst->free_memory(inst);
    } else {
        free(inst);
    }
}

int fw_set_debug_logging(ModelInstance *inst, bool logging_on, size_t n, const char *const categories[]) {
    size_t i;
    uint32_t mask = 0;
    if (!fw_allowed(inst, "setDebugLogging", ST_ANY_ALIVE)) return FW_ERROR;
    if (n > 0 && !categories) {
        fw_log(inst, FW_ERROR, "logStatusError", "setDebugLogging: categories is NULL but nCategories = %zu", n);
        return FW_ERROR;
    }
    for (i = 0; i < n; i++) {
        const char *c = categories[i];
        if (!c) {
            fw_log(inst, FW_ERROR, "logStatusError", "setDebugLogging: category %zu is NULL", i);
            return FW_ERROR;
        }
        if (strcmp(c, "logEvents") == 0) mask |= LOG_CAT_EVENTS;
        else if (strcmp(c, "logStatusWarning") == 0) mask |= LOG_CAT_WARNING;
        else if (strcmp(c, "logStatusError") == 0) mask |= LOG_CAT_ERROR;
        else if (strcmp(c, "logAll") == 0) mask |= LOG_CAT_ALL;
        else {
            fw_log(inst, FW_ERROR, "logStatusError",
                   "setDebugLogging: unknown log category '%s' (expected logEvents, logStatusWarning, "
                   "logStatusError or logAll)", c);
            return FW_ERROR;
        }
    }
    inst->logging_on = logging_on;
    inst->log_categories = n == 0 ? LOG_CAT_ALL : mask;
    return FW_OK;
}

int fw_setup_experiment(ModelInstance *inst, double start_time, bool stop_time_defined, double stop_time) {
    if (!fw_allowed(inst, "setupExperiment", ST_INSTANTIATED)) return FW_ERROR;
    if (!isfinite(start_time) || (stop_time_defined && (!isfinite(stop_time) || stop_time < start_time))) {
        fw_log(inst, FW_ERROR, "logStatusError",
               "setupExperiment: startTime = %g, stopTime = %g: expected finite times with stopTime >= startTime",
               start_time, stop_time);
        return fw_result(inst, FW_ERROR);
    }
    inst->core.start_time = start_time;
    inst->core.time = start_time;
    inst->core.stop_time_defined = stop_time_defined ? 1u : 0u;
    inst->core.stop_time = stop_time_defined ? stop_time : 0.0;
    return FW_OK;
}

int fw_enter_initialization_mode(ModelInstance *inst) {
    if (!fw_allowed(inst, "enterInitializationMode", ST_INSTANTIATED)) return FW_ERROR;
    inst->core.machine_state = ST_INIT;
    return FW_OK;
}

/* After every model calculation: a Float64 output that is NaN or infinite is an error, never an OK value
 * handed to the importer (the model left its valid range). The caller then moves to the error state. */
static int check_outputs_finite(ModelInstance *inst, const char *function) {
    int i; /* signed: N_FLOAT64_OUTPUTS may be 0 */
    for (i = 0; i < N_FLOAT64_OUTPUTS; i++) {
        const VariableInfo *info = &variable_table[float64_outputs[i]];
        double x;
        memcpy(&x, (const char *)&inst->core.v + info->offset, sizeof x);
        if (!isfinite(x)) {
            fw_log(inst, FW_ERROR, "logStatusError",
                   "%s: output '%s' = %g at t = %.17g: expected a finite value (the inputs or parameters drove the "
                   "model outside its valid range); the instance is in the error state", function, info->name, x,
                   inst->core.time);
            return FW_ERROR;
        }
    }
    return FW_OK;
}

/* model_calculate_outputs() plus the finite-output check: the worse of the two statuses. */
static int calculate_outputs(ModelInstance *inst, const char *function) {
    int status = (int)model_calculate_outputs(inst);
    if (status < FW_ERROR) {
        int s2 = check_outputs_finite(inst, function);
        if (s2 > status) status = s2;
    }
    return status;
}

int fw_exit_initialization_mode(ModelInstance *inst) {
    int status;
    if (!fw_allowed(inst, "exitInitializationMode", ST_INIT)) return FW_ERROR;
    status = (int)model_initialize(inst);
    if (status >= FW_ERROR) return fw_result(inst, status);
    {
        int s2 = calculate_outputs(inst, "exitInitializationMode");
        if (s2 > status) status = s2;
    }
    if (status >= FW_ERROR) return fw_result(inst, status);
    inst->core.outputs_dirty = 0;
    inst->core.machine_state = (inst->fmi_version == 3 && inst->event_mode_used) ? ST_EVENT : ST_STEP;
    return status;
}

int fw_terminate(ModelInstance *inst) {
    if (!fw_allowed(inst, "terminate", ST_STEP | ST_EVENT)) return FW_ERROR;
    inst->core.machine_state = ST_TERMINATED;
    return FW_OK;
}

int fw_reset(ModelInstance *inst) {
    if (!fw_allowed(inst, "reset", ST_ANY_ALIVE)) return FW_ERROR;
    core_init(inst, ST_INSTANTIATED);
    return FW_OK;
}

static int calculate_if_dirty(ModelInstance *inst, const char *function) {
    int status = FW_OK;
    if (inst->core.outputs_dirty && (inst->core.machine_state & (ST_STEP | ST_EVENT))) {
        status = calculate_outputs(inst, function);
        if (status < FW_ERROR) inst->core.outputs_dirty = 0;
    }
    return status;
}

int fw_do_step(ModelInstance *inst, double t, double h) {
    int status, s2;
    FmuCore *c;
    if (!fw_allowed(inst, "doStep", ST_STEP)) return FW_ERROR;
    c = &inst->core;
    if (!isfinite(t) || !isfinite(h) || h <= 0.0) {
        fw_log(inst, FW_ERROR, "logStatusError",
               "doStep: currentCommunicationPoint = %.17g, communicationStepSize = %.17g: expected finite values "
               "and a step size > 0", t, h);
        return fw_result(inst, FW_ERROR);
    }
    if (fabs(t - c->time) > TIME_REL_TOL * fmax(1.0, fabs(c->time))) {
        fw_log(inst, FW_ERROR, "logStatusError",
               "doStep: currentCommunicationPoint = %.17g does not match the FMU time %.17g", t, c->time);
        return fw_result(inst, FW_ERROR);
    }
    if (c->stop_time_defined && t + h > c->stop_time + TIME_REL_TOL * fmax(1.0, fabs(c->stop_time))) {
        fw_log(inst, FW_ERROR, "logStatusError", "doStep: t + h = %.17g is past the stop time %.17g", t + h,
               c->stop_time);
        return fw_result(inst, FW_ERROR);
    }
    c->time = t; /* snap to the master's time (removes the accepted roundoff) */
    status = calculate_if_dirty(inst, "doStep");
    if (status >= FW_ERROR) return fw_result(inst, status);
    s2 = (int)model_do_step(inst, t, h);
    if (s2 > status) status = s2;
    if (status >= FW_ERROR) return fw_result(inst, status);
    c->time = t + h;
    s2 = calculate_outputs(inst, "doStep");
    if (s2 > status) status = s2;
    if (status >= FW_ERROR) return fw_result(inst, status);
    c->outputs_dirty = 0;
    return status;
}

/* ---- generic get / set by value reference ---- */

static const VariableInfo *find_variable(uint32_t vr) {
    /* The table is sorted by value reference (the generator guarantees it). */
    size_t lo = 0, hi = N_VARIABLES;
    while (lo < hi) {
        size_t mid = (lo + hi) / 2;
        if (variable_table[mid].vr == vr) return &variable_table[mid];
        if (variable_table[mid].vr < vr) lo = mid + 1;
        else hi = mid;
    }
    return NULL;
}

static VariableType kind_type(ValueKind kind) {
    switch (kind) {
    case VK_DOUBLE: return VT_FLOAT64;
    case VK_INT:
    case VK_INT32: return VT_INT32;
    default: return VT_BOOLEAN;
    }
}

static const char *type_name(VariableType t) {
    return t == VT_FLOAT64 ? "Float64/Real" : t == VT_INT32 ? "Int32/Integer" : "Boolean";
}

/* FMI 3 declares the independent variable time with value reference 0: readable, never settable. */
static bool is_time_vr(const ModelInstance *inst, uint32_t vr, ValueKind kind) {
    return vr == 0 && inst->fmi_version == 3 && kind == VK_DOUBLE;
}

static bool check_vrs(ModelInstance *inst, const char *function, const uint32_t *vr, size_t nvr, const void *values,
                      ValueKind kind, bool for_set) {
    size_t i;
    if (nvr > 0 && (!vr || !values)) {
        fw_log(inst, FW_ERROR, "logStatusError", "%s: NULL value-reference or value array with nvr = %zu",
               function, nvr);
        return false;
    }
    for (i = 0; i < nvr; i++) {
        const VariableInfo *info = find_variable(vr[i]);
        if (is_time_vr(inst, vr[i], kind)) {
            if (!for_set) continue;
            fw_log(inst, FW_ERROR, "logStatusError", "%s: the independent variable 'time' cannot be set", function);
            return false;
        }
        if (!info) {
            fw_log(inst, FW_ERROR, "logStatusError", "%s: unknown value reference %u", function, (unsigned)vr[i]);
            return false;
        }
        if (info->type != kind_type(kind)) {
            fw_log(inst, FW_ERROR, "logStatusError", "%s: variable '%s' (vr %u) is %s, not %s", function, info->name,
                   (unsigned)vr[i], type_name(info->type), type_name(kind_type(kind)));
            return false;
        }
    }
    return true;
}

int fw_get(ModelInstance *inst, const char *function, const uint32_t *vr, size_t nvr, void *values, ValueKind kind) {
    size_t i;
    int status = FW_OK;
    if (!fw_allowed(inst, function, ST_INSTANTIATED | ST_INIT | ST_STEP | ST_EVENT | ST_TERMINATED | ST_ERROR))
        return FW_ERROR;
    if (!check_vrs(inst, function, vr, nvr, values, kind, false)) return fw_result(inst, FW_ERROR);
    if (nvr == 0) return FW_OK;
    status = calculate_if_dirty(inst, function);
    if (status >= FW_ERROR) return fw_result(inst, status);
    for (i = 0; i < nvr; i++) {
        const VariableInfo *info;
        const char *p;
        if (is_time_vr(inst, vr[i], kind)) {
            ((double *)values)[i] = inst->core.time;
            continue;
        }
        info = find_variable(vr[i]);
        p = (const char *)&inst->core.v + info->offset;
        switch (kind) {
        case VK_DOUBLE: memcpy((double *)values + i, p, sizeof(double)); break;
        case VK_INT: {
            int32_t x;
            memcpy(&x, p, sizeof x);
            ((int *)values)[i] = (int)x;
            break;
        }
        case VK_INT32: memcpy((int32_t *)values + i, p, sizeof(int32_t)); break;
        case VK_BOOL_INT: {
            bool b;
            memcpy(&b, p, sizeof b);
            ((int *)values)[i] = b ? 1 : 0;
            break;
        }
        case VK_BOOL_C: {
            bool b;
            memcpy(&b, p, sizeof b);
            ((bool *)values)[i] = b;
            break;
        }
        }
    }
    return status;
}

static double value_as_double(const void *values, size_t i, ValueKind kind) {
    switch (kind) {
    case VK_DOUBLE: return ((const double *)values)[i];
    case VK_INT: return (double)((const int *)values)[i];
    case VK_INT32: return (double)((const int32_t *)values)[i];
    case VK_BOOL_INT: return ((const int *)values)[i] ? 1.0 : 0.0;
    case VK_BOOL_C: return ((const bool *)values)[i] ? 1.0 : 0.0;
    }
    return 0.0;
}

int fw_set(ModelInstance *inst, const char *function, const uint32_t *vr, size_t nvr, const void *values,
           ValueKind kind) {
    size_t i;
    uint32_t st;
    if (!fw_allowed(inst, function, ST_INSTANTIATED | ST_INIT | ST_STEP | ST_EVENT)) return FW_ERROR;
    if (!check_vrs(inst, function, vr, nvr, values, kind, true)) return fw_result(inst, FW_ERROR);
    st = inst->core.machine_state;
    /* Check every value first: on error nothing is stored. */
    for (i = 0; i < nvr; i++) {
        const VariableInfo *info = find_variable(vr[i]);
        double x = value_as_double(values, i, kind);
        if (info->causality == CA_OUTPUT || info->causality == CA_LOCAL) {
            fw_log(inst, FW_ERROR, "logStatusError", "%s: variable '%s' is an %s and cannot be set", function,
                   info->name, info->causality == CA_OUTPUT ? "output" : "internal variable");
            return fw_result(inst, FW_ERROR);
        }
        if (info->causality == CA_PARAMETER && info->variability == VA_FIXED && !(st & (ST_INSTANTIATED | ST_INIT))) {
            fw_log(inst, FW_ERROR, "logStatusError",
                   "%s: fixed parameter '%s' can only be set before the end of initialization (state %s)", function,
                   info->name, state_name(st));
            return fw_result(inst, FW_ERROR);
        }
        if (!info->accept_invalid &&
            ((kind == VK_DOUBLE && !isfinite(x)) || (info->has_min && x < info->min) || (info->has_max && x > info->max))) {
            /* the message names the variable, the value and the valid range (model.toml min/max) */
            char range[96] = "";
            if (info->has_min && info->has_max) snprintf(range, sizeof range, " in [%.17g, %.17g]", info->min, info->max);
            else if (info->has_min) snprintf(range, sizeof range, " >= %.17g", info->min);
            else if (info->has_max) snprintf(range, sizeof range, " <= %.17g", info->max);
            fw_log(inst, FW_ERROR, "logStatusError", "%s: variable '%s' = %.17g: expected a finite value%s", function,
                   info->name, x, range);
            return fw_result(inst, FW_ERROR);
        }
    }
    for (i = 0; i < nvr; i++) {
        const VariableInfo *info = find_variable(vr[i]);
        char *p = (char *)&inst->core.v + info->offset;
        switch (kind) {
        case VK_DOUBLE: memcpy(p, (const double *)values + i, sizeof(double)); break;
        case VK_INT: {
            int32_t x = (int32_t)((const int *)values)[i];
            memcpy(p, &x, sizeof x);
            break;
        }
        case VK_INT32: memcpy(p, (const int32_t *)values + i, sizeof(int32_t)); break;
        case VK_BOOL_INT:
        case VK_BOOL_C: {
            bool b = value_as_double(values, i, kind) != 0.0;
            memcpy(p, &b, sizeof b);
            break;
        }
        }
    }
    if (nvr > 0) inst->core.outputs_dirty = 1;
    return FW_OK;
}

/* ---- FMU state ---- */

#define STATE_MASK_GET (ST_INSTANTIATED | ST_INIT | ST_STEP | ST_EVENT | ST_TERMINATED)
#define STATE_MASK_SET (ST_INSTANTIATED | ST_INIT | ST_STEP | ST_EVENT | ST_TERMINATED | ST_ERROR)

int fw_get_state(ModelInstance *inst, void **state) {
    if (!fw_allowed(inst, "getFMUState", STATE_MASK_GET)) return FW_ERROR;
    if (!state) {
        fw_log(inst, FW_ERROR, "logStatusError", "getFMUState: FMUState pointer is NULL");
        return fw_result(inst, FW_ERROR);
    }
    if (!*state) {
        *state = calloc(1, sizeof(FmuCore));
        if (!*state) {
            fw_log(inst, FW_ERROR, "logStatusError", "getFMUState: out of memory");
            return fw_result(inst, FW_ERROR);
        }
    }
    memcpy(*state, &inst->core, sizeof(FmuCore));
    return FW_OK;
}

static bool core_valid(ModelInstance *inst, const FmuCore *c, const char *function) {
    if (c->magic != FW_MAGIC || c->version != FW_STATE_VERSION || c->size != (uint32_t)sizeof(FmuCore)) {
        fw_log(inst, FW_ERROR, "logStatusError",
               "%s: not an optislip FMU state of this build (magic 0x%08x, version %u, size %u; expected 0x%08x, %u, "
               "%u)", function, (unsigned)c->magic, (unsigned)c->version, (unsigned)c->size, (unsigned)FW_MAGIC,
               (unsigned)FW_STATE_VERSION, (unsigned)sizeof(FmuCore));
        return false;
    }
    if (c->token_hash != fw_token_hash(INSTANTIATION_TOKEN)) {
        fw_log(inst, FW_ERROR, "logStatusError", "%s: the FMU state belongs to another model (token hash 0x%08x)",
               function, (unsigned)c->token_hash);
        return false;
    }
    if (!(c->machine_state & STATE_MASK_GET) || (c->machine_state & (c->machine_state - 1u))) {
        fw_log(inst, FW_ERROR, "logStatusError", "%s: invalid call state 0x%x in the FMU state", function,
               (unsigned)c->machine_state);
        return false;
    }
    {
        const char *problem = model_state_problem(&c->v, &c->m);
        if (problem) {
            fw_log(inst, FW_ERROR, "logStatusError", "%s: inconsistent FMU state: %s", function, problem);
            return false;
        }
    }
    return true;
}

int fw_set_state(ModelInstance *inst, const void *state) {
    if (!fw_allowed(inst, "setFMUState", STATE_MASK_SET)) return FW_ERROR;
    if (!state) {
        fw_log(inst, FW_ERROR, "logStatusError", "setFMUState: FMUState is NULL");
        return fw_result(inst, FW_ERROR);
    }
    if (!core_valid(inst, (const FmuCore *)state, "setFMUState")) return fw_result(inst, FW_ERROR);
    memcpy(&inst->core, state, sizeof(FmuCore));
    return FW_OK;
}

int fw_free_state(ModelInstance *inst, void **state) {
    if (!fw_allowed(inst, "freeFMUState", ST_ANY_ALIVE)) return FW_ERROR;
    if (!state) return FW_OK;
    free(*state);
    *state = NULL;
    return FW_OK;
}

size_t fw_serialized_size(void) { return sizeof(FmuCore); }

static bool core_valid(ModelInstance *inst, const FmuCore *c, const char *function);

int fw_serialize(ModelInstance *inst, const void *state, uint8_t *bytes, size_t size) {
    if (!fw_allowed(inst, "serializeFMUState", STATE_MASK_GET)) return FW_ERROR;
    if (!state || !bytes) {
        fw_log(inst, FW_ERROR, "logStatusError", "serializeFMUState: NULL state or byte array");
        return fw_result(inst, FW_ERROR);
    }
    if (!core_valid(inst, (const FmuCore *)state, "serializeFMUState")) return fw_result(inst, FW_ERROR);
    if (size != sizeof(FmuCore)) {
        fw_log(inst, FW_ERROR, "logStatusError", "serializeFMUState: size %zu, expected %zu", size, sizeof(FmuCore));
        return fw_result(inst, FW_ERROR);
    }
    memcpy(bytes, state, sizeof(FmuCore));
    return FW_OK;
}

int fw_deserialize(ModelInstance *inst, const uint8_t *bytes, size_t size, void **state) {
    FmuCore tmp;
    if (!fw_allowed(inst, "deserializeFMUState", STATE_MASK_SET)) return FW_ERROR;
    if (!bytes || !state) {
        fw_log(inst, FW_ERROR, "logStatusError", "deserializeFMUState: NULL byte array or state pointer");
        return fw_result(inst, FW_ERROR);
    }
    if (size != sizeof(FmuCore)) {
        fw_log(inst, FW_ERROR, "logStatusError", "deserializeFMUState: %zu bytes, expected %zu", size,
               sizeof(FmuCore));
        return fw_result(inst, FW_ERROR);
    }
    memcpy(&tmp, bytes, sizeof tmp);
    if (!core_valid(inst, &tmp, "deserializeFMUState")) return fw_result(inst, FW_ERROR);
    if (!*state) {
        *state = calloc(1, sizeof(FmuCore));
        if (!*state) {
            fw_log(inst, FW_ERROR, "logStatusError", "deserializeFMUState: out of memory");
            return fw_result(inst, FW_ERROR);
        }
    }
    memcpy(*state, &tmp, sizeof tmp);
    return FW_OK;
}

int fw_unsupported(ModelInstance *inst, const char *function) {
    if (!inst) return FW_ERROR;
    fw_log(inst, FW_ERROR, "logStatusError", "%s: not supported by this co-simulation FMU", function);
    return fw_result(inst, FW_ERROR);
}
