/* up2s_car.c - see up2s_car.h. */
#include "up2s_car.h"

static void sat_inc(uint16_t *counter)
{
    if (*counter != UINT16_MAX) {
        ++*counter;
    }
}

static void go_safe(up2s_car *car, up2s_state state)
{
    up2s_actuation_safe(&car->cfg.act, &car->out);
    car->st.state = (uint8_t)state;
}

void up2s_car_config_default(up2s_car_config *cfg, uint8_t car_id)
{
    up2s_actuation_config_default(&cfg->act);
    cfg->watchdog_timeout_ms = UP2S_DEFAULT_WATCHDOG_TIMEOUT_MS;
    cfg->car_id = car_id;
    cfg->reserved0 = 0u;
}

up2s_config_result up2s_car_init(up2s_car *car, const up2s_car_config *cfg, uint32_t now_ms)
{
    up2s_config_result res = up2s_actuation_config_check(&cfg->act);
    if (res == UP2S_CFG_OK && cfg->watchdog_timeout_ms == 0u) {
        res = UP2S_CFG_BAD_WATCHDOG;
    }
    car->cfg = *cfg;
    if (res != UP2S_CFG_OK) {
        /* Invalid calibration: the safe output still needs a valid one to be computed from. */
        up2s_actuation_config_default(&car->cfg.act);
    }
    car->st.last_valid_ms = now_ms;
    car->st.last_seq = 0u;
    car->st.watchdog_trips = 0u;
    car->st.rejected_frames = 0u;
    car->st.disconnects = 0u;
    car->st.has_seq = 0u;
    car->st.last_result = (uint8_t)UP2S_OK;
    car->st.config_result = (uint8_t)res;
    car->last_cmd.car_id = cfg->car_id;
    car->last_cmd.seq = 0u;
    car->last_cmd.speed_mm_s = 0;
    car->last_cmd.steer_mrad = 0;
    car->last_cmd.stop = true;
    go_safe(car, UP2S_STATE_DISCONNECTED);
    return res;
}

void up2s_car_on_connect(up2s_car *car, uint32_t now_ms)
{
    car->st.has_seq = 0u;
    car->st.last_valid_ms = now_ms;
    go_safe(car, UP2S_STATE_IDLE);
}

void up2s_car_on_disconnect(up2s_car *car, uint32_t now_ms)
{
    (void)now_ms;
    car->st.has_seq = 0u;
    sat_inc(&car->st.disconnects);
    go_safe(car, UP2S_STATE_DISCONNECTED);
}

static up2s_result reject(up2s_car *car, up2s_result why)
{
    sat_inc(&car->st.rejected_frames);
    car->st.last_result = (uint8_t)why;
    return why;
}

up2s_result up2s_car_on_frame(up2s_car *car, const uint8_t *buf, size_t len, uint32_t now_ms)
{
    if (car->st.config_result != (uint8_t)UP2S_CFG_OK || car->st.state == (uint8_t)UP2S_STATE_DISCONNECTED) {
        return reject(car, UP2S_ERR_NOT_CONNECTED);
    }
    up2s_command cmd;
    const up2s_result res = up2s_decode_command(buf, len, &cmd);
    if (res != UP2S_OK) {
        return reject(car, res);
    }
    if (cmd.car_id != car->cfg.car_id) {
        return reject(car, UP2S_ERR_CAR_ID);
    }
    if (car->st.has_seq) {
        const up2s_result seq_res = up2s_seq_check(car->st.last_seq, cmd.seq);
        if (seq_res != UP2S_OK) {
            return reject(car, seq_res);
        }
    }
    car->st.has_seq = 1u;
    car->st.last_seq = cmd.seq;
    car->st.last_valid_ms = now_ms;
    car->st.last_result = (uint8_t)UP2S_OK;
    car->last_cmd = cmd;
    if (cmd.stop) {
        go_safe(car, UP2S_STATE_STOPPED);
    } else {
        up2s_actuation_drive(&car->cfg.act, cmd.speed_mm_s, cmd.steer_mrad, &car->out);
        car->st.state = (uint8_t)UP2S_STATE_DRIVING;
    }
    return UP2S_OK;
}

bool up2s_car_tick(up2s_car *car, uint32_t now_ms)
{
    if (car->st.state != (uint8_t)UP2S_STATE_DRIVING) {
        return false;
    }
    const uint32_t age_ms = now_ms - car->st.last_valid_ms; /* unsigned: survives millis() wrap */
    if (age_ms < car->cfg.watchdog_timeout_ms) {
        return false;
    }
    sat_inc(&car->st.watchdog_trips);
    go_safe(car, UP2S_STATE_WATCHDOG);
    return true;
}

void up2s_car_get_outputs(const up2s_car *car, up2s_actuation *out)
{
    *out = car->out;
}

void up2s_car_get_status(const up2s_car *car, up2s_car_status *out)
{
    *out = car->st;
}

size_t up2s_car_telemetry(const up2s_car *car, uint16_t battery_mv, uint8_t *buf, size_t cap)
{
    up2s_telemetry t;
    t.car_id = car->cfg.car_id;
    t.state = car->st.state;
    t.battery_mv = battery_mv;
    t.last_seq = car->st.last_seq;
    t.watchdog_trips = car->st.watchdog_trips;
    t.rejected_frames = car->st.rejected_frames;
    return up2s_encode_telemetry(&t, buf, cap);
}

size_t up2s_abi_sizeof_car(void) { return sizeof(up2s_car); }
size_t up2s_abi_sizeof_car_config(void) { return sizeof(up2s_car_config); }
size_t up2s_abi_sizeof_car_status(void) { return sizeof(up2s_car_status); }
size_t up2s_abi_sizeof_actuation(void) { return sizeof(up2s_actuation); }
size_t up2s_abi_sizeof_command(void) { return sizeof(up2s_command); }
size_t up2s_abi_sizeof_telemetry(void) { return sizeof(up2s_telemetry); }
