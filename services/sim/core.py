"""Deterministic closed-loop simulator, in process: the world model and one control agent per car (no I/O).

The world (services.sim.world: plant, firmware, camera) is the one the real-time sim service runs; each car's
controller is the same control agent the controller service runs (services.controller.agent: prediction,
re-solves between slow states), so a scenario behaves here as it does over the bus, only faster and
reproducibly. Collision means a car's *body* (a circle of ``vehicle.body_radius_m`` about its reference
point) touching an obstacle, a track boundary or another car's body. Same scenario and seed give the same
trace, bit for bit.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from itertools import chain
from typing import Any

import msgspec
import numpy as np

from common.config import CarConfig, Scenario, load_scenario, replace
from common.geometry import Circle, Track, random_obstacle_layout
from common.models import PlantState
from services.controller.agent import ControlAgent, StateSample
from services.controller.core import ControlResult, Neighbour, SafetyController
from services.sim.metrics import CarMetrics, MetricParams, thesis_score  # noqa: F401  (re-exported)
from services.sim.world import NS, Command, SimCar, World

STATUS_CODES = {"solved": 0, "infeasible": 1, "solver_failed": 2, "check_failed": 3, "braking": 4, "stale_stop": 5}
TRACE_FIELDS = (
    "t",
    "x",
    "y",
    "theta",
    "v",
    "delta_actual",
    "v_cmd",
    "omega",
    "delta",
    "v_nom",
    "omega_nom",
    "h_min",
    "slack",
    "status",
)
STALE_STATE_MS = 100.0  # own state older than this: stop (as the controller service does)
NEIGHBOUR_STALE_MS = 500.0
CONTROL_PERIOD_MS = 15.0
_tuple_new = tuple.__new__


@dataclass
class CarRun:
    """One simulated car's controller side: its config, controller, agent and trace."""

    cfg: CarConfig
    controller: SafetyController
    agent: ControlAgent
    trace: dict[str, np.ndarray] = field(default_factory=dict)  # (filled at the end of the run)
    last: ControlResult | None = None
    last_ctl: tuple[float, ...] = (math.nan,) * 7 + (-1,)  # the trace's control columns of ``last``
    seq: int = 0


@dataclass(frozen=True)
class SimResult:
    """Output of :func:`simulate`: the summary dict (JSON-ready) and per-car traces."""

    summary: dict[str, Any]
    traces: dict[str, dict[str, np.ndarray]]
    track: Track
    obstacles: list[Circle]
    scenario: Scenario


def planned_lap_s(ctrl: SafetyController) -> float:
    """The time a lap takes at the car's reference speed, capped by its plan's speed profile (s)."""
    v_ref = max(ctrl.car.v_ref_mps, 0.05)
    if ctrl.v_profile is None:
        return ctrl.track.length_m / v_ref
    v = np.clip(ctrl.v_profile, 0.05, v_ref)
    return float(np.sum(ctrl.plan.ds_m / v))


def default_duration_s(scenario: Scenario, track: Track, controllers: list[SafetyController] | None = None) -> float:
    """Long enough for the slowest car to finish its laps with room for slowing down round obstacles and
    behind other cars: 2.5x its planned lap time (at the reference speed, capped by the plan's speed profile)
    + 10 s, at most one hour (a trapped car ends the run early anyway)."""
    if controllers:
        lap = max(planned_lap_s(c) for c in controllers)
    else:
        lap = track.length_m / min(max(c.v_ref_mps, 0.05) for c in scenario.cars)
    return min(2.5 * scenario.sim.laps * lap + 10.0, 3600.0)


def with_random_obstacles(scenario: Scenario, n: int, seed: int) -> Scenario:
    """The scenario with its obstacles replaced by a seeded random layout (see random_obstacle_layout)."""
    layout = random_obstacle_layout(scenario, n, seed)
    return replace(scenario, obstacles=[msgspec.to_builtins(o) for o in layout])


def make_controller(
    scenario: Scenario, world: World, car: CarConfig, plans: dict[tuple[Any, ...], Any] | None = None
) -> SafetyController:
    """The safety controller of ``car`` as the controller service builds it from the scenario (``plans``: a
    memo shared by the controllers of one world, see SafetyController)."""
    return SafetyController(
        world.track,
        car,
        scenario.vehicle,
        scenario.controller,
        world.obstacles,
        max_neighbours=len(scenario.cars) - 1,
        dynamics=world.dyn,
        plans=plans,
    )


