"""Vehicle models: the ideal bicycle equals the unicycle; lags and quantization behave as stated."""

from __future__ import annotations

import math

from common.config import VehicleParams
from common.models import PlantParams, PlantState, bicycle_step, quantize, steering_from_omega, unicycle_step


def test_ideal_bicycle_follows_the_unicycle_with_recovered_steering():
    veh = VehicleParams()
    s = PlantState(0.0, 0.0, 0.3, 0.0, 0.0)
    x, y, th = 0.0, 0.0, 0.3
    v, w = 0.4, 1.5
    delta = steering_from_omega(v, w, veh.wheelbase_m, veh.delta_max_rad)
    assert math.isclose(v * math.tan(delta) / veh.wheelbase_m, w, rel_tol=1e-12)
    for _ in range(100):
        s = bicycle_step(s, v, delta, 0.01, veh, PlantParams())
        x, y, th = unicycle_step(x, y, th, v, w, 0.01)
    assert abs(s.x_m - x) < 1e-12 and abs(s.y_m - y) < 1e-12 and abs(s.theta_rad - th) < 1e-12
    # A full circle of radius v / w returns to the start.
    x2, y2, _ = unicycle_step(0.0, 0.0, 0.0, v, w, 2 * math.pi / w)
    assert math.hypot(x2, y2) < 1e-12


def test_speed_lag_reaches_63_percent_after_one_time_constant():
    veh = VehicleParams()
    s = PlantState(0.0, 0.0, 0.0)
    for _ in range(10):
        s = bicycle_step(s, 0.5, 0.0, 0.01, veh, PlantParams(speed_lag_s=0.1))
    assert math.isclose(s.v_mps, 0.5 * (1 - math.exp(-1)), rel_tol=1e-9)


def test_steering_is_clipped_and_quantized():
    veh = VehicleParams(delta_max_rad=0.4)
    s = bicycle_step(PlantState(0, 0, 0), 0.3, 1.0, 0.01, veh, PlantParams())
    assert s.delta_rad == 0.4
    s = bicycle_step(PlantState(0, 0, 0), 0.3, 0.123, 0.01, veh, PlantParams(steer_quantization_rad=0.05))
    assert math.isclose(s.delta_rad, 0.1)
    assert quantize(0.126, 0.05) == 0.15000000000000002 or math.isclose(quantize(0.126, 0.05), 0.15)
    assert steering_from_omega(0.0, 2.0, 0.06, 0.45) == 0.0
