/*
 * fmi3Functions.c -- the FMI 3.0 co-simulation API on top of framework.c.
 * Float64, Int32 and Boolean variables are supported (the types model.toml knows); every other
 * type, model exchange, scheduled execution, clocks and derivatives return fmi3Error with a
 * logged message. No function dereferences a NULL pointer given by the importer.
 */
#include <string.h>

#include "fmi3Functions.h"
#include "framework.h"

#define INST ((ModelInstance *)instance)

static void fmi3_log(ModelInstance *inst, int status, const char *category, const char *message) {
    fmi3LogMessageCallback logger = (fmi3LogMessageCallback)inst->fmi3_logger;
    if (logger) logger((fmi3InstanceEnvironment)inst->environment, (fmi3Status)status, category, message);
}

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    return (fmi3Status)fw_set_debug_logging(INST, loggingOn, nCategories, categories);
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)instanceName;
    (void)instantiationToken;
    (void)resourcePath;
    (void)visible;
    (void)loggingOn;
    if (logMessage)
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "fmi3InstantiateModelExchange: this FMU supports co-simulation only");
    return NULL;
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                         fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
    ModelInstance *inst;
    (void)resourcePath;
    (void)visible;
    (void)earlyReturnAllowed;
    (void)requiredIntermediateVariables;
    (void)intermediateUpdate;
    inst = fw_create(instanceName, instantiationToken, 3, loggingOn, instanceEnvironment, fmi3_log, NULL,
                     (void (*)(void))logMessage, NULL, NULL);
    if (inst && nRequiredIntermediateVariables > 0) {
        fw_log(inst, FW_ERROR, "logStatusError",
               "fmi3InstantiateCoSimulation: intermediate variable access is not supported");
        fw_destroy(inst);
        return NULL;
    }
    if (inst) inst->event_mode_used = eventModeUsed;
    return (fmi3Instance)inst;
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                               fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage,
                                               fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instanceName;
    (void)instantiationToken;
    (void)resourcePath;
    (void)visible;
    (void)loggingOn;
    (void)clockUpdate;
    (void)lockPreemption;
    (void)unlockPreemption;
    if (logMessage)
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "fmi3InstantiateScheduledExecution: this FMU supports co-simulation only");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance) { fw_destroy(INST); }

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined, fmi3Float64 tolerance,
                                       fmi3Float64 startTime, fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    int status;
    (void)toleranceDefined;
    (void)tolerance;
    if (!fw_allowed(INST, "fmi3EnterInitializationMode", ST_INSTANTIATED)) return fmi3Error;
    status = fw_setup_experiment(INST, startTime, stopTimeDefined, stopTime);
    if (status >= FW_ERROR) return (fmi3Status)status;
    return (fmi3Status)fw_enter_initialization_mode(INST);
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    return (fmi3Status)fw_exit_initialization_mode(INST);
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) {
    if (!fw_allowed(INST, "fmi3EnterEventMode", ST_STEP | ST_EVENT)) return fmi3Error;
    if (!INST->event_mode_used) {
        fw_log(INST, FW_ERROR, "logStatusError", "fmi3EnterEventMode: instantiated with eventModeUsed = false");
        return (fmi3Status)fw_result(INST, FW_ERROR);
    }
    INST->core.machine_state = ST_EVENT;
    return fmi3OK;
}

fmi3Status fmi3Terminate(fmi3Instance instance) { return (fmi3Status)fw_terminate(INST); }
fmi3Status fmi3Reset(fmi3Instance instance) { return (fmi3Status)fw_reset(INST); }

/* ---- getters and setters of the supported types ---- */

static int check_n_values(fmi3Instance instance, const char *function, size_t nvr, size_t nValues) {
    /* All variables are scalars: one value per value reference. */
    if (nValues != nvr) {
        fw_log(INST, FW_ERROR, "logStatusError", "%s: nValues = %zu but nValueReferences = %zu (all variables are "
               "scalars)", function, nValues, nvr);
        return fw_result(INST, FW_ERROR);
    }
    return FW_OK;
}

