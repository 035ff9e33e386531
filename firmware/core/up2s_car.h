/*
 * up2s_car.h - the car's command state machine: frame acceptance (CRC, version, range, car id,
 * sequence), command watchdog and disconnect handling, on top of up2s_protocol and
 * up2s_actuation.
 *
 * Time is always passed in as a uint32_t millisecond count (Arduino millis() on the car, an
 * injected clock in tests); differences use unsigned wrap-around arithmetic, so the 49.7-day
 * millis() rollover is harmless. No allocation: the caller owns the up2s_car storage.
 * Not thread-safe: call every function from one task (main.cpp funnels BLE writes into loop()).
 */
#ifndef UP2S_CAR_H
#define UP2S_CAR_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "up2s_actuation.h"
#include "up2s_protocol.h"

#ifdef __cplusplus
extern "C" {
#endif

#define UP2S_DEFAULT_WATCHDOG_TIMEOUT_MS 200u

typedef struct {
    up2s_actuation_config act;
    uint16_t watchdog_timeout_ms; /* brake once no valid command arrived for this long */
    uint8_t car_id;               /* frames with another car_id are rejected */
    uint8_t reserved0;
} up2s_car_config;

typedef struct {
    uint32_t last_valid_ms;   /* clock value of the last accepted command */
    uint16_t last_seq;        /* last accepted sequence number (meaningful if has_seq) */
    uint16_t watchdog_trips;  /* saturating, since init */
    uint16_t rejected_frames; /* saturating, since init */
    uint16_t disconnects;     /* saturating, since init */
    uint8_t state;            /* up2s_state */
    uint8_t has_seq;          /* 0 until the first command of a connection is accepted */
    uint8_t last_result;      /* up2s_result of the last frame */
    uint8_t config_result;    /* up2s_config_result of init; != 0 -> every frame rejected */
} up2s_car_status;

/* Treat as opaque; use the accessors below (the ctypes binding only knows its size). */
typedef struct {
    up2s_car_config cfg;
    up2s_actuation out;   /* what the pins should be driven to right now */
    up2s_command last_cmd; /* last accepted command */
    up2s_car_status st;
} up2s_car;

void up2s_car_config_default(up2s_car_config *cfg, uint8_t car_id);

/* Initialise: state DISCONNECTED, outputs safe. Returns the config check result; on anything but
 * UP2S_CFG_OK the car keeps a safe output (from the default calibration) and rejects every frame. */
up2s_config_result up2s_car_init(up2s_car *car, const up2s_car_config *cfg, uint32_t now_ms);

/* A central connected: state IDLE (still braked); the sequence window restarts. */
void up2s_car_on_connect(up2s_car *car, uint32_t now_ms);

/* The central disconnected: brake, steering neutral, state DISCONNECTED. */
void up2s_car_on_disconnect(up2s_car *car, uint32_t now_ms);

/* Handle one received frame. Accepted frames update the outputs and feed the watchdog;
 * rejected ones change nothing but the rejection counter and last_result. Checks in order:
 * connected + valid config, stateless decode (length, CRC, version, flags, range), car id,
 * sequence (only once a command of this connection was accepted). */
up2s_result up2s_car_on_frame(up2s_car *car, const uint8_t *buf, size_t len, uint32_t now_ms);

/* Watchdog: call often (every loop()). While DRIVING, once now_ms - last_valid_ms >=
 * watchdog_timeout_ms: brake, steering neutral, state WATCHDOG, trips + 1. Returns true on the
 * call that tripped. A later valid command resumes driving. */
bool up2s_car_tick(up2s_car *car, uint32_t now_ms);

void up2s_car_get_outputs(const up2s_car *car, up2s_actuation *out);
void up2s_car_get_status(const up2s_car *car, up2s_car_status *out);

/* Telemetry frame for the current state. Returns UP2S_TELEM_LEN or 0 if cap is too small. */
size_t up2s_car_telemetry(const up2s_car *car, uint16_t battery_mv, uint8_t *buf, size_t cap);

/* ABI helpers for the host-side ctypes binding (sizes of the structs it allocates/mirrors). */
size_t up2s_abi_sizeof_car(void);
size_t up2s_abi_sizeof_car_config(void);
size_t up2s_abi_sizeof_car_status(void);
size_t up2s_abi_sizeof_actuation(void);
size_t up2s_abi_sizeof_command(void);
size_t up2s_abi_sizeof_telemetry(void);

#ifdef __cplusplus
}
#endif

#endif /* UP2S_CAR_H */
