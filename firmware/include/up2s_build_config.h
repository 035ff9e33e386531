/*
 * up2s_build_config.h - per-car settings, set from platformio.ini (one [env:carN] per car):
 *   -DUP2S_CAR_ID=3 -DUP2S_SERVO_TRIM_US=-12 ...
 * Everything not set here keeps the core's default calibration (up2s_actuation_config_default).
 */
#ifndef UP2S_BUILD_CONFIG_H
#define UP2S_BUILD_CONFIG_H

#ifndef UP2S_CAR_ID
#error "define UP2S_CAR_ID (0..255) in the build flags of this car's [env:carN]"
#endif
#ifndef UP2S_SERVO_TRIM_US
#define UP2S_SERVO_TRIM_US 0 /* neutral correction, microseconds */
#endif
#ifndef UP2S_SERVO_US_PER_RAD
#define UP2S_SERVO_US_PER_RAD 800 /* negative if the servo is mounted the other way */
#endif
#ifndef UP2S_SPEED_FULL_SCALE_MM_S
#define UP2S_SPEED_FULL_SCALE_MM_S 2000 /* measured speed at 100 % duty */
#endif
#ifndef UP2S_MOTOR_REVERSED
#define UP2S_MOTOR_REVERSED 0
#endif
#ifndef UP2S_TELEMETRY_PERIOD_MS
#define UP2S_TELEMETRY_PERIOD_MS 100
#endif

#endif /* UP2S_BUILD_CONFIG_H */