#define CHECK_INSTANCE(name)                                                                                      \
    if (!fw_allowed(INST, name, ST_ANY_ALIVE)) return fmi3Error;                                                  \
    if (check_n_values(instance, name, nValueReferences, nValues) != FW_OK) return fmi3Error

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, fmi3Float64 values[], size_t nValues) {
    CHECK_INSTANCE("fmi3GetFloat64");
    return (fmi3Status)fw_get(INST, "fmi3GetFloat64", valueReferences, nValueReferences, values, VK_DOUBLE);
}
fmi3Status fmi3GetInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        fmi3Int32 values[], size_t nValues) {
    CHECK_INSTANCE("fmi3GetInt32");
    return (fmi3Status)fw_get(INST, "fmi3GetInt32", valueReferences, nValueReferences, values, VK_INT32);
}
fmi3Status fmi3GetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, fmi3Boolean values[], size_t nValues) {
    CHECK_INSTANCE("fmi3GetBoolean");
    return (fmi3Status)fw_get(INST, "fmi3GetBoolean", valueReferences, nValueReferences, values, VK_BOOL_C);
}
fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, const fmi3Float64 values[], size_t nValues) {
    CHECK_INSTANCE("fmi3SetFloat64");
    return (fmi3Status)fw_set(INST, "fmi3SetFloat64", valueReferences, nValueReferences, values, VK_DOUBLE);
}
fmi3Status fmi3SetInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        const fmi3Int32 values[], size_t nValues) {
    CHECK_INSTANCE("fmi3SetInt32");
    return (fmi3Status)fw_set(INST, "fmi3SetInt32", valueReferences, nValueReferences, values, VK_INT32);
}
fmi3Status fmi3SetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, const fmi3Boolean values[], size_t nValues) {
    CHECK_INSTANCE("fmi3SetBoolean");
    return (fmi3Status)fw_set(INST, "fmi3SetBoolean", valueReferences, nValueReferences, values, VK_BOOL_C);
}

/* Types the models do not use: an empty call is fine, any value reference is unknown. */
#define UNSUPPORTED_TYPE(fname, ctype, cq)                                                                        \
    fmi3Status fname(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, \
                     cq ctype values[], size_t nValues) {                                                         \
        (void)valueReferences;                                                                                    \
        (void)values;                                                                                             \
        (void)nValues;                                                                                            \
        if (!fw_allowed(INST, #fname, ST_ANY_ALIVE)) return fmi3Error;                                            \
        if (nValueReferences == 0) return fmi3OK;                                                                 \
        return (fmi3Status)fw_unsupported(INST, #fname " (the model has no variable of this type)");             \
    }

UNSUPPORTED_TYPE(fmi3GetFloat32, fmi3Float32, )
UNSUPPORTED_TYPE(fmi3GetInt8, fmi3Int8, )
UNSUPPORTED_TYPE(fmi3GetUInt8, fmi3UInt8, )
UNSUPPORTED_TYPE(fmi3GetInt16, fmi3Int16, )
UNSUPPORTED_TYPE(fmi3GetUInt16, fmi3UInt16, )
UNSUPPORTED_TYPE(fmi3GetUInt32, fmi3UInt32, )
UNSUPPORTED_TYPE(fmi3GetInt64, fmi3Int64, )
UNSUPPORTED_TYPE(fmi3GetUInt64, fmi3UInt64, )
UNSUPPORTED_TYPE(fmi3GetString, fmi3String, )
UNSUPPORTED_TYPE(fmi3SetFloat32, fmi3Float32, const)
UNSUPPORTED_TYPE(fmi3SetInt8, fmi3Int8, const)
UNSUPPORTED_TYPE(fmi3SetUInt8, fmi3UInt8, const)
UNSUPPORTED_TYPE(fmi3SetInt16, fmi3Int16, const)
UNSUPPORTED_TYPE(fmi3SetUInt16, fmi3UInt16, const)
UNSUPPORTED_TYPE(fmi3SetUInt32, fmi3UInt32, const)
UNSUPPORTED_TYPE(fmi3SetInt64, fmi3Int64, const)
UNSUPPORTED_TYPE(fmi3SetUInt64, fmi3UInt64, const)
UNSUPPORTED_TYPE(fmi3SetString, fmi3String, const)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         size_t valueSizes[], fmi3Binary values[], size_t nValues) {
    (void)valueReferences;
    (void)valueSizes;
    (void)values;
    (void)nValues;
    if (!fw_allowed(INST, "fmi3GetBinary", ST_ANY_ALIVE)) return fmi3Error;
    return nValueReferences == 0 ? fmi3OK : (fmi3Status)fw_unsupported(INST, "fmi3GetBinary");
}
fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         const size_t valueSizes[], const fmi3Binary values[], size_t nValues) {
    (void)valueReferences;
    (void)valueSizes;
    (void)values;
    (void)nValues;
    if (!fw_allowed(INST, "fmi3SetBinary", ST_ANY_ALIVE)) return fmi3Error;
    return nValueReferences == 0 ? fmi3OK : (fmi3Status)fw_unsupported(INST, "fmi3SetBinary");
}
fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        fmi3Clock values[]) {
    (void)valueReferences;
    (void)values;
    if (!fw_allowed(INST, "fmi3GetClock", ST_ANY_ALIVE)) return fmi3Error;
    return nValueReferences == 0 ? fmi3OK : (fmi3Status)fw_unsupported(INST, "fmi3GetClock");
}
fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        const fmi3Clock values[]) {
    (void)valueReferences;
    (void)values;
    if (!fw_allowed(INST, "fmi3SetClock", ST_ANY_ALIVE)) return fmi3Error;
    return nValueReferences == 0 ? fmi3OK : (fmi3Status)fw_unsupported(INST, "fmi3SetClock");
}

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference valueReference,
                                               size_t *nDependencies) {
    (void)valueReference;
    (void)nDependencies;
    return (fmi3Status)fw_unsupported(INST, "fmi3GetNumberOfVariableDependencies (see ModelStructure)");
}
fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[], fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[], fmi3DependencyKind dependencyKinds[],
                                       size_t nDependencies) {
    (void)dependent;
    (void)elementIndicesOfDependent;
    (void)independents;
    (void)elementIndicesOfIndependents;
    (void)dependencyKinds;
    (void)nDependencies;
    return (fmi3Status)fw_unsupported(INST, "fmi3GetVariableDependencies (see ModelStructure)");
}

