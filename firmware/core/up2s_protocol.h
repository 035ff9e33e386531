/*
 * up2s_protocol.h - wire format of the up2speed BLE command link (see firmware/PROTOCOL.md).
 *
 * Pure functions only: no state, no allocation, no Arduino. All multi-byte fields are
 * little-endian. The same byte layouts are implemented in common/protocol.py and both are
 * tested against firmware/test_vectors.json.
 */
#ifndef UP2S_PROTOCOL_H
#define UP2S_PROTOCOL_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define UP2S_PROTOCOL_VERSION 1u

/* Command frame (host -> car, NUS RX characteristic, write without response). */
#define UP2S_CMD_LEN 11u
/* Telemetry frame (car -> host, NUS TX characteristic, notify). */
#define UP2S_TELEM_LEN 13u

/* Wire validity ranges. A frame outside them is rejected as a whole (UP2S_ERR_RANGE); the
 * per-car physical limits in up2s_actuation_config clamp further. */
#define UP2S_SPEED_MAX_ABS_MM_S 5000
#define UP2S_STEER_MAX_ABS_MRAD 1000

/* Command flags byte. Reserved bits must be zero. */
#define UP2S_FLAG_STOP 0x01u
#define UP2S_FLAGS_RESERVED_MASK 0xFEu

/* Result codes. Codes 1..5 come from stateless decoding, 6.. from the car state machine.
 * The numeric values are part of the shared test vectors (keep in sync with protocol.py). */
typedef enum {
    UP2S_OK = 0,
    UP2S_ERR_LENGTH = 1,   /* frame length != UP2S_CMD_LEN */
    UP2S_ERR_CRC = 2,      /* CRC-16/CCITT-FALSE mismatch */
    UP2S_ERR_VERSION = 3,  /* protocol version byte != UP2S_PROTOCOL_VERSION */
    UP2S_ERR_FLAGS = 4,    /* reserved flag bits set */
    UP2S_ERR_RANGE = 5,    /* speed or steering outside the wire range */
    UP2S_ERR_CAR_ID = 6,   /* frame addressed to another car */
    UP2S_ERR_SEQ_REPLAY = 7, /* sequence number equal to the last accepted one */
    UP2S_ERR_SEQ_STALE = 8,  /* sequence number older than the last accepted one */
    UP2S_ERR_NOT_CONNECTED = 9 /* frame while no central is connected */
} up2s_result;

typedef struct {
    uint8_t car_id;
    uint16_t seq;
    int16_t speed_mm_s;  /* signed longitudinal speed, mm/s, + = forward */
    int16_t steer_mrad;  /* front-wheel steering angle, milliradians, + = left */
    bool stop;           /* true: brake and centre the steering, speed/steer ignored */
} up2s_command;

/* Car state reported in telemetry and kept by up2s_car. Values are on the wire. */
typedef enum {
    UP2S_STATE_DISCONNECTED = 0, /* no central connected: braked, steering neutral */
    UP2S_STATE_IDLE = 1,         /* connected, no valid command yet: braked */
    UP2S_STATE_DRIVING = 2,      /* applying the last valid drive command */
    UP2S_STATE_STOPPED = 3,      /* last valid command had the stop flag: braked */
    UP2S_STATE_WATCHDOG = 4      /* no valid command for watchdog_timeout_ms: braked */
} up2s_state;

typedef struct {
    uint8_t car_id;
    uint8_t state;          /* up2s_state */
    uint16_t battery_mv;    /* battery voltage, millivolts */
    uint16_t last_seq;      /* last accepted command sequence number */
    uint16_t watchdog_trips; /* saturating count of watchdog timeouts since boot */
    uint16_t rejected_frames; /* saturating count of rejected frames since boot */
} up2s_telemetry;

/* CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor.
 * Check value: crc("123456789") == 0x29B1. */
uint16_t up2s_crc16(const uint8_t *data, size_t len);

/* Stateless decode of a command frame: length, CRC, version, flags, ranges (in that order).
 * On success fills *out and returns UP2S_OK; otherwise *out is untouched. */
up2s_result up2s_decode_command(const uint8_t *buf, size_t len, up2s_command *out);

/* Encode a command (host side / tests). Returns bytes written (UP2S_CMD_LEN) or 0 if cap is
 * too small or a field is outside the wire range. */
size_t up2s_encode_command(const up2s_command *cmd, uint8_t *buf, size_t cap);

/* Encode / decode a telemetry frame. Encode returns UP2S_TELEM_LEN or 0 if cap too small. */
size_t up2s_encode_telemetry(const up2s_telemetry *t, uint8_t *buf, size_t cap);
up2s_result up2s_decode_telemetry(const uint8_t *buf, size_t len, up2s_telemetry *out);

/* Sequence acceptance with 16-bit wrap: new is accepted iff it is 1..32767 steps ahead of last
 * (modulo 2^16). Returns UP2S_OK, UP2S_ERR_SEQ_REPLAY (equal) or UP2S_ERR_SEQ_STALE (behind, or
 * exactly 32768 apart, which is ambiguous). */
up2s_result up2s_seq_check(uint16_t last, uint16_t next);

#ifdef __cplusplus
}
#endif

#endif /* UP2S_PROTOCOL_H */
