/*
 * up2s_actuation.h - map a decoded command to TB6612FNG motor pins/PWM and a servo pulse.
 *
 * Integer arithmetic only (the ESP32-C3 has no FPU), no allocation, no Arduino.
 */
#ifndef UP2S_ACTUATION_H
#define UP2S_ACTUATION_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* Per-car calibration. All fields are fixed width so the Python ctypes mirror is exact. */
typedef struct {
    /* Motor (TB6612FNG channel A, PWMA on LEDC). */
    int16_t speed_limit_mm_s;      /* |speed| is clamped to this (physical limit of the car) */
    int16_t speed_full_scale_mm_s; /* speed that corresponds to 100 % duty (calibration) */
    int16_t speed_deadzone_mm_s;   /* |speed| below this -> brake (avoid a stalled, humming motor) */
    uint16_t motor_min_duty;       /* duty applied at the first speed above the dead zone (stiction) */
    uint8_t motor_pwm_bits;        /* LEDC resolution of PWMA, 1..14; max duty = 2^bits - 1 */
    uint8_t motor_reversed;        /* 1: swap AIN1/AIN2 (motor wired the other way round) */
    /* Steering servo (LEDC at servo_period_us). */
    uint8_t servo_pwm_bits;        /* LEDC resolution of the servo channel, 1..14 */
    uint8_t reserved0;             /* keep explicit: no hidden padding in the ctypes mirror */
    uint16_t servo_period_us;      /* 20000 us = 50 Hz */
    uint16_t servo_center_us;      /* nominal neutral pulse, e.g. 1500 us */
    int16_t servo_trim_us;         /* per-car neutral correction, added to servo_center_us */
    int16_t servo_us_per_rad;      /* pulse change per radian of wheel angle; sign = direction */
    int16_t steer_limit_mrad;      /* |steering| is clamped to this (mechanical end stop) */
    uint16_t servo_min_us;         /* hard pulse limits after trim (protect the linkage) */
    uint16_t servo_max_us;
} up2s_actuation_config;

typedef enum {
    UP2S_MOTOR_BRAKE = 0,   /* AIN1 = AIN2 = 1: short brake (TB6612FNG truth table) */
    UP2S_MOTOR_FORWARD = 1, /* AIN1 = 1, AIN2 = 0 (before motor_reversed swap) */
    UP2S_MOTOR_REVERSE = 2  /* AIN1 = 0, AIN2 = 1 (before motor_reversed swap) */
} up2s_motor_mode;

typedef struct {
    uint16_t motor_duty;        /* PWMA LEDC duty, 0..2^motor_pwm_bits-1 (0 while braking) */
    uint16_t servo_pulse_us;    /* servo pulse after clamping, rounded to whole microseconds */
    uint16_t servo_duty;        /* servo LEDC duty = round(pulse_us * 2^bits / period_us) */
    int16_t applied_speed_mm_s; /* speed after clamping and dead zone; 0 while braking */
    int16_t applied_steer_mrad; /* wheel angle represented by the quantized servo_duty */
    uint8_t ain1;               /* TB6612FNG AIN1 level (0/1) */
    uint8_t ain2;               /* TB6612FNG AIN2 level (0/1) */
    uint8_t motor_mode;         /* up2s_motor_mode (logical, before motor_reversed) */
    uint8_t reserved0;
} up2s_actuation;

/* Config validation result: 0 = valid, otherwise the number of the first bad field group. */
typedef enum {
    UP2S_CFG_OK = 0,
    UP2S_CFG_BAD_SPEED = 1,      /* limit <= 0, full_scale <= 0 or deadzone < 0 or > limit */
    UP2S_CFG_BAD_MOTOR_PWM = 2,  /* motor_pwm_bits not 1..14 or min_duty > max duty */
    UP2S_CFG_BAD_SERVO_PWM = 3,  /* servo_pwm_bits not 1..14 or period 0 */
    UP2S_CFG_BAD_SERVO_US = 4,   /* min >= max, max >= period, neutral outside [min, max] */
    UP2S_CFG_BAD_STEER = 5,      /* steer_limit_mrad <= 0 or servo_us_per_rad == 0 */
    UP2S_CFG_BAD_WATCHDOG = 6    /* up2s_car_config.watchdog_timeout_ms == 0 */
} up2s_config_result;

/* Defaults for a XIAO ESP32-C3 + TB6612FNG + micro servo 1:43 car (see PROTOCOL.md). */
void up2s_actuation_config_default(up2s_actuation_config *cfg);
up2s_config_result up2s_actuation_config_check(const up2s_actuation_config *cfg);

/* Map a drive command (speed mm/s, steering mrad) to actuator outputs. The config must have
 * passed up2s_actuation_config_check.
 * motor: v = clamp(speed, +-limit); |v| < deadzone -> brake, duty 0; else
 *        duty = min(max_duty, min_duty + round((max_duty - min_duty) * |v| / full_scale)).
 * servo: pulse = clamp(round(center + trim + steer * us_per_rad / 1000), min_us, max_us),
 *        steer first clamped to +-steer_limit_mrad. */
void up2s_actuation_drive(const up2s_actuation_config *cfg, int16_t speed_mm_s, int16_t steer_mrad,
                          up2s_actuation *out);

/* Safe output: motor short brake, steering at the trimmed neutral. */
void up2s_actuation_safe(const up2s_actuation_config *cfg, up2s_actuation *out);

#ifdef __cplusplus
}
#endif

#endif /* UP2S_ACTUATION_H */
