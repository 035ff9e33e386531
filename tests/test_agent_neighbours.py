"""The agent leaves out of the step the cars the step's car rows would drop anyway
(SafetyController.beyond_car_rows): the command, its status and every barrier row are exactly those of the
step given every car, on random states with cars placed round the edge of the rows' reach (stopping
distances from 0 to 1.5 m/s and beyond the car's limit, predicted forward by the command latency and by
states of different ages), and cars are really left out."""

from __future__ import annotations

import math

import numpy as np

from common.config import load_scenario
from common.geometry import build_track
from common.models import car_dynamics, stopping_distance
from services.controller.agent import ControlAgent, StateSample
from services.controller.core import SafetyController

LAT_NS = 20_000_000


def test_leaving_out_the_cars_beyond_reach_changes_no_command_and_no_row() -> None:
    sc = load_scenario("four_cars")
    track = build_track(sc.track)
    dyn = car_dynamics(sc.vehicle, sc.sim)
    plans: dict = {}

    def agent() -> ControlAgent:
        ctrl = SafetyController(track, sc.cars[0], sc.vehicle, sc.controller, [], max_neighbours=6,
                                dynamics=dyn, plans=plans)  # fmt: skip
        return ControlAgent(ctrl, predict=True, cmd_latency_ns=LAT_NS)

    rng = np.random.default_rng(11)
    filtered, full = agent(), agent()
    reach_extra = filtered.ctrl._car_reach_m  # (r_car + sensing + l_m + 0.05)
    left_out = kept_near_edge = 0
    now = 10**12
    for trial in range(400):
        s = float(rng.uniform(0.0, track.length_m))
        x, y, th = track.station(s, float(rng.uniform(-0.05, 0.05)))
        v = float(rng.uniform(0.0, 0.6))
        own = StateSample("car1", trial + 1, x, y, th, v, 0.0, now - int(rng.integers(0, 30_000_000)))
        others = []
        for j in range(int(rng.integers(1, 7))):
            vj = float(rng.choice([rng.uniform(-0.2, 0.8), rng.uniform(0.8, 1.5)]))
            reach = stopping_distance(v, dyn) + stopping_distance(abs(vj), dyn) + reach_extra
            d = reach + float(rng.uniform(-0.15, 0.25))  # round the edge of the rows' reach
            a = float(rng.uniform(-math.pi, math.pi))
            t_acq = now - int(rng.integers(0, 60_000_000))
            others.append(StateSample(f"o{j}", trial + 1, x + d * math.cos(a), y + d * math.sin(a),
                                      float(rng.uniform(-math.pi, math.pi)), vj, float(rng.uniform(-2, 2)),
                                      t_acq))  # fmt: skip
        delta = float(rng.uniform(-0.3, 0.3))
        results = []
        for ag, nbs in ((filtered, None), (full, [full.neighbour(o, now) for o in others])):
            ag.ctrl.mem.delta, ag.ctrl.mem.hint = delta, None
            ag.accept(own, replace=True)
            results.append(ag.solve(now, others, nbs))
        a_, b_ = results
        assert (a_.status, a_.v_mps, a_.delta_rad, a_.omega_radps) == (
            b_.status,
            b_.v_mps,
            b_.delta_rad,
            b_.omega_radps,
        )
        for field in ("h", "kinds", "active", "cbf_margin"):
            assert np.array_equal(getattr(a_, field), getattr(b_, field), equal_nan=field != "kinds"), field
        obs = filtered.last_prediction[1] if filtered.last_prediction else None
        assert obs is not None
        n_kept = len(filtered._neighbours_in_reach(obs, others, now))
        left_out += len(others) - n_kept
        kept_near_edge += sum(
            1
            for o in others
            if math.hypot(o.x_m - obs.x_m, o.y_m - obs.y_m)
            < stopping_distance(obs.v_mps, dyn) + stopping_distance(abs(o.v_mps), dyn) + reach_extra
        )
        now += 10_000_000
    assert left_out > 300  # the filter does leave cars out
    assert kept_near_edge > 300  # and cars within reach were kept and compared


def test_a_car_whose_state_has_a_nan_is_kept_for_the_step_to_judge() -> None:
    sc = load_scenario("lab")
    track = build_track(sc.track)
    ctrl = SafetyController(track, sc.cars[0], sc.vehicle, sc.controller, [], max_neighbours=3,
                            dynamics=car_dynamics(sc.vehicle, sc.sim))  # fmt: skip
    ag = ControlAgent(ctrl, predict=True, cmd_latency_ns=LAT_NS)
    x, y, th = track.station(0.5)
    ag.accept(StateSample("car1", 1, x, y, th, 0.3, 0.0, 10**12))
    obs = ag.predicted_own(10**12)
    far = StateSample("o1", 1, x + 30.0, y, th, 0.3, 0.0, 10**12)
    nan_speed = far._replace(car_id="o2", v_mps=math.nan)
    nan_place = far._replace(car_id="o3", x_m=math.nan)
    kept = ag._neighbours_in_reach(obs, [far, nan_speed, nan_place], 10**12)
    assert len(kept) == 2 and all(not math.isfinite(nb.vx_mps) or not math.isfinite(nb.x_m) for nb in kept)
