/*
 * fmi2Functions.c -- the FMI 2.0 co-simulation API on top of framework.c.
 * Every function checks its instance and call state first (framework fw_allowed) and never
 * dereferences a NULL pointer given by the importer. Model exchange functions return fmi2Error.
 */
#include <string.h>

#include "fmi2Functions.h"
#include "framework.h"

#define INST ((ModelInstance *)c)

static void fmi2_log(ModelInstance *inst, int status, const char *category, const char *message) {
    /* FMI 2 loggers treat the message as a printf format: escape '%' so that text from the importer
     * (log categories, values) can never be read as a conversion (found by tests/test_hardening.py). */
    char escaped[2048];
    size_t i = 0;
    fmi2CallbackLogger logger = (fmi2CallbackLogger)inst->fmi2_logger;
    if (!logger) return;
    for (; *message && i + 2 < sizeof escaped; message++) {
        if (*message == '%') escaped[i++] = '%';
        escaped[i++] = *message;
    }
    escaped[i] = '\0';
    logger((fmi2ComponentEnvironment)inst->environment, inst->instance_name, (fmi2Status)status, category, escaped);
}

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    return (fmi2Status)fw_set_debug_logging(INST, loggingOn != fmi2False, nCategories, categories);
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    ModelInstance *inst;
    (void)fmuResourceLocation;
    (void)visible;
    if (!functions) return NULL; /* no logger to report to */
    inst = fw_create(instanceName, fmuGUID, 2, loggingOn != fmi2False, functions->componentEnvironment, fmi2_log,
                     (void (*)(void))functions->logger, NULL, functions->allocateMemory, functions->freeMemory);
    if (inst && fmuType != fmi2CoSimulation) {
        fw_log(inst, FW_ERROR, "logStatusError", "fmi2Instantiate: only fmi2CoSimulation is supported");
        fw_destroy(inst);
        return NULL;
    }
    return (fmi2Component)inst;
}

void fmi2FreeInstance(fmi2Component c) { fw_destroy(INST); }

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    (void)toleranceDefined;
    (void)tolerance;
    return (fmi2Status)fw_setup_experiment(INST, startTime, stopTimeDefined != fmi2False, stopTime);
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) { return (fmi2Status)fw_enter_initialization_mode(INST); }
fmi2Status fmi2ExitInitializationMode(fmi2Component c) { return (fmi2Status)fw_exit_initialization_mode(INST); }
fmi2Status fmi2Terminate(fmi2Component c) { return (fmi2Status)fw_terminate(INST); }
fmi2Status fmi2Reset(fmi2Component c) { return (fmi2Status)fw_reset(INST); }

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    return (fmi2Status)fw_get(INST, "fmi2GetReal", vr, nvr, value, VK_DOUBLE);
}
fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    return (fmi2Status)fw_get(INST, "fmi2GetInteger", vr, nvr, value, VK_INT);
}
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    return (fmi2Status)fw_get(INST, "fmi2GetBoolean", vr, nvr, value, VK_BOOL_INT);
}
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    (void)vr;
    (void)value;
    if (!fw_allowed(INST, "fmi2GetString", ST_ANY_ALIVE)) return fmi2Error;
    return nvr == 0 ? fmi2OK : (fmi2Status)fw_unsupported(INST, "fmi2GetString (the model has no String variables)");
}
fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    return (fmi2Status)fw_set(INST, "fmi2SetReal", vr, nvr, value, VK_DOUBLE);
}
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    return (fmi2Status)fw_set(INST, "fmi2SetInteger", vr, nvr, value, VK_INT);
}
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    return (fmi2Status)fw_set(INST, "fmi2SetBoolean", vr, nvr, value, VK_BOOL_INT);
}
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    (void)vr;
    (void)value;
    if (!fw_allowed(INST, "fmi2SetString", ST_ANY_ALIVE)) return fmi2Error;
    return nvr == 0 ? fmi2OK : (fmi2Status)fw_unsupported(INST, "fmi2SetString (the model has no String variables)");
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    return (fmi2Status)fw_get_state(INST, (void **)FMUstate);
}
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    return (fmi2Status)fw_set_state(INST, FMUstate);
}
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    return (fmi2Status)fw_free_state(INST, (void **)FMUstate);
}
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    if (!fw_allowed(INST, "fmi2SerializedFMUstateSize", ST_ANY_ALIVE)) return fmi2Error;
    if (!FMUstate || !size) {
        fw_log(INST, FW_ERROR, "logStatusError", "fmi2SerializedFMUstateSize: NULL state or size pointer");
        return (fmi2Status)fw_result(INST, FW_ERROR);
    }
    *size = fw_serialized_size();
    return fmi2OK;
}
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
    return (fmi2Status)fw_serialize(INST, FMUstate, (uint8_t *)serializedState, size);
}
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    return (fmi2Status)fw_deserialize(INST, (const uint8_t *)serializedState, size, (void **)FMUstate);
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    (void)vUnknown_ref;
    (void)nUnknown;
    (void)vKnown_ref;
    (void)nKnown;
    (void)dvKnown;
    (void)dvUnknown;
    return (fmi2Status)fw_unsupported(INST, "fmi2GetDirectionalDerivative");
}