def simulate(scenario: Scenario, duration_s: float | None = None, seed: int | None = None) -> SimResult:
    """Run the scenario in process and return summary and traces (see module docstring)."""
    sim = scenario.sim
    world = World(scenario, seed)
    runs: list[CarRun] = []
    lat_ns = world.latency_ns
    plans: dict[tuple[Any, ...], Any] = {}
    for car in scenario.cars:
        ctrl = make_controller(scenario, world, car, plans)
        agent = ControlAgent(ctrl, predict=True, cmd_latency_ns=lat_ns, control_period_ns=int(CONTROL_PERIOD_MS * 1e6))
        runs.append(CarRun(car, ctrl, agent))
    dt_ns = int(round(sim.dt_s * NS))
    T = (
        duration_s
        if duration_s is not None
        else (sim.duration_s or default_duration_s(scenario, world.track, [r.controller for r in runs]))
    )
    n_steps = int(round(T / sim.dt_s))
    delay_ns = int(round(sim.state_delay_ms * 1e6))
    stale_ns = int(max(STALE_STATE_MS, 2 * sim.state_delay_ms) * 1e6)
    nb_stale_ns = int(NEIGHBOUR_STALE_MS * 1e6)
    latest: dict[str, StateSample] = {}  # (in the order the cars' first states arrived: the neighbours' order)
    steps_done = 0
    stop_when_done = sim.stop_when_done
    # Each car's trace: its true state (the PlantState itself) and the last result's columns (one tuple, shared
    # while the result is the same) per step, the steps' times once, turned into arrays at the end.
    states: dict[str, list[tuple[float, ...]]] = {r.cfg.id: [] for r in runs}
    times: list[float] = []
    ctls: dict[str, list[tuple[float, ...]]] = {r.cfg.id: [] for r in runs}
    # Agents with the same neighbour model see the same neighbour for a state at a time: computed once a step,
    # in that model's cache (neighbour by car id).
    nb_caches: dict[Any, dict[str, Neighbour]] = {}
    # What the loop reads of each car, looked up once: (run, id, world car, its metrics, agent, states in flight
    # (arrival time, state), its trace lists, its agent's neighbour cache).
    cars_: list[
        tuple[
            CarRun,
            str,
            SimCar,
            CarMetrics,
            ControlAgent,
            deque[tuple[int, StateSample]],
            list[tuple[float, ...]],
            list[tuple[float, ...]],
            dict[str, Neighbour],
        ]
    ] = [
        (
            r,
            r.cfg.id,
            world.cars[r.cfg.id],
            world.cars[r.cfg.id].metrics,
            r.agent,
            deque(),
            states[r.cfg.id],
            ctls[r.cfg.id],
            nb_caches.setdefault(r.agent.neighbour_model, {}),
        )
        for r in runs
    ]
    caches = list(nb_caches.values())
    fresh = [False] * len(cars_)
    sense, receive = world.sense, world.receive
    for k in range(n_steps):
        t_ns = world.t_ns
        t_s = t_ns / NS
        sampling = world.sample_due()
        for n, c in enumerate(cars_):  # (a car's sample depends on that car alone: one loop)
            q = c[5]
            if sampling:
                smp = sense(c[1])
                if smp is not None:
                    # (Sample and StateSample: the same fields; tuple.__new__ skips the keyword constructor)
                    q.append((t_ns + delay_ns, _tuple_new(StateSample, smp)))
            got = False
            while q and q[0][0] <= t_ns:
                latest[c[1]] = q.popleft()[1]
                got = True
            fresh[n] = got
        for cache in caches:
            cache.clear()
        for n, (r, cid, sim_car, m, a, _, st_list, ctl_list, nb_cache) in enumerate(cars_):
            if not m.collided and cid in latest:
                if (fresh[n] and a.accept(latest[cid])) or a.due(t_ns):
                    seq = r.seq = r.seq + 1
                    own = a.own
                    assert own is not None
                    # (Command's fields in order: v, delta, stop, seq, source, solved, qp_time_us, metrics, tag;
                    # tuple.__new__ skips the named tuple's keyword constructor)
                    if t_ns - own.t_acquired_ns > stale_ns:
                        a.record_stop(t_ns)
                        stop = (0.0, 0.0, True, seq, "controller", False, None, True, None)
                        receive(cid, t_ns, _tuple_new(Command, stop))
                    else:
                        nbs = []
                        for j, st in latest.items():
                            if j != cid and t_ns - st[7] <= nb_stale_ns:  # (st.t_acquired_ns)
                                nb = nb_cache.get(j)
                                if nb is None:
                                    nb = nb_cache[j] = a.neighbour(st, t_ns)
                                nbs.append(nb)
                        res = a.solve(t_ns, [], nbs)
                        a.record(t_ns, res)
                        r.last = res
                        r.last_ctl = _ctl_row(res)
                        if res.status == "solved":  # (not ControlResult.stopped)
                            v, d, solved = res.v_mps, res.delta_rad, True
                        else:
                            v, d, solved = 0.0, 0.0, False
                        cmd = (v, d, not solved, seq, "controller", solved, res.solve_time_us, True, None)
                        receive(cid, t_ns, _tuple_new(Command, cmd))
            st_list.append(sim_car.state)  # (x, y, theta, v, delta: PlantState's fields; the step's t in times)
            ctl_list.append(r.last_ctl)
        times.append(t_s)
        world.advance(t_ns + dt_ns)
        steps_done = k + 1
        if stop_when_done and world.done():
            break
    times.append(world.t_ns / NS)
    t_arr = np.array(times)
    for r in runs:  # the final state (where a car crashed, or the run ended)
        states[r.cfg.id].append(world.cars[r.cfg.id].state)
        ctls[r.cfg.id].append(_NO_CTL)
        # (the rows flattened into one array per car, then its columns: each the array its list would give)
        state_cols = _columns(states[r.cfg.id], len(PlantState._fields))
        ctl = _columns(ctls[r.cfg.id], len(_NO_CTL))
        cols = [t_arr.copy(), *state_cols, *ctl[:-1], ctl[-1].astype(np.int64)]  # (status: integer codes)
        r.trace = dict(zip(TRACE_FIELDS, cols, strict=True))
    cars = {}
    for r in runs:
        wc = world.cars[r.cfg.id]
        car_summary = wc.metrics.summary()
        car_summary.update(
            watchdog_trips=wc.side.watchdog_trips,
            commands_applied=wc.side.commands_applied,
            stop_commands=wc.side.stop_commands,
            backed_off_steps=r.controller.mem.backed_off,
        )
        cars[r.cfg.id] = car_summary
    summary = {
        "schema_version": 1,  # docs/summary.md
        "scenario": scenario.name,
        "cars": cars,
        "collided_any": any(c["collided"] for c in cars.values()),
        "steps": steps_done,
        "sim_time_s": world.t_ns / NS,
        "track_length_m": world.track.length_m,
        "parameters": msgspec.to_builtins(scenario),
    }
    traces = {r.cfg.id: r.trace for r in runs}
    return SimResult(summary, traces, world.track, world.obstacles, scenario)