/* ---- FMU state ---- */
fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    return (fmi3Status)fw_get_state(INST, FMUState);
}
fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
    return (fmi3Status)fw_set_state(INST, FMUState);
}
fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    return (fmi3Status)fw_free_state(INST, FMUState);
}
fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size) {
    if (!fw_allowed(INST, "fmi3SerializedFMUStateSize", ST_ANY_ALIVE)) return fmi3Error;
    if (!FMUState || !size) {
        fw_log(INST, FW_ERROR, "logStatusError", "fmi3SerializedFMUStateSize: NULL state or size pointer");
        return (fmi3Status)fw_result(INST, FW_ERROR);
    }
    *size = fw_serialized_size();
    return fmi3OK;
}
fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState, fmi3Byte serializedState[],
                                 size_t size) {
    return (fmi3Status)fw_serialize(INST, FMUState, serializedState, size);
}
fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[], size_t size,
                                   fmi3FMUState *FMUState) {
    return (fmi3Status)fw_deserialize(INST, serializedState, size, FMUState);
}

/* ---- derivatives, configuration, clocks, model exchange, scheduled execution: not provided ---- */
fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                        const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                        size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns;
    (void)nUnknowns;
    (void)knowns;
    (void)nKnowns;
    (void)seed;
    (void)nSeed;
    (void)sensitivity;
    (void)nSensitivity;
    return (fmi3Status)fw_unsupported(INST, "fmi3GetDirectionalDerivative");
}
fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                    const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                    size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns;
    (void)nUnknowns;
    (void)knowns;
    (void)nKnowns;
    (void)seed;
    (void)nSeed;
    (void)sensitivity;
    (void)nSensitivity;
    return (fmi3Status)fw_unsupported(INST, "fmi3GetAdjointDerivative");
}
fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) {
    return (fmi3Status)fw_unsupported(INST, "fmi3EnterConfigurationMode (no structural parameters)");
}
fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) {
    return (fmi3Status)fw_unsupported(INST, "fmi3ExitConfigurationMode (no structural parameters)");
}
fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, fmi3Float64 intervals[],
                                  fmi3IntervalQualifier qualifiers[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)intervals;
    (void)qualifiers;
    return (fmi3Status)fw_unsupported(INST, "fmi3GetIntervalDecimal (no clocks)");
}
fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[],
                                   fmi3IntervalQualifier qualifiers[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    (void)qualifiers;
    return (fmi3Status)fw_unsupported(INST, "fmi3GetIntervalFraction (no clocks)");
}
fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, fmi3Float64 shifts[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)shifts;
    return (fmi3Status)fw_unsupported(INST, "fmi3GetShiftDecimal (no clocks)");
}
fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    return (fmi3Status)fw_unsupported(INST, "fmi3GetShiftFraction (no clocks)");
}
fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, const fmi3Float64 intervals[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)intervals;
    return (fmi3Status)fw_unsupported(INST, "fmi3SetIntervalDecimal (no clocks)");
}
fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, const fmi3UInt64 counters[],
                                   const fmi3UInt64 resolutions[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    return (fmi3Status)fw_unsupported(INST, "fmi3SetIntervalFraction (no clocks)");
}
fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, const fmi3Float64 shifts[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)shifts;
    return (fmi3Status)fw_unsupported(INST, "fmi3SetShiftDecimal (no clocks)");
}
fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, const fmi3UInt64 counters[],
                                const fmi3UInt64 resolutions[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    return (fmi3Status)fw_unsupported(INST, "fmi3SetShiftFraction (no clocks)");
}
fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) {
    if (!fw_allowed(INST, "fmi3EvaluateDiscreteStates", ST_EVENT)) return fmi3Error;
    return fmi3OK;
}
fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation, fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged, fmi3Boolean *nextEventTimeDefined,
                                    fmi3Float64 *nextEventTime) {
    /* The models have no events: one update is always complete. */
    if (!fw_allowed(INST, "fmi3UpdateDiscreteStates", ST_EVENT)) return fmi3Error;
    if (discreteStatesNeedUpdate) *discreteStatesNeedUpdate = fmi3False;
    if (terminateSimulation) *terminateSimulation = fmi3False;
    if (nominalsOfContinuousStatesChanged) *nominalsOfContinuousStatesChanged = fmi3False;
    if (valuesOfContinuousStatesChanged) *valuesOfContinuousStatesChanged = fmi3False;
    if (nextEventTimeDefined) *nextEventTimeDefined = fmi3False;
    if (nextEventTime) *nextEventTime = 0.0;
    return fmi3OK;
}
fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) {
    return (fmi3Status)fw_unsupported(INST, "fmi3EnterContinuousTimeMode (co-simulation only)");
}
fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint;
    (void)enterEventMode;
    (void)terminateSimulation;
    return (fmi3Status)fw_unsupported(INST, "fmi3CompletedIntegratorStep (co-simulation only)");
}
fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) {
    (void)time;
    return (fmi3Status)fw_unsupported(INST, "fmi3SetTime (co-simulation only)");
}
fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    (void)continuousStates;
    (void)nContinuousStates;
    return (fmi3Status)fw_unsupported(INST, "fmi3SetContinuousStates (co-simulation only)");
}
fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[],
                                             size_t nContinuousStates) {
    (void)derivatives;
    (void)nContinuousStates;
    return (fmi3Status)fw_unsupported(INST, "fmi3GetContinuousStateDerivatives (co-simulation only)");
}
fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[], size_t nEventIndicators) {
    (void)eventIndicators;
    (void)nEventIndicators;
    return (fmi3Status)fw_unsupported(INST, "fmi3GetEventIndicators (co-simulation only)");
}
fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[], size_t nContinuousStates) {
    (void)continuousStates;
    (void)nContinuousStates;
    return (fmi3Status)fw_unsupported(INST, "fmi3GetContinuousStates (co-simulation only)");
}
fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[],
                                             size_t nContinuousStates) {
    (void)nominals;
    (void)nContinuousStates;
    return (fmi3Status)fw_unsupported(INST, "fmi3GetNominalsOfContinuousStates (co-simulation only)");
}
fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *nEventIndicators) {
    if (!fw_allowed(INST, "fmi3GetNumberOfEventIndicators", ST_ANY_ALIVE)) return fmi3Error;
    if (nEventIndicators) *nEventIndicators = 0;
    return fmi3OK;
}
fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *nContinuousStates) {
    if (!fw_allowed(INST, "fmi3GetNumberOfContinuousStates", ST_ANY_ALIVE)) return fmi3Error;
    if (nContinuousStates) *nContinuousStates = 0;
    return fmi3OK;
}