/* ---- model exchange: not provided by these co-simulation FMUs ---- */
fmi2Status fmi2EnterEventMode(fmi2Component c) { return (fmi2Status)fw_unsupported(INST, "fmi2EnterEventMode"); }
fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *fmi2eventInfo) {
    (void)fmi2eventInfo;
    return (fmi2Status)fw_unsupported(INST, "fmi2NewDiscreteStates");
}
fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) {
    return (fmi2Status)fw_unsupported(INST, "fmi2EnterContinuousTimeMode");
}
fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint;
    (void)enterEventMode;
    (void)terminateSimulation;
    return (fmi2Status)fw_unsupported(INST, "fmi2CompletedIntegratorStep");
}
fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    (void)time;
    return (fmi2Status)fw_unsupported(INST, "fmi2SetTime");
}
fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    (void)x;
    (void)nx;
    return (fmi2Status)fw_unsupported(INST, "fmi2SetContinuousStates");
}
fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    (void)derivatives;
    (void)nx;
    return (fmi2Status)fw_unsupported(INST, "fmi2GetDerivatives");
}
fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    (void)eventIndicators;
    (void)ni;
    return (fmi2Status)fw_unsupported(INST, "fmi2GetEventIndicators");
}
fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    (void)x;
    (void)nx;
    return (fmi2Status)fw_unsupported(INST, "fmi2GetContinuousStates");
}
fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    (void)x_nominal;
    (void)nx;
    return (fmi2Status)fw_unsupported(INST, "fmi2GetNominalsOfContinuousStates");
}

/* ---- co-simulation ---- */
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    return (fmi2Status)fw_unsupported(INST, "fmi2SetRealInputDerivatives (canInterpolateInputs is false)");
}
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    return (fmi2Status)fw_unsupported(INST, "fmi2GetRealOutputDerivatives (maxOutputDerivativeOrder is 0)");
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    (void)noSetFMUStatePriorToCurrentPoint;
    return (fmi2Status)fw_do_step(INST, currentCommunicationPoint, communicationStepSize);
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    return (fmi2Status)fw_unsupported(INST, "fmi2CancelStep (doStep is synchronous)");
}

static fmi2Status status_query(fmi2Component c, const char *function, fmi2StatusKind s) {
    if (!fw_allowed(INST, function, ST_STEP | ST_TERMINATED | ST_ERROR)) return fmi2Error;
    (void)s;
    fw_log(INST, FW_WARNING, "logStatusWarning", "%s: status kind %d not available (doStep is synchronous)",
           function, (int)s);
    return fmi2Discard;
}
fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)value;
    return status_query(c, "fmi2GetStatus", s);
}
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    if (s == fmi2LastSuccessfulTime && value && INST && (INST->core.machine_state & (ST_STEP | ST_TERMINATED))) {
        *value = INST->core.time;
        return fmi2OK;
    }
    return status_query(c, "fmi2GetRealStatus", s);
}
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)value;
    return status_query(c, "fmi2GetIntegerStatus", s);
}
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    if (s == fmi2Terminated && value && INST && (INST->core.machine_state & (ST_STEP | ST_TERMINATED))) {
        *value = fmi2False;
        return fmi2OK;
    }
    return status_query(c, "fmi2GetBooleanStatus", s);
}
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)value;
    return status_query(c, "fmi2GetStringStatus", s);
}
