/*
 * framework.h -- internals shared by fmi2Functions.c, fmi3Functions.c and framework.c.
 * Models include model.h only.
 */
#ifndef OPTISLIP_FRAMEWORK_H
#define OPTISLIP_FRAMEWORK_H

#include "model.h"

#define FW_OK 0
#define FW_WARNING 1
#define FW_DISCARD 2
#define FW_ERROR 3
#define FW_FATAL 4

/* FMI call states as bits, so each API function checks one allowed-state mask. */
#define ST_INSTANTIATED 0x01u
#define ST_INIT 0x02u
#define ST_STEP 0x04u
#define ST_EVENT 0x08u
#define ST_TERMINATED 0x10u
#define ST_ERROR 0x20u
#define ST_FATAL 0x40u
#define ST_ANY_ALIVE (ST_INSTANTIATED | ST_INIT | ST_STEP | ST_EVENT | ST_TERMINATED | ST_ERROR)

#define FW_MAGIC 0x4f50534cu /* "OPSL" */
#define FW_STATE_VERSION 1u

/* Everything that defines the simulation state: one struct WITHOUT pointers, so FMU state
 * get/set and (de)serialization are a memcpy, valid in another process. */
typedef struct {
    uint32_t magic;
    uint32_t version;
    uint32_t size;
    uint32_t token_hash;
    uint32_t machine_state; /* ST_* bit */
    uint32_t outputs_dirty; /* an input/parameter changed since the last calculate */
    double time;
    double start_time;
    double stop_time;
    uint32_t stop_time_defined;
    uint32_t reserved;
    Variables v;
    ModelState m;
} FmuCore;

typedef void (*fw_log_fn)(ModelInstance *inst, int status, const char *category, const char *message);

#define LOG_CAT_EVENTS 0x1u
#define LOG_CAT_WARNING 0x2u
#define LOG_CAT_ERROR 0x4u
#define LOG_CAT_ALL 0x7u

struct ModelInstance {
    FmuCore core;
    int fmi_version;
    bool logging_on;
    uint32_t log_categories;
    char instance_name[256];
    void *environment;
    fw_log_fn log;               /* version-specific trampoline */
    void (*fmi2_logger)(void);   /* stored callback, cast back by the version file */
    void (*fmi3_logger)(void);
    void *(*alloc_memory)(size_t, size_t);
    void (*free_memory)(void *);
    bool event_mode_used;
};

uint32_t fw_token_hash(const char *token);
void fw_log(ModelInstance *inst, int status, const char *category, const char *fmt, ...);

/* Check inst != NULL and its state against mask; logs and returns false otherwise. */
bool fw_allowed(ModelInstance *inst, const char *function, uint32_t mask);
/* Record a status: an error moves the instance to the error state. Returns status. */
int fw_result(ModelInstance *inst, int status);

ModelInstance *fw_create(const char *instance_name, const char *token, int fmi_version, bool logging_on,
                         void *environment, fw_log_fn log, void (*fmi2_logger)(void), void (*fmi3_logger)(void),
                         void *(*alloc_memory)(size_t, size_t), void (*free_memory)(void *));
void fw_destroy(ModelInstance *inst);
int fw_set_debug_logging(ModelInstance *inst, bool logging_on, size_t n, const char *const categories[]);
int fw_setup_experiment(ModelInstance *inst, double start_time, bool stop_time_defined, double stop_time);
int fw_enter_initialization_mode(ModelInstance *inst);
int fw_exit_initialization_mode(ModelInstance *inst);
int fw_terminate(ModelInstance *inst);
int fw_reset(ModelInstance *inst);
int fw_do_step(ModelInstance *inst, double t, double h);

/* Value kinds of the API arrays. */
typedef enum { VK_DOUBLE, VK_INT, VK_INT32, VK_BOOL_INT, VK_BOOL_C } ValueKind;
int fw_get(ModelInstance *inst, const char *function, const uint32_t *vr, size_t nvr, void *values, ValueKind kind);
int fw_set(ModelInstance *inst, const char *function, const uint32_t *vr, size_t nvr, const void *values,
           ValueKind kind);

int fw_get_state(ModelInstance *inst, void **state);
int fw_set_state(ModelInstance *inst, const void *state);
int fw_free_state(ModelInstance *inst, void **state);
size_t fw_serialized_size(void);
int fw_serialize(ModelInstance *inst, const void *state, uint8_t *bytes, size_t size);
int fw_deserialize(ModelInstance *inst, const uint8_t *bytes, size_t size, void **state);

int fw_unsupported(ModelInstance *inst, const char *function);

#endif /* OPTISLIP_FRAMEWORK_H */
