"""The dry-run car: the firmware's C core behind the fake bleak backend, read back in SI units.

``DryRunCar`` owns one FakeCar (fake.py) in its own FakeAirspace, advertising as
``up2s-car-<wire_id>`` exactly like a flashed car, so the service finds and drives it through
bleak's real BleakScanner/BleakClient. ``reading()`` turns the core's current pin outputs into
what the car would physically do (convert.py), plus the stop/watchdog flags from its state.
"""

from __future__ import annotations

from dataclasses import dataclass

from common.protocol import CarState
from common.timing import NS_PER_MS, Clock
from services.actuator_ble.convert import ActuatorModel, speed_from_motor, steer_from_servo
from services.actuator_ble.core_ffi import CarConfigC, CoreLibrary, load_core
from services.actuator_ble.fake import FakeAirspace, FakeCar
from services.actuator_ble.link import BleakBackends


@dataclass(frozen=True, slots=True)
class DryRunParams:
    """The simulated car. ``trim_us``: the firmware's servo_trim_us (as in platformio.ini);
    ``neutral_us``: the pulse at which this car's wheels really point straight (None: center +
    trim, a perfectly trimmed car); ``air_delay_ms``: write handed to the stack -> decoded by the
    car (0: on the next event-loop iteration); ``watchdog_timeout_ms``: None = firmware default."""

    wire_id: int
    trim_us: int = 0
    neutral_us: float | None = None
    air_delay_ms: float = 0.0
    watchdog_timeout_ms: int | None = None

    def __post_init__(self) -> None:
        if not 0 <= self.wire_id <= 255:
            raise ValueError(f"wire_id={self.wire_id} must be in [0, 255]")
        if not -400 <= self.trim_us <= 400:
            raise ValueError(f"trim_us={self.trim_us} must be in [-400, 400] us")
        if not 0.0 <= self.air_delay_ms <= 1000.0:
            raise ValueError(f"air_delay_ms={self.air_delay_ms} must be in [0, 1000]")

    @property
    def name(self) -> str:
        return f"up2s-car-{self.wire_id}"

    @property
    def address(self) -> str:
        return f"D2:00:00:00:00:{self.wire_id:02X}"


@dataclass(frozen=True, slots=True)
class Reading:
    """The car's actuators now: speed [m/s], wheel angle [rad], braking, watchdog tripped."""

    v_mps: float
    delta_rad: float
    stop: bool
    watchdog: bool


def model_from_config(cfg: CarConfigC, neutral_us: float | None = None) -> ActuatorModel:
    """The physical model matching a firmware calibration (neutral default: center + trim)."""
    a = cfg.act
    return ActuatorModel(
        speed_full_scale_mm_s=a.speed_full_scale_mm_s,
        motor_min_duty=a.motor_min_duty,
        motor_pwm_bits=a.motor_pwm_bits,
        servo_pwm_bits=a.servo_pwm_bits,
        servo_period_us=a.servo_period_us,
        servo_us_per_rad=a.servo_us_per_rad,
        servo_neutral_us=float(a.servo_center_us + a.servo_trim_us) if neutral_us is None else neutral_us,
    )


class DryRunCar:
    """One in-memory car on the service's clock (car millis() = clock.monotonic_ns() // 1e6)."""

    def __init__(self, params: DryRunParams, clock: Clock, lib: CoreLibrary | None = None) -> None:
        self.params = params
        self.car = FakeCar(
            params.address,
            params.name,
            params.wire_id,
            lib=lib if lib is not None else load_core(),
            clock_ms=lambda: clock.monotonic_ns() // NS_PER_MS,
            clock_ns=clock.now_ns,
            delivery_delay_s=params.air_delay_ms / 1000.0,
            watchdog_timeout_ms=params.watchdog_timeout_ms,
            servo_trim_us=params.trim_us,
        )
        self.model = model_from_config(self.car.core.cfg, params.neutral_us)
        self.airspace = FakeAirspace([self.car])

    def backends(self) -> BleakBackends:
        return BleakBackends(scanner=self.airspace.scanner_backend(), client=self.airspace.client_backend())

    def reading(self) -> Reading:
        out = self.car.outputs()
        state = self.car.status().state
        return Reading(
            v_mps=speed_from_motor(self.model, out.motor_mode, out.motor_duty),
            delta_rad=steer_from_servo(self.model, out.servo_duty),
            stop=state != CarState.DRIVING,
            watchdog=state == CarState.WATCHDOG,
        )
