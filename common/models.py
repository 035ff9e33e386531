"""Vehicle models (pure functions; metres, seconds, radians).

Controller model: the control-affine unicycle x' = v cos(theta), y' = v sin(theta), theta' = omega, with
input u = (v, omega). Steering is recovered as delta = atan(L * omega / v) (thesis sec. 4).

Simulator plant: a kinematic bicycle driven by (v, delta), theta' = v tan(delta) / L, with optional
first-order speed and steering lags and steering quantization, so the plant is deliberately not the
controller's model once any non-ideality is switched on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from common.config import VehicleParams


def steering_from_omega(v_mps: float, omega_radps: float, wheelbase_m: float, delta_max_rad: float) -> float:
    """delta = atan(L * omega / v), clipped to the steering limit; 0 when the car is (nearly) stopped."""
    if abs(v_mps) < 1e-6:
        return 0.0
    d = math.atan(wheelbase_m * omega_radps / v_mps)
    return min(max(d, -delta_max_rad), delta_max_rad)


def steering_slope(vehicle: VehicleParams) -> float:
    """k = tan(delta_max) / L: the steering limit as the linear rows |omega| <= k * v."""
    return math.tan(vehicle.delta_max_rad) / vehicle.wheelbase_m


@dataclass(frozen=True)
class PlantState:
    """Bicycle state: pose plus the actual (lagged) speed and steering angle."""

    x_m: float
    y_m: float
    theta_rad: float
    v_mps: float = 0.0
    delta_rad: float = 0.0


@dataclass(frozen=True)
class PlantParams:
    """Non-idealities of the simulated car; zeros mean ideal."""

    speed_lag_s: float = 0.0
    steer_lag_s: float = 0.0
    steer_quantization_rad: float = 0.0


def quantize(value: float, step: float) -> float:
    """Round to the nearest multiple of ``step`` (no-op for step 0): servo position quantization."""
    return value if step <= 0 else step * round(value / step)


def _lag(current: float, target: float, tau_s: float, dt_s: float) -> float:
    """Exact discretisation of a first-order lag x' = (target - x) / tau over dt (tau 0 = no lag)."""
    if tau_s <= 0:
        return target
    return target + (current - target) * math.exp(-dt_s / tau_s)


def bicycle_step(
    state: PlantState,
    v_cmd_mps: float,
    delta_cmd_rad: float,
    dt_s: float,
    vehicle: VehicleParams,
    plant: PlantParams,
) -> PlantState:
    """Advance the kinematic bicycle by ``dt_s`` holding the commands (zero-order hold).

    Commands are clipped to the vehicle's limits, the steering command quantized, then passed through the
    lags; the pose is integrated exactly along the resulting arc (constant v and delta over the step).
    """
    v_cmd = min(max(v_cmd_mps, vehicle.v_min_mps), vehicle.v_max_mps)
    d_cmd = quantize(
        min(max(delta_cmd_rad, -vehicle.delta_max_rad), vehicle.delta_max_rad), plant.steer_quantization_rad
    )
    v = _lag(state.v_mps, v_cmd, plant.speed_lag_s, dt_s)
    d = _lag(state.delta_rad, d_cmd, plant.steer_lag_s, dt_s)
    w = v * math.tan(d) / vehicle.wheelbase_m
    x, y, th = unicycle_step(state.x_m, state.y_m, state.theta_rad, v, w, dt_s)
    return replace(state, x_m=x, y_m=y, theta_rad=th, v_mps=v, delta_rad=d)


def unicycle_step(x: float, y: float, theta: float, v: float, omega: float, dt: float) -> tuple[float, float, float]:
    """Exact unicycle integration for constant (v, omega) over dt: a circular arc, written as the chord
    v dt sinc(omega dt / 2) along the mean heading theta + omega dt / 2 (no cancellation as omega -> 0)."""
    half = omega * dt / 2
    sinc = math.sin(half) / half if abs(half) > 1e-12 else 1.0
    chord = v * dt * sinc
    mid = theta + half
    return x + chord * math.cos(mid), y + chord * math.sin(mid), theta + omega * dt
