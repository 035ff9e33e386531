/* Host tests of the speed -> TB6612FNG and steering -> servo mapping (up2s_actuation). */
#include "check.h"
#include "up2s_actuation.h"

static up2s_actuation_config defaults(void)
{
    up2s_actuation_config c;
    up2s_actuation_config_default(&c);
    return c;
}

static up2s_actuation drive(const up2s_actuation_config *c, int16_t v, int16_t s)
{
    up2s_actuation a;
    up2s_actuation_drive(c, v, s, &a);
    return a;
}

/* Defaults: limit 1500, full scale 2000 mm/s, dead zone 20 mm/s, min duty 150, 10-bit PWM (max 1023). */
static void test_motor_mapping(void)
{
    const up2s_actuation_config c = defaults();
    CHECK_EQ(up2s_actuation_config_check(&c), UP2S_CFG_OK);

    up2s_actuation a = drive(&c, 1000, 0); /* 150 + round(873 * 1000 / 2000 = 436.5) = 587 */
    CHECK_EQ(a.motor_duty, 587);
    CHECK_EQ(a.motor_mode, UP2S_MOTOR_FORWARD);
    CHECK_EQ(a.ain1, 1);
    CHECK_EQ(a.ain2, 0);
    CHECK_EQ(a.applied_speed_mm_s, 1000);

    a = drive(&c, -1000, 0);
    CHECK_EQ(a.motor_duty, 587);
    CHECK_EQ(a.motor_mode, UP2S_MOTOR_REVERSE);
    CHECK_EQ(a.ain1, 0);
    CHECK_EQ(a.ain2, 1);
    CHECK_EQ(a.applied_speed_mm_s, -1000);

    a = drive(&c, 3000, 0); /* clamped to 1500: 150 + round(654.75) = 805 */
    CHECK_EQ(a.motor_duty, 805);
    CHECK_EQ(a.applied_speed_mm_s, 1500);
    a = drive(&c, -5000, 0);
    CHECK_EQ(a.motor_duty, 805);
    CHECK_EQ(a.applied_speed_mm_s, -1500);

    a = drive(&c, 19, 0); /* inside the dead zone: short brake */
    CHECK_EQ(a.motor_mode, UP2S_MOTOR_BRAKE);
    CHECK_EQ(a.motor_duty, 0);
    CHECK_EQ(a.ain1, 1);
    CHECK_EQ(a.ain2, 1);
    CHECK_EQ(a.applied_speed_mm_s, 0);

    a = drive(&c, 20, 0); /* 150 + round(8.73) = 159 */
    CHECK_EQ(a.motor_duty, 159);
    a = drive(&c, 0, 0);
    CHECK_EQ(a.motor_mode, UP2S_MOTOR_BRAKE);

    up2s_actuation_config full = c;
    full.speed_limit_mm_s = 2000;
    CHECK_EQ(drive(&full, 2000, 0).motor_duty, 1023);
    full.speed_full_scale_mm_s = 1000; /* beyond full scale the duty saturates at 2^bits - 1 */
    CHECK_EQ(drive(&full, 2000, 0).motor_duty, 1023);

    up2s_actuation_config rev = c;
    rev.motor_reversed = 1;
    a = drive(&rev, 1000, 0);
    CHECK_EQ(a.motor_mode, UP2S_MOTOR_FORWARD);
    CHECK_EQ(a.ain1, 0);
    CHECK_EQ(a.ain2, 1);
    CHECK_EQ(drive(&rev, 0, 0).ain1, 1); /* brake is symmetric */

    /* Duty is monotonic in |v| and symmetric in sign over the whole wire range. */
    uint16_t prev = 0;
    for (int v = 0; v <= 5000; ++v) {
        const up2s_actuation p = drive(&c, (int16_t)v, 0);
        const up2s_actuation n = drive(&c, (int16_t)-v, 0);
        if (p.motor_duty < prev || p.motor_duty != n.motor_duty) {
            CHECK_EQ(v, -1);
            break;
        }
        prev = p.motor_duty;
    }
}

/* Defaults: 1500 us centre, 800 us/rad, steering limit 400 mrad, pulse 1100..1900 us, 14-bit at 50 Hz
 * (one LEDC step = 20000 / 16384 = 1.2207 us). */
