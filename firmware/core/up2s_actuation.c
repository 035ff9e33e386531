/* up2s_actuation.c - see up2s_actuation.h. */
#include "up2s_actuation.h"

#include <stddef.h>

#define UP2S_MAX_LEDC_BITS 14u

/* Round-half-away-from-zero integer division; den may be negative, never zero. */
static int32_t div_round(int32_t num, int32_t den)
{
    if (den < 0) {
        num = -num;
        den = -den;
    }
    return num >= 0 ? (num + den / 2) / den : -((-num + den / 2) / den);
}

static int32_t clamp_i32(int32_t v, int32_t lo, int32_t hi)
{
    return v < lo ? lo : (v > hi ? hi : v);
}

void up2s_actuation_config_default(up2s_actuation_config *cfg)
{
    cfg->speed_limit_mm_s = 1500;
    cfg->speed_full_scale_mm_s = 2000;
    cfg->speed_deadzone_mm_s = 20;
    cfg->motor_min_duty = 150;
    cfg->motor_pwm_bits = 10;
    cfg->motor_reversed = 0;
    cfg->servo_pwm_bits = 14;
    cfg->reserved0 = 0;
    cfg->servo_period_us = 20000;
    cfg->servo_center_us = 1500;
    cfg->servo_trim_us = 0;
    cfg->servo_us_per_rad = 800;
    cfg->steer_limit_mrad = 400;
    cfg->servo_min_us = 1100;
    cfg->servo_max_us = 1900;
}

up2s_config_result up2s_actuation_config_check(const up2s_actuation_config *cfg)
{
    if (cfg->speed_limit_mm_s <= 0 || cfg->speed_full_scale_mm_s <= 0 || cfg->speed_deadzone_mm_s < 0 ||
        cfg->speed_deadzone_mm_s > cfg->speed_limit_mm_s) {
        return UP2S_CFG_BAD_SPEED;
    }
    if (cfg->motor_pwm_bits < 1u || cfg->motor_pwm_bits > UP2S_MAX_LEDC_BITS ||
        cfg->motor_min_duty > (uint16_t)((1u << cfg->motor_pwm_bits) - 1u)) {
        return UP2S_CFG_BAD_MOTOR_PWM;
    }
    if (cfg->servo_pwm_bits < 1u || cfg->servo_pwm_bits > UP2S_MAX_LEDC_BITS || cfg->servo_period_us == 0u) {
        return UP2S_CFG_BAD_SERVO_PWM;
    }
    const int32_t neutral_us = (int32_t)cfg->servo_center_us + cfg->servo_trim_us;
    if (cfg->servo_min_us >= cfg->servo_max_us || cfg->servo_max_us >= cfg->servo_period_us ||
        neutral_us < (int32_t)cfg->servo_min_us || neutral_us > (int32_t)cfg->servo_max_us) {
        return UP2S_CFG_BAD_SERVO_US;
    }
    if (cfg->steer_limit_mrad <= 0 || cfg->servo_us_per_rad == 0) {
        return UP2S_CFG_BAD_STEER;
    }
    return UP2S_CFG_OK;
}

/* Servo pulse (whole us) -> LEDC duty ticks, rounded to nearest: duty = pulse * 2^bits / period. */
static uint16_t servo_duty_from_us(const up2s_actuation_config *cfg, uint32_t pulse_us)
{
    const uint32_t scaled = pulse_us << cfg->servo_pwm_bits; /* <= 65535 * 2^14 < 2^31 */
    return (uint16_t)((scaled + cfg->servo_period_us / 2u) / cfg->servo_period_us);
}

/* LEDC duty ticks -> pulse length in nanoseconds actually produced: duty * period / 2^bits. */
static int32_t servo_ns_from_duty(const up2s_actuation_config *cfg, uint16_t duty)
{
    const uint32_t q = (uint32_t)duty * cfg->servo_period_us; /* <= 16383 * 65535 < 2^30 */
    const uint32_t hi = q >> cfg->servo_pwm_bits;
    const uint32_t lo = q & ((1u << cfg->servo_pwm_bits) - 1u);
    const uint32_t half = 1u << (cfg->servo_pwm_bits - 1u);
    return (int32_t)(hi * 1000u + ((lo * 1000u + half) >> cfg->servo_pwm_bits));
}

static void set_servo(const up2s_actuation_config *cfg, int32_t steer_mrad, up2s_actuation *out)
{
    const int32_t neutral_ns = ((int32_t)cfg->servo_center_us + cfg->servo_trim_us) * 1000;
    const int32_t s = clamp_i32(steer_mrad, -cfg->steer_limit_mrad, cfg->steer_limit_mrad);
    /* mrad * (us/rad) = ns */
    const int32_t pulse_ns = neutral_ns + s * cfg->servo_us_per_rad;
    const int32_t pulse_us = clamp_i32(div_round(pulse_ns, 1000), cfg->servo_min_us, cfg->servo_max_us);
    out->servo_pulse_us = (uint16_t)pulse_us;
    out->servo_duty = servo_duty_from_us(cfg, (uint32_t)pulse_us);
    /* ns / (us/rad) = mrad: the angle the quantized duty really commands. */
    out->applied_steer_mrad =
        (int16_t)div_round(servo_ns_from_duty(cfg, out->servo_duty) - neutral_ns, cfg->servo_us_per_rad);
}

static void set_brake(up2s_actuation *out)
{
    out->motor_mode = (uint8_t)UP2S_MOTOR_BRAKE;
    out->ain1 = 1u;
    out->ain2 = 1u;
    out->motor_duty = 0u;
    out->applied_speed_mm_s = 0;
}

void up2s_actuation_drive(const up2s_actuation_config *cfg, int16_t speed_mm_s, int16_t steer_mrad,
                          up2s_actuation *out)
{
    out->reserved0 = 0u;
    set_servo(cfg, steer_mrad, out);

    const int32_t v = clamp_i32(speed_mm_s, -cfg->speed_limit_mm_s, cfg->speed_limit_mm_s);
    const int32_t mag = v < 0 ? -v : v;
    if (mag < cfg->speed_deadzone_mm_s || mag == 0) {
        set_brake(out);
        return;
    }
    const int32_t max_duty = (int32_t)((1u << cfg->motor_pwm_bits) - 1u);
    const int32_t span = max_duty - (int32_t)cfg->motor_min_duty;
    const int32_t duty = (int32_t)cfg->motor_min_duty + div_round(span * mag, cfg->speed_full_scale_mm_s);
    out->motor_duty = (uint16_t)(duty > max_duty ? max_duty : duty);
    out->applied_speed_mm_s = (int16_t)v;

    const int forward = v > 0;
    out->motor_mode = (uint8_t)(forward ? UP2S_MOTOR_FORWARD : UP2S_MOTOR_REVERSE);
    const int pin1_high = cfg->motor_reversed ? !forward : forward;
    out->ain1 = (uint8_t)(pin1_high ? 1u : 0u);
    out->ain2 = (uint8_t)(pin1_high ? 0u : 1u);
}

void up2s_actuation_safe(const up2s_actuation_config *cfg, up2s_actuation *out)
{
    out->reserved0 = 0u;
    set_servo(cfg, 0, out);
    set_brake(out);
}