_NO_CTL = (math.nan,) * 7 + (-1,)  # the trace's control columns before the first result and at the end


def _columns(rows: list[tuple[float, ...]], width: int) -> np.ndarray:
    """The (width, len(rows)) array of equally long rows, each column contiguous."""
    flat = np.fromiter(chain.from_iterable(rows), dtype=np.float64, count=width * len(rows))
    return flat.reshape(-1, width).T.copy()


def _ctl_row(res: ControlResult) -> tuple[float, ...]:
    """The trace's control columns of a result: v_cmd, omega, delta, v_nom, omega_nom, h_min, slack, status."""
    return (
        res.v_mps,
        res.omega_radps,
        res.delta_rad,
        res.v_nom_mps,
        res.omega_nom_radps,
        res.h_min,
        res.slack,
        STATUS_CODES.get(res.status, 9),
    )


def evaluate(
    scenario: str,
    params: dict[str, float],
    layout_seed: int,
    duration_s: float | None = None,
    overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """One tuner sample: the scenario with controller ``params`` on obstacle layout ``layout_seed``.

    Layout 0 is the scenario's own obstacles; any other seed is a random layout with as many obstacles
    (see :func:`with_random_obstacles`). Feasible means every car completed its laps with no collision
    and no failed QP; the score is the thesis' S averaged over cars. Returns
    {feasible, score, metrics}.
    """
    sets = [f"{k}={v}" for k, v in (overrides or {}).items()]
    sc = load_scenario(scenario, sets)
    if layout_seed != 0:
        sc = with_random_obstacles(sc, max(len(sc.obstacles), 1), layout_seed)
    sc = replace(sc, controller=dict(params))
    res = simulate(sc, duration_s=duration_s)
    cars = list(res.summary["cars"].values())
    feasible = all(c["completed"] and not c["collided"] and c["qp_infeasible_steps"] == 0 for c in cars)
    metrics = {
        "progress": float(np.mean([c["progress"] for c in cars])),
        "collided": float(any(c["collided"] for c in cars)),
        "trapped": float(any(c["trapped"] for c in cars)),
        "mean_abs_cte_m": float(np.mean([c["mean_abs_cte_m"] for c in cars])),
        "mean_speed_mps": float(np.mean([c["mean_speed_mps"] for c in cars])),
        "min_clearance_obstacles_m": float(min((c["min_clearance_obstacles_m"] or 1.0) for c in cars)),
    }
    return {"feasible": feasible, "score": float(np.mean([c["score"] for c in cars])), "metrics": metrics}
