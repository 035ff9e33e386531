/* Host tests of the car state machine: acceptance, watchdog, disconnect, telemetry. */
#include <string.h>

#include "check.h"
#include "up2s_car.h"
#include "up2s_test_vectors.h"

static size_t frame(uint8_t car_id, uint16_t seq, int16_t v, int16_t s, bool stop, uint8_t *buf)
{
    const up2s_command c = {car_id, seq, v, s, stop};
    return up2s_encode_command(&c, buf, UP2S_CMD_LEN);
}

static void new_car(up2s_car *car, uint8_t id, uint32_t now_ms)
{
    up2s_car_config cfg;
    up2s_car_config_default(&cfg, id);
    CHECK_EQ(up2s_car_init(car, &cfg, now_ms), UP2S_CFG_OK);
}

static void check_safe(const up2s_car *car, int state)
{
    up2s_actuation out;
    up2s_car_status st;
    up2s_car_get_outputs(car, &out);
    up2s_car_get_status(car, &st);
    CHECK_EQ(st.state, state);
    CHECK_EQ(out.motor_mode, UP2S_MOTOR_BRAKE);
    CHECK_EQ(out.ain1, 1);
    CHECK_EQ(out.ain2, 1);
    CHECK_EQ(out.motor_duty, 0);
    CHECK_EQ(out.servo_pulse_us, 1500);
    CHECK_EQ(out.applied_steer_mrad, 0);
}

static void test_watchdog_boundaries(uint32_t t0)
{
    up2s_car car;
    uint8_t buf[UP2S_CMD_LEN];
    new_car(&car, 3, t0);
    check_safe(&car, UP2S_STATE_DISCONNECTED);
    up2s_car_on_connect(&car, t0);
    check_safe(&car, UP2S_STATE_IDLE);

    frame(3, 1, 1000, 100, false, buf);
    CHECK_EQ(up2s_car_on_frame(&car, buf, sizeof buf, t0 + 5u), UP2S_OK);
    up2s_actuation out;
    up2s_car_get_outputs(&car, &out);
    CHECK_EQ(out.motor_duty, 587);
    CHECK_EQ(out.servo_pulse_us, 1580);

    CHECK(!up2s_car_tick(&car, t0 + 5u + 199u)); /* 199 ms: still driving */
    up2s_car_status st;
    up2s_car_get_status(&car, &st);
    CHECK_EQ(st.state, UP2S_STATE_DRIVING);
    up2s_car_get_outputs(&car, &out);
    CHECK_EQ(out.motor_duty, 587);

    CHECK(up2s_car_tick(&car, t0 + 5u + 200u)); /* 200 ms: trips exactly once */
    CHECK(!up2s_car_tick(&car, t0 + 5u + 201u));
    check_safe(&car, UP2S_STATE_WATCHDOG);
    up2s_car_get_status(&car, &st);
    CHECK_EQ(st.watchdog_trips, 1);

    /* A new valid command resumes driving. */
    frame(3, 2, -500, 0, false, buf);
    CHECK_EQ(up2s_car_on_frame(&car, buf, sizeof buf, t0 + 300u), UP2S_OK);
    up2s_car_get_outputs(&car, &out);
    CHECK_EQ(out.motor_mode, UP2S_MOTOR_REVERSE);
    CHECK(!up2s_car_tick(&car, t0 + 300u + 199u));
    CHECK(up2s_car_tick(&car, t0 + 300u + 201u));
    up2s_car_get_status(&car, &st);
    CHECK_EQ(st.watchdog_trips, 2);
}

static void test_rejected_frames_do_not_feed_watchdog(void)
{
    up2s_car car;
    uint8_t buf[UP2S_CMD_LEN];
    new_car(&car, 3, 0);
    up2s_car_on_connect(&car, 0);
    frame(3, 10, 800, 0, false, buf);
    CHECK_EQ(up2s_car_on_frame(&car, buf, sizeof buf, 0), UP2S_OK);
    /* Replays keep arriving but are not fresh commands: the watchdog still trips at 200 ms. */
    for (uint32_t t = 20; t < 200; t += 20) {
        CHECK_EQ(up2s_car_on_frame(&car, buf, sizeof buf, t), UP2S_ERR_SEQ_REPLAY);
        CHECK(!up2s_car_tick(&car, t));
    }
    CHECK(up2s_car_tick(&car, 200));
    check_safe(&car, UP2S_STATE_WATCHDOG);
    up2s_car_status st;
    up2s_car_get_status(&car, &st);
    CHECK_EQ(st.rejected_frames, 9);
    CHECK_EQ(st.last_result, UP2S_ERR_SEQ_REPLAY);
}

