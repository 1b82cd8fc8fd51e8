/*
 * model.h -- the narrow interface between the optislip FMI framework and one model.
 *
 * A model folder holds model.toml (the variable table, from which cosim/build.py generates
 * variables.h: the vr_* enum, the Variables struct, the ModelState struct and the start values)
 * and model.c, which implements the four functions at the end of this file and nothing else.
 * No FMI symbol appears in a model; the framework (framework.c, fmi2Functions.c,
 * fmi3Functions.c) implements the FMI 2.0 and FMI 3.0 co-simulation APIs on top of them.
 *
 * Calling sequence (see fmu_sources/README.md):
 *   instantiate / reset        -> start values copied into Variables, ModelState zeroed,
 *                                 model_reset()
 *   exitInitializationMode     -> model_initialize()       (validate parameters, set up the state)
 *                                 model_calculate_outputs()
 *   get* after a set*          -> model_calculate_outputs() (direct feedthrough)
 *   doStep(t, h)               -> model_calculate_outputs() if an input changed since the last
 *                                 calculation, then model_do_step(t, h),
 *                                 then model_calculate_outputs()
 * Values are range-checked by the framework before they reach the Variables struct (finite and
 * inside [min, max] of model.toml), except for variables flagged accept_invalid = true.
 */
#ifndef OPTISLIP_MODEL_H
#define OPTISLIP_MODEL_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

/* Status codes: numerically equal to fmi2Status / fmi3Status. */
typedef enum {
    MODEL_OK = 0,
    MODEL_WARNING = 1,
    MODEL_DISCARD = 2,
    MODEL_ERROR = 3
} ModelStatus;

typedef enum { VT_FLOAT64 = 0, VT_INT32 = 1, VT_BOOLEAN = 2 } VariableType;
typedef enum { CA_PARAMETER = 0, CA_INPUT = 1, CA_OUTPUT = 2, CA_LOCAL = 3 } VariableCausality;
typedef enum { VA_FIXED = 0, VA_TUNABLE = 1, VA_DISCRETE = 2, VA_CONTINUOUS = 3 } VariableVariability;

/* One row of the generated variable table (variables.h); used by the generic get/set. */
typedef struct {
    const char *name;
    uint32_t vr;
    VariableType type;
    VariableCausality causality;
    VariableVariability variability;
    size_t offset;          /* offsetof(Variables, name) */
    bool has_min, has_max;
    double min, max;
    bool accept_invalid;    /* store NaN / out-of-range values; the model handles them */
} VariableInfo;

#include "variables.h"

/* The instance is opaque to the model; it reaches its data through these accessors. */
typedef struct ModelInstance ModelInstance;

Variables *model_variables(ModelInstance *inst);
ModelState *model_state(ModelInstance *inst);
/* Current communication point (the start of the step being taken inside model_do_step). */
double model_time(const ModelInstance *inst);

/* Logging through the importer's callback: errors always, warnings/info when logging is on. */
void model_log_error(ModelInstance *inst, const char *fmt, ...);
void model_log_warning(ModelInstance *inst, const char *fmt, ...);
void model_log_info(ModelInstance *inst, const char *fmt, ...);

/* ---- implemented by each model (model.c) ---- */

/* After start values were set (instantiate, reset): put ModelState into its initial form. */
void model_reset(ModelInstance *inst);

/* At exit of initialization mode: validate parameters (log an error naming the variable and
 * return MODEL_ERROR if invalid), set the initial state. */
ModelStatus model_initialize(ModelInstance *inst);

/* Compute the outputs from the current state and inputs (may be called any number of times). */
ModelStatus model_calculate_outputs(ModelInstance *inst);

/* Advance the state from communication point t to t + h (inputs held over the step). */
ModelStatus model_do_step(ModelInstance *inst, double t, double h);

/* Before setFMUState / deserializeFMUState accept a state: is it consistent (array indices in range,
 * ...)? NULL if so, else a short description of the first problem. The framework has already checked
 * the header (magic, version, size, model token); this guards what only the model knows. */
const char *model_state_problem(const Variables *v, const ModelState *s);

#endif /* OPTISLIP_MODEL_H */
