"""Pure conversions of the BLE bridge: CarCommand (SI) -> wire setpoint, firmware outputs -> SI.

No bleak, ctypes or bus imports. The firmware mapping inverted here is up2s_actuation_drive
(firmware/core/up2s_actuation.c, PROTOCOL.md "Actuation"):

* motor: ``duty = min(max_duty, min_duty + round((max_duty - min_duty) * |v| / full_scale))`` with
  ``max_duty = 2**motor_pwm_bits - 1``; inverted as ``|v| = (duty - min_duty) * full_scale /
  (max_duty - min_duty)`` (so the result carries the duty quantization, ~2.3 mm/s with the
  defaults, and saturates where the duty does), sign from the motor mode, 0 while braking;
* servo: ``duty = round(pulse_us * 2**servo_pwm_bits / period_us)``; the pulse the duty really
  produces is ``duty * period_us / 2**servo_pwm_bits`` and the wheel angle is
  ``(pulse - neutral_us) / us_per_rad`` [rad], where ``neutral_us`` is the pulse at which the
  wheels point straight ahead (= center + trim on a perfectly trimmed car).
"""

from __future__ import annotations

from dataclasses import dataclass

from common.protocol import SPEED_MAX_ABS_MM_S, STEER_MAX_ABS_MRAD

MOTOR_BRAKE, MOTOR_FORWARD, MOTOR_REVERSE = 0, 1, 2  # up2s_motor_mode


@dataclass(frozen=True, slots=True)
class WireSetpoint:
    """A command in wire units. ``clamped``: a field was outside the wire range and was clamped."""

    speed_mm_s: int
    steer_mrad: int
    stop: bool
    clamped: bool = False


def _clamp(value: int, limit: int) -> tuple[int, bool]:
    if value > limit:
        return limit, True
    if value < -limit:
        return -limit, True
    return value, False


def command_to_wire(v_mps: float, delta_rad: float, stop: bool) -> WireSetpoint:
    """Quantize a command to the wire: nearest mm/s and mrad (as DriveCommand.from_si), clamped to
    the wire range (|speed| <= 5000 mm/s, |steer| <= 1000 mrad). ``stop`` -> (0, 0, stop).

    Inputs must be finite (CarCommand decoding guarantees it); the car then clamps to its own
    physical limits (speed_limit_mm_s, steer_limit_mrad, servo pulse limits).
    """
    if stop:
        return WireSetpoint(0, 0, True)
    speed, c1 = _clamp(int(round(v_mps * 1000.0)), SPEED_MAX_ABS_MM_S)
    steer, c2 = _clamp(int(round(delta_rad * 1000.0)), STEER_MAX_ABS_MRAD)
    return WireSetpoint(speed, steer, False, c1 or c2)


@dataclass(frozen=True, slots=True)
class ActuatorModel:
    """What the car's hardware does with the firmware's outputs (for inverting them).

    Motor fields are the firmware calibration; ``servo_neutral_us`` is the physical straight-ahead
    pulse [us] (the firmware's servo_center_us + servo_trim_us if the trim is right).
    """

    speed_full_scale_mm_s: int
    motor_min_duty: int
    motor_pwm_bits: int
    servo_pwm_bits: int
    servo_period_us: int
    servo_us_per_rad: int
    servo_neutral_us: float

    def __post_init__(self) -> None:
        if self.speed_full_scale_mm_s <= 0 or self.servo_period_us <= 0 or self.servo_us_per_rad == 0:
            raise ValueError(f"ActuatorModel: full scale, servo period and us/rad must be non-zero: {self}")
        if not 1 <= self.motor_pwm_bits <= 14 or not 1 <= self.servo_pwm_bits <= 14:
            raise ValueError(f"ActuatorModel: PWM bits must be 1..14: {self}")
        if not 0 <= self.motor_min_duty < (1 << self.motor_pwm_bits) - 1:
            raise ValueError(f"ActuatorModel: motor_min_duty must be below the max duty: {self}")


def speed_from_motor(model: ActuatorModel, motor_mode: int, motor_duty: int) -> float:
    """Wheel speed [m/s] the motor duty produces (+ forward), 0.0 while braking."""
    if motor_mode == MOTOR_BRAKE or motor_duty <= 0:
        return 0.0
    max_duty = (1 << model.motor_pwm_bits) - 1
    span = max_duty - model.motor_min_duty
    mag_mm_s = max(0, motor_duty - model.motor_min_duty) * model.speed_full_scale_mm_s / span
    return (mag_mm_s if motor_mode == MOTOR_FORWARD else -mag_mm_s) / 1000.0


def steer_from_servo(model: ActuatorModel, servo_duty: int) -> float:
    """Front-wheel angle [rad] (+ left) the quantized servo duty produces."""
    pulse_us = servo_duty * model.servo_period_us / (1 << model.servo_pwm_bits)
    return (pulse_us - model.servo_neutral_us) / model.servo_us_per_rad
