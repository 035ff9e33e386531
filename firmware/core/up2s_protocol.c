/* up2s_protocol.c - see up2s_protocol.h. */
#include "up2s_protocol.h"

uint16_t up2s_crc16(const uint8_t *data, size_t len)
{
    uint32_t crc = 0xFFFFu; /* unsigned 32-bit working value: no int promotion surprises */
    for (size_t i = 0; i < len; ++i) {
        crc ^= (uint32_t)data[i] << 8u;
        for (unsigned bit = 0; bit < 8u; ++bit) {
            crc = (crc & 0x8000u) ? ((crc << 1u) ^ 0x1021u) : (crc << 1u);
            crc &= 0xFFFFu;
        }
    }
    return (uint16_t)crc;
}

static uint16_t get_u16(const uint8_t *p)
{
    return (uint16_t)((uint32_t)p[0] | ((uint32_t)p[1] << 8u));
}

static int16_t get_i16(const uint8_t *p)
{
    /* Two's complement reinterpretation without implementation-defined conversion. */
    uint16_t u = get_u16(p);
    return (u & 0x8000u) ? (int16_t)(-(int32_t)(uint16_t)(~u) - 1) : (int16_t)u;
}

static void put_u16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)(v >> 8);
}

static void put_i16(uint8_t *p, int16_t v)
{
    put_u16(p, (uint16_t)v);
}

static bool in_wire_range(int32_t speed_mm_s, int32_t steer_mrad)
{
    return speed_mm_s >= -UP2S_SPEED_MAX_ABS_MM_S && speed_mm_s <= UP2S_SPEED_MAX_ABS_MM_S &&
           steer_mrad >= -UP2S_STEER_MAX_ABS_MRAD && steer_mrad <= UP2S_STEER_MAX_ABS_MRAD;
}

up2s_result up2s_decode_command(const uint8_t *buf, size_t len, up2s_command *out)
{
    if (buf == NULL || len != UP2S_CMD_LEN) {
        return UP2S_ERR_LENGTH;
    }
    if (up2s_crc16(buf, UP2S_CMD_LEN - 2u) != get_u16(&buf[UP2S_CMD_LEN - 2u])) {
        return UP2S_ERR_CRC;
    }
    if (buf[0] != UP2S_PROTOCOL_VERSION) {
        return UP2S_ERR_VERSION;
    }
    const uint8_t flags = buf[8];
    if (flags & UP2S_FLAGS_RESERVED_MASK) {
        return UP2S_ERR_FLAGS;
    }
    const int16_t speed = get_i16(&buf[4]);
    const int16_t steer = get_i16(&buf[6]);
    if (!in_wire_range(speed, steer)) {
        return UP2S_ERR_RANGE;
    }
    out->car_id = buf[1];
    out->seq = get_u16(&buf[2]);
    out->speed_mm_s = speed;
    out->steer_mrad = steer;
    out->stop = (flags & UP2S_FLAG_STOP) != 0u;
    return UP2S_OK;
}

size_t up2s_encode_command(const up2s_command *cmd, uint8_t *buf, size_t cap)
{
    if (cmd == NULL || buf == NULL || cap < UP2S_CMD_LEN ||
        !in_wire_range(cmd->speed_mm_s, cmd->steer_mrad)) {
        return 0u;
    }
    buf[0] = (uint8_t)UP2S_PROTOCOL_VERSION;
    buf[1] = cmd->car_id;
    put_u16(&buf[2], cmd->seq);
    put_i16(&buf[4], cmd->speed_mm_s);
    put_i16(&buf[6], cmd->steer_mrad);
    buf[8] = cmd->stop ? (uint8_t)UP2S_FLAG_STOP : 0u;
    put_u16(&buf[9], up2s_crc16(buf, UP2S_CMD_LEN - 2u));
    return UP2S_CMD_LEN;
}

size_t up2s_encode_telemetry(const up2s_telemetry *t, uint8_t *buf, size_t cap)
{
    if (t == NULL || buf == NULL || cap < UP2S_TELEM_LEN) {
        return 0u;
    }
    buf[0] = (uint8_t)UP2S_PROTOCOL_VERSION;
    buf[1] = t->car_id;
    buf[2] = t->state;
    put_u16(&buf[3], t->battery_mv);
    put_u16(&buf[5], t->last_seq);
    put_u16(&buf[7], t->watchdog_trips);
    put_u16(&buf[9], t->rejected_frames);
    put_u16(&buf[11], up2s_crc16(buf, UP2S_TELEM_LEN - 2u));
    return UP2S_TELEM_LEN;
}

up2s_result up2s_decode_telemetry(const uint8_t *buf, size_t len, up2s_telemetry *out)
{
    if (buf == NULL || len != UP2S_TELEM_LEN) {
        return UP2S_ERR_LENGTH;
    }
    if (up2s_crc16(buf, UP2S_TELEM_LEN - 2u) != get_u16(&buf[UP2S_TELEM_LEN - 2u])) {
        return UP2S_ERR_CRC;
    }
    if (buf[0] != UP2S_PROTOCOL_VERSION) {
        return UP2S_ERR_VERSION;
    }
    if (buf[2] > (uint8_t)UP2S_STATE_WATCHDOG) {
        return UP2S_ERR_RANGE;
    }
    out->car_id = buf[1];
    out->state = buf[2];
    out->battery_mv = get_u16(&buf[3]);
    out->last_seq = get_u16(&buf[5]);
    out->watchdog_trips = get_u16(&buf[7]);
    out->rejected_frames = get_u16(&buf[9]);
    return UP2S_OK;
}

up2s_result up2s_seq_check(uint16_t last, uint16_t next)
{
    const uint16_t ahead = (uint16_t)(next - last); /* modulo 2^16 */
    if (ahead == 0u) {
        return UP2S_ERR_SEQ_REPLAY;
    }
    if (ahead >= 0x8000u) {
        return UP2S_ERR_SEQ_STALE;
    }
    return UP2S_OK;
}