static void test_disconnect(void)
{
    up2s_car car;
    uint8_t buf[UP2S_CMD_LEN];
    new_car(&car, 5, 1000);
    /* Not connected yet: frames are refused and the car stays braked. */
    frame(5, 1, 1000, 0, false, buf);
    CHECK_EQ(up2s_car_on_frame(&car, buf, sizeof buf, 1000), UP2S_ERR_NOT_CONNECTED);
    check_safe(&car, UP2S_STATE_DISCONNECTED);

    up2s_car_on_connect(&car, 1000);
    CHECK_EQ(up2s_car_on_frame(&car, buf, sizeof buf, 1010), UP2S_OK);
    up2s_car_on_disconnect(&car, 1020); /* immediately safe, long before the watchdog */
    check_safe(&car, UP2S_STATE_DISCONNECTED);
    CHECK(!up2s_car_tick(&car, 5000)); /* not a watchdog trip */
    up2s_car_status st;
    up2s_car_get_status(&car, &st);
    CHECK_EQ(st.disconnects, 1);
    CHECK_EQ(st.watchdog_trips, 0);

    /* A new connection restarts the sequence window (a restarted host begins at seq 0). */
    up2s_car_on_connect(&car, 2000);
    frame(5, 0, 300, 0, false, buf);
    CHECK_EQ(up2s_car_on_frame(&car, buf, sizeof buf, 2001), UP2S_OK);
}

static void test_stop_flag(void)
{
    up2s_car car;
    uint8_t buf[UP2S_CMD_LEN];
    new_car(&car, 1, 0);
    up2s_car_on_connect(&car, 0);
    frame(1, 1, 1200, -300, false, buf);
    CHECK_EQ(up2s_car_on_frame(&car, buf, sizeof buf, 0), UP2S_OK);
    frame(1, 2, 1200, -300, true, buf); /* stop wins over the speed/steer fields */
    CHECK_EQ(up2s_car_on_frame(&car, buf, sizeof buf, 10), UP2S_OK);
    check_safe(&car, UP2S_STATE_STOPPED);
    CHECK(!up2s_car_tick(&car, 10000)); /* already braked: no watchdog trip counted */
    up2s_car_status st;
    up2s_car_get_status(&car, &st);
    CHECK_EQ(st.watchdog_trips, 0);
}

static void test_shared_scenario(void)
{
    up2s_car car;
    new_car(&car, VEC_SCENARIO_CAR_ID, 0);
    up2s_car_on_connect(&car, 0);
    int rejected = 0;
    for (size_t i = 0; i < VEC_COUNT(VEC_SCENARIO); ++i) {
        const vec_step *s = &VEC_SCENARIO[i];
        const up2s_result r = up2s_car_on_frame(&car, s->bytes, s->len, s->now_ms);
        CHECK_EQ_V("scenario", r, s->result);
        rejected += r != UP2S_OK;
        up2s_car_status st;
        up2s_car_get_status(&car, &st);
        CHECK_EQ_V("scenario state", st.state, s->state);
    }
    up2s_car_status st;
    up2s_car_get_status(&car, &st);
    CHECK_EQ(st.rejected_frames, rejected);
}

static void test_telemetry_and_bad_config(void)
{
    up2s_car car;
    uint8_t buf[UP2S_CMD_LEN];
    new_car(&car, 9, 0);
    up2s_car_on_connect(&car, 0);
    frame(9, 77, 100, 0, false, buf);
    CHECK_EQ(up2s_car_on_frame(&car, buf, sizeof buf, 0), UP2S_OK);
    CHECK_EQ(up2s_car_on_frame(&car, buf, 3, 1), UP2S_ERR_LENGTH);
    CHECK(up2s_car_tick(&car, 250));
    uint8_t tb[UP2S_TELEM_LEN];
    CHECK_EQ(up2s_car_telemetry(&car, 3700, tb, sizeof tb), UP2S_TELEM_LEN);
    up2s_telemetry t;
    CHECK_EQ(up2s_decode_telemetry(tb, sizeof tb, &t), UP2S_OK);
    CHECK_EQ(t.car_id, 9);
    CHECK_EQ(t.state, UP2S_STATE_WATCHDOG);
    CHECK_EQ(t.battery_mv, 3700);
    CHECK_EQ(t.last_seq, 77);
    CHECK_EQ(t.watchdog_trips, 1);
    CHECK_EQ(t.rejected_frames, 1);
    CHECK_EQ(up2s_car_telemetry(&car, 3700, tb, sizeof tb - 1u), 0);

    up2s_car_config cfg;
    up2s_car_config_default(&cfg, 9);
    cfg.watchdog_timeout_ms = 0;
    CHECK_EQ(up2s_car_init(&car, &cfg, 0), UP2S_CFG_BAD_WATCHDOG);
    up2s_car_on_connect(&car, 0);
    CHECK_EQ(up2s_car_on_frame(&car, buf, sizeof buf, 0), UP2S_ERR_NOT_CONNECTED);
    check_safe(&car, UP2S_STATE_IDLE);
}

int main(void)
{
    test_watchdog_boundaries(0u);
    test_watchdog_boundaries(UINT32_MAX - 100u); /* millis() wraps between command and trip */
    test_rejected_frames_do_not_feed_watchdog();
    test_disconnect();
    test_stop_flag();
    test_shared_scenario();
    test_telemetry_and_bad_config();
    return check_report("test_car");
}
