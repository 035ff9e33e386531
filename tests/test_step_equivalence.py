"""The compiled controller step gives the commands of the step it replaced (tests/_step_reference.py, with
the check over the car's command hold): in closed loop, every step's input (observation, neighbours, step
time, the controller's memory) is given to both and the results agree to 1e-9 in every mode, model and
solver, and both look at the same boundary window (which the command hold widens)."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

import services.sim.core as sim_core
from common.config import load_scenario
from common.geometry import build_track, place_obstacles
from common.models import car_dynamics
from services.controller import step_kernels as SK
from services.controller.core import ControlResult, Neighbour, Observation, SafetyController
from services.sim.core import simulate, with_random_obstacles
from tests._step_reference import ReferenceController

REL, ABS = 1e-9, 1e-12
SCALARS = (
    "v_mps",
    "omega_radps",
    "delta_rad",
    "v_nom_mps",
    "omega_nom_radps",
    "slack",
    "s_m",
    "lateral_m",
    "backed_off",
    "stopping_distance_m",
)
EXACT = ("status", "steering_active", "iterations")


def _close(a: float, b: float) -> bool:
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return a == b or abs(a - b) <= ABS + REL * max(abs(a), abs(b))


def _differences(new: ControlResult, ref: ControlResult) -> list[str]:
    out = [f"{k}: {getattr(new, k)!r} != {getattr(ref, k)!r}" for k in EXACT if getattr(new, k) != getattr(ref, k)]
    out += [
        f"{k}: {getattr(new, k)!r} != {getattr(ref, k)!r}"
        for k in SCALARS
        if not _close(getattr(new, k), getattr(ref, k))
    ]
    for k in ("h", "kinds", "active", "cbf_margin"):
        a, b = np.asarray(getattr(new, k)), np.asarray(getattr(ref, k))
        if a.shape != b.shape:
            out.append(f"{k}: shape {a.shape} != {b.shape}")
        elif k in ("kinds", "active"):
            if not np.array_equal(a, b):
                out.append(f"{k}: {a} != {b}")
        elif not np.allclose(a, b, rtol=REL, atol=ABS, equal_nan=True):
            out.append(f"{k}: max difference {np.nanmax(np.abs(a - b))}")
    return out


def _watch_window(ref: ReferenceController) -> list[int]:
    """Record the size of the boundary window the reference's step takes (the last one in the list)."""
    seen = [-1]
    window = ref._window

    def recorded(index: int, reach_m: float):  # type: ignore[no-untyped-def]
        left, right = window(index, reach_m)
        seen[0] = left.shape[0]
        return left, right

    ref._window = recorded  # type: ignore[method-assign]
    return seen


def _window_differs(ctrl: SafetyController, ref_window: list[int]) -> list[str]:
    n = int(ctrl._ctx[SK.C_WIN_N])
    return [] if n == ref_window[0] else [f"boundary window: {n} != {ref_window[0]} vertices"]


def _run_both(monkeypatch: pytest.MonkeyPatch, sc, duration_s: float) -> tuple[int, Counter, list[str]]:
    """Closed loop driven by the compiled step; each step is repeated by the reference from the same input
    and memory. Returns (steps compared, what they exercised, differences)."""
    made = sim_core.make_controller
    diffs: list[str] = []
    seen: Counter = Counter()
    n = 0

    def make(scenario, world, car, plans=None) -> SafetyController:  # type: ignore[no-untyped-def]
        ctrl = made(scenario, world, car, plans)
        ref = ReferenceController(
            world.track,
            car,
            scenario.vehicle,
            scenario.controller,
            world.obstacles,
            max_neighbours=len(scenario.cars) - 1,
            dynamics=world.dyn,
        )
        step = ctrl.step
        ref_window = _watch_window(ref)

        def both(obs, neighbours=(), dt_s=0.01):  # type: ignore[no-untyped-def]
            nonlocal n
            hint, delta = ctrl.mem.hint, ctrl.mem.delta
            res = step(obs, neighbours, dt_s)
            ref.mem.hint, ref.mem.delta = hint, delta
            exp = ref.step(obs, neighbours, dt_s)
            d = _differences(res, exp) + _window_differs(ctrl, ref_window)
            if ctrl.mem.hint != ref.mem.hint or not _close(ctrl.mem.delta, ref.mem.delta):
                d.append(f"memory: {ctrl.mem.hint, ctrl.mem.delta} != {ref.mem.hint, ref.mem.delta}")
            if d and len(diffs) < 20:
                diffs.append(f"{car.id} step {n}: " + "; ".join(d))
            n += 1
            seen[exp.status] += 1
            seen["solver"] += exp.iterations > 0
            seen["backed_off"] += exp.backed_off < 1.0
            seen["car_rows"] += int(np.count_nonzero(exp.kinds == 2) > 0)
            seen["active"] += bool(exp.active.any())
            return res

        ctrl.step = both  # type: ignore[method-assign]
        return ctrl

    monkeypatch.setattr(sim_core, "make_controller", make)
    simulate(sc, duration_s=duration_s)
    return n, seen, diffs