static void test_servo_mapping(void)
{
    const up2s_actuation_config c = defaults();
    up2s_actuation a = drive(&c, 0, 0);
    CHECK_EQ(a.servo_pulse_us, 1500);
    CHECK_EQ(a.servo_duty, 1229); /* round(1500 * 16384 / 20000 = 1228.8) */
    CHECK_EQ(a.applied_steer_mrad, 0);

    a = drive(&c, 0, 100); /* 1580 us -> duty round(1294.336) = 1294 -> 1579.59 us -> 99.49 mrad */
    CHECK_EQ(a.servo_pulse_us, 1580);
    CHECK_EQ(a.servo_duty, 1294);
    CHECK_EQ(a.applied_steer_mrad, 99);

    a = drive(&c, 0, -250); /* 1300 us -> 1065 -> 1300.05 us -> -249.94 mrad */
    CHECK_EQ(a.servo_pulse_us, 1300);
    CHECK_EQ(a.servo_duty, 1065);
    CHECK_EQ(a.applied_steer_mrad, -250);

    a = drive(&c, 0, 500); /* clamped to 400 mrad: 1820 us -> 1491 */
    CHECK_EQ(a.servo_pulse_us, 1820);
    CHECK_EQ(a.servo_duty, 1491);
    CHECK_EQ(a.applied_steer_mrad, 400);

    up2s_actuation_config trim = c;
    trim.servo_trim_us = 37;
    a = drive(&trim, 0, 0);
    CHECK_EQ(a.servo_pulse_us, 1537);
    CHECK_EQ(a.servo_duty, 1259); /* round(1259.11) */
    CHECK_EQ(a.applied_steer_mrad, 0);
    a = drive(&trim, 0, 400);
    CHECK_EQ(a.servo_pulse_us, 1857);
    CHECK_EQ(a.applied_steer_mrad, 400);

    trim.servo_trim_us = 150; /* neutral 1650: full left would need 1970 us, clipped to 1900 */
    a = drive(&trim, 0, 400);
    CHECK_EQ(a.servo_pulse_us, 1900);
    CHECK_EQ(a.servo_duty, 1556); /* round(1556.48) -> 1899.41 us */
    CHECK_EQ(a.applied_steer_mrad, 312);

    up2s_actuation_config frac = c;
    frac.servo_us_per_rad = 777; /* 0.777 us per mrad: whole-microsecond rounding is visible */
    CHECK_EQ(drive(&frac, 0, 1).servo_pulse_us, 1501);
    CHECK_EQ(drive(&frac, 0, -1).servo_pulse_us, 1499);
    CHECK_EQ(drive(&frac, 0, 3).servo_pulse_us, 1502);

    up2s_actuation_config rev = c;
    rev.servo_us_per_rad = -800; /* servo mounted the other way */
    a = drive(&rev, 0, 100);
    CHECK_EQ(a.servo_pulse_us, 1420);
    CHECK_EQ(a.applied_steer_mrad, 100);

    /* Quantization error bound: whole us (<= 0.5 us) plus half an LEDC step (0.61 us) is
     * <= 1.39 us = 1.74 mrad at 800 us/rad, plus 0.5 mrad output rounding. */
    uint16_t prev = 0;
    for (int s = -400; s <= 400; ++s) {
        a = drive(&c, 0, (int16_t)s);
        const int err = a.applied_steer_mrad - s;
        if (err > 2 || err < -2 || a.servo_duty < prev) {
            CHECK_EQ(s, 100000);
            break;
        }
        prev = a.servo_duty;
    }
}

static void test_safe_output(void)
{
    up2s_actuation_config c = defaults();
    c.servo_trim_us = -20;
    up2s_actuation a;
    up2s_actuation_safe(&c, &a);
    CHECK_EQ(a.motor_mode, UP2S_MOTOR_BRAKE);
    CHECK_EQ(a.ain1, 1);
    CHECK_EQ(a.ain2, 1);
    CHECK_EQ(a.motor_duty, 0);
    CHECK_EQ(a.servo_pulse_us, 1480);
    CHECK_EQ(a.servo_duty, 1212); /* round(1212.416) -> 1479.49 us: LEDC cannot hit 1480 exactly */
    CHECK_EQ(a.applied_speed_mm_s, 0);
    CHECK_EQ(a.applied_steer_mrad, -1); /* -0.51 us / 800 us/rad = -0.64 mrad, rounded */
}

static void test_config_check(void)
{
    up2s_actuation_config c = defaults();
    c.speed_limit_mm_s = 0;
    CHECK_EQ(up2s_actuation_config_check(&c), UP2S_CFG_BAD_SPEED);
    c = defaults();
    c.speed_deadzone_mm_s = 1501;
    CHECK_EQ(up2s_actuation_config_check(&c), UP2S_CFG_BAD_SPEED);
    c = defaults();
    c.motor_pwm_bits = 15;
    CHECK_EQ(up2s_actuation_config_check(&c), UP2S_CFG_BAD_MOTOR_PWM);
    c = defaults();
    c.motor_min_duty = 1024;
    CHECK_EQ(up2s_actuation_config_check(&c), UP2S_CFG_BAD_MOTOR_PWM);
    c = defaults();
    c.servo_pwm_bits = 0;
    CHECK_EQ(up2s_actuation_config_check(&c), UP2S_CFG_BAD_SERVO_PWM);
    c = defaults();
    c.servo_min_us = 1900;
    CHECK_EQ(up2s_actuation_config_check(&c), UP2S_CFG_BAD_SERVO_US);
    c = defaults();
    c.servo_trim_us = 401; /* neutral 1901 > max 1900 */
    CHECK_EQ(up2s_actuation_config_check(&c), UP2S_CFG_BAD_SERVO_US);
    c = defaults();
    c.servo_us_per_rad = 0;
    CHECK_EQ(up2s_actuation_config_check(&c), UP2S_CFG_BAD_STEER);
}

int main(void)
{
    test_motor_mapping();
    test_servo_mapping();
    test_safe_output();
    test_config_check();
    return check_report("test_actuation");
}
