/*
 * up2s_pins.h - Seeed XIAO ESP32-C3 pin map for the up2speed 1:43 car.
 *
 *   XIAO pad  GPIO  use                      why this pin
 *   D1 / A1   3     battery sense (ADC1_CH3) ADC1 (ADC2 is not usable on the C3 with the radio on)
 *   D2        4     TB6612FNG AIN1           plain GPIO, no strapping role
 *   D3        5     TB6612FNG AIN2           plain GPIO
 *   D4        6     TB6612FNG PWMA (LEDC)    plain GPIO
 *   D5        7     TB6612FNG STBY           plain GPIO; 10 k pull-down on the board keeps the
 *                                            driver disabled while the C3 boots / resets
 *   D10       10    steering servo (LEDC)    plain GPIO
 *
 * Avoided on purpose:
 *   GPIO2 (D0), GPIO8 (D8), GPIO9 (D9, BOOT button): strapping pins sampled at reset; a motor
 *     driver or servo input pulling them could stop the C3 from booting (GPIO8 must be high
 *     and GPIO9 selects download mode).
 *   GPIO12-17: SPI flash (not broken out on the XIAO, listed for ports to other boards).
 *   GPIO18/19: native USB D-/D+ (serial console and flashing).
 *   GPIO20/21 (D7/D6): UART0; the ROM prints its boot log on U0TXD, which would glitch a
 *     motor input at every reset.
 * GPIO4-7 double as the pad JTAG pins, which are only active when eFuses select pad JTAG
 * (factory default: USB-JTAG), and GPIO10 only becomes a JTAG-source strap with
 * EFUSE_STRAP_JTAG_SEL burned - neither is the case on stock XIAO modules.
 *
 * Reset behaviour: until setup() runs, every GPIO is an input; STBY's pull-down holds the
 * TB6612FNG in standby (motor off) and the servo receives no pulses (it holds still).
 */
#ifndef UP2S_PINS_H
#define UP2S_PINS_H

#define UP2S_PIN_BATTERY_ADC 3
#define UP2S_PIN_AIN1 4
#define UP2S_PIN_AIN2 5
#define UP2S_PIN_PWMA 6
#define UP2S_PIN_STBY 7
#define UP2S_PIN_SERVO 10

/* Battery divider: 1S LiPo (<= 4.2 V) through 100 k / 100 k -> <= 2.1 V at the ADC (11 dB range). */
#define UP2S_BATTERY_DIVIDER_NUM 2
#define UP2S_BATTERY_DIVIDER_DEN 1

/* PWM: the motor well above hearing at 20 kHz / 10 bit (80 MHz / 20 kHz = 4000 >= 2^10 ticks);
 * the servo at 50 Hz / 14 bit (the C3's widest LEDC timer; 1 tick = 1.22 us). Must match the
 * motor_pwm_bits / servo_pwm_bits / servo_period_us of the core's calibration. */
#define UP2S_MOTOR_PWM_HZ 20000
#define UP2S_SERVO_PWM_HZ 50

#endif /* UP2S_PINS_H */