/* ---- co-simulation ---- */
fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
    if (!fw_allowed(INST, "fmi3EnterStepMode", ST_EVENT)) return fmi3Error;
    INST->core.machine_state = ST_STEP;
    return fmi3OK;
}
fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                    size_t nValueReferences, const fmi3Int32 orders[], fmi3Float64 values[],
                                    size_t nValues) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)orders;
    (void)values;
    (void)nValues;
    return (fmi3Status)fw_unsupported(INST, "fmi3GetOutputDerivatives (maxOutputDerivativeOrder is 0)");
}
fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint, fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint, fmi3Boolean *eventHandlingNeeded,
                      fmi3Boolean *terminateSimulation, fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    int status;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!fw_allowed(INST, "fmi3DoStep", ST_STEP)) return fmi3Error;
    if (!eventHandlingNeeded || !terminateSimulation || !earlyReturn || !lastSuccessfulTime) {
        fw_log(INST, FW_ERROR, "logStatusError", "fmi3DoStep: NULL output argument");
        return (fmi3Status)fw_result(INST, FW_ERROR);
    }
    status = fw_do_step(INST, currentCommunicationPoint, communicationStepSize);
    *eventHandlingNeeded = fmi3False;
    *terminateSimulation = fmi3False;
    *earlyReturn = fmi3False;
    *lastSuccessfulTime = INST->core.time;
    return (fmi3Status)status;
}
fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime) {
    (void)clockReference;
    (void)activationTime;
    return (fmi3Status)fw_unsupported(INST, "fmi3ActivateModelPartition (co-simulation only)");
}