CASES = [
    ("lab", [], 0),
    ("four_cars", [], 0),
    ("lab", [], 6),
    ("lab", ["controller.mode=cbf"], 0),
    ("lab", ["controller.mode=lookahead", "controller.follower=stanley"], 0),
    ("lab", ["controller.mode=ihocbf"], 0),
    ("lab", ["controller.model=ideal"], 6),
    ("four_cars", ["controller.mode=cbf", "controller.car_barrier=static"], 0),
    ("four_cars", ["controller.mode=lookahead", "controller.model=ideal"], 0),
    ("four_cars", ["controller.mode=ihocbf"], 0),
    ("follow", ["controller.avoidance=barrier"], 0),
    ("lab", ["controller.solver=osqp", "sim.speed_lag_s=0.3", "controller.alpha_p=20"], 0),
    ("four_cars", ["controller.solver=daqp"], 0),
    ("lab", ["controller.solver=daqp", "controller.mode=ihocbf"], 0),
    ("lab", ["controller.path_following=false", "vehicle.brake_max_mps2=1.5"], 6),
    ("lab", ["vehicle.ideal=true", "controller.avoidance=barrier", "controller.p_slack=10"], 0),
    ("four_cars", ["sim.state_period_s=0.0333", "sim.pose_noise_m=0.002", "sim.cmd_latency_ms=20"], 0),
]


@pytest.mark.parametrize(("scenario", "over", "n_random"), CASES)
def test_compiled_step_reproduces_the_reference(monkeypatch, scenario, over, n_random):
    sc = load_scenario(scenario, over)
    if n_random:
        sc = with_random_obstacles(sc, n_random, 3)
    n, seen, diffs = _run_both(monkeypatch, sc, 5.0)
    assert not diffs, "\n".join(diffs)
    assert n >= 400 and seen["solver"] > 0, seen


def _random_inputs(track, sc, rng: np.random.Generator, n: int):
    """States all over the lane at any speed and steering angle, with other cars nearby ahead, behind and
    abreast: the states a closed loop rarely visits (backed-off commands, the backup)."""
    veh = sc.vehicle
    for _ in range(n):
        s = rng.uniform(0.0, track.length_m)
        x, y, th = track.station(s, rng.uniform(-0.25, 0.25))
        th += rng.normal(0.0, 0.4)
        d_meas = rng.uniform(-veh.delta_max_rad, veh.delta_max_rad) if rng.random() < 0.3 else None
        obs = Observation(x, y, th, rng.uniform(0.0, veh.v_max_mps), d_meas)
        nbs = []
        for _ in range(rng.integers(0, len(sc.cars))):
            xj, yj, thj = track.station(s + rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2))
            vj = rng.uniform(0.0, veh.v_max_mps)
            heading = thj if rng.random() < 0.7 else None  # else from the velocity
            nbs.append(Neighbour(xj, yj, vj * math.cos(thj), vj * math.sin(thj), rng.uniform(-0.3, 0.3), heading))
        yield obs, nbs, rng.uniform(0.004, 0.04), rng.uniform(-veh.delta_max_rad, veh.delta_max_rad)


RANDOM_CASES = [
    ("four_cars", []),
    ("four_cars", ["controller.mode=cbf", "sim.speed_lag_s=0.3"]),
    ("four_cars", ["controller.mode=lookahead", "controller.model=ideal"]),
    ("four_cars", ["controller.mode=ihocbf", "vehicle.brake_max_mps2=1.5"]),
    ("four_cars", ["controller.car_barrier=static", "controller.avoidance=barrier"]),
]


def test_compiled_step_reproduces_the_reference_off_the_beaten_track():
    """Random states near obstacles, edges and other cars, in every mode: the same results, and between them
    these inputs reach the solver, car rows, the back-off towards the backup and infeasible QPs."""
    seen: Counter = Counter()
    diffs: list[str] = []
    rng = np.random.default_rng(7)
    for scenario, over in RANDOM_CASES:
        sc = load_scenario(scenario, over)
        track = build_track(sc.track)
        args = (track, sc.cars[0], sc.vehicle, sc.controller, place_obstacles(track, sc.obstacles))
        kw = dict(max_neighbours=len(sc.cars) - 1, dynamics=car_dynamics(sc.vehicle, sc.sim))
        for k, (obs, nbs, dt, delta) in enumerate(_random_inputs(track, sc, rng, 300)):
            ctrl, ref = SafetyController(*args, **kw), ReferenceController(*args, **kw)
            ref_window = _watch_window(ref)
            ctrl.mem.delta = ref.mem.delta = delta
            res, exp = ctrl.step(obs, nbs, dt), ref.step(obs, nbs, dt)
            d = _differences(res, exp) + _window_differs(ctrl, ref_window)
            if d and len(diffs) < 20:
                diffs.append(f"{scenario} {over} input {k}: " + "; ".join(d))
            seen[exp.status] += 1
            seen["solver"] += exp.iterations > 0
            seen["backed_off"] += exp.backed_off < 1.0
            seen["car_rows"] += int(np.count_nonzero(exp.kinds == 2) > 0)
    assert not diffs, "\n".join(diffs)
    assert min(seen["solver"], seen["car_rows"], seen["infeasible"], seen["solved"]) > 100 and seen["backed_off"] > 0, (
        seen
    )
