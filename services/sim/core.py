"""Deterministic closed-loop simulator core: N cars, fixed step, one safety controller per car (no I/O).

The plant is the kinematic bicycle of :mod:`common.models`; each controller sees its own car's (optionally
noisy) pose and the other cars' positions and velocities. Collision means a car's *body* (a circle of
``vehicle.body_radius_m`` about its reference point) touching an obstacle, a track boundary or another
car's body — not the lookahead point. Same scenario and seed give the same trace, bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np

from common.config import CarConfig, Scenario, replace
from common.geometry import Circle, Track, build_track, place_obstacles, random_obstacle_layout
from common.models import PlantParams, PlantState, bicycle_step
from services.controller.core import ControlResult, Neighbour, Observation, SafetyController

STATUS_CODES = {"solved": 0, "infeasible": 1, "solver_failed": 2, "check_failed": 3, "collided": 4, "done": 5}
TRACE_FIELDS = ("t", "x", "y", "theta", "v", "omega", "delta", "v_nom", "omega_nom", "h_min", "slack", "status")


@dataclass
class CarRun:
    """Running state and metrics of one simulated car."""

    cfg: CarConfig
    controller: SafetyController
    state: PlantState
    hint: int | None = None
    progress_m: float = 0.0
    s_prev: float = 0.0
    collided: bool = False
    collided_with: str = ""
    completed: bool = False
    lap_time_s: float | None = None
    trapped: bool = False
    min_clear_obs: float = math.inf
    min_clear_bnd: float = math.inf
    min_clear_car: float = math.inf
    sum_abs_cte: float = 0.0
    sum_speed: float = 0.0
    n_samples: int = 0
    delta_v_abs: float = 0.0
    v_cmd_prev: float | None = None
    infeasible_steps: int = 0
    qp_times_us: list[float] = field(default_factory=list)
    progress_hist: list[float] = field(default_factory=list)
    trace: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in TRACE_FIELDS})
    last: ControlResult | None = None

    @property
    def done(self) -> bool:
        """Nothing more to learn from this car: crashed, finished its laps, or stuck."""
        return self.collided or self.completed or self.trapped


@dataclass(frozen=True)
class SimResult:
    """Output of :func:`simulate`: the summary dict (JSON-ready) and per-car traces."""

    summary: dict[str, Any]
    traces: dict[str, dict[str, np.ndarray]]
    track: Track
    obstacles: list[Circle]
    scenario: Scenario


def default_duration_s(scenario: Scenario, track: Track) -> float:
    """Long enough for the slowest car to finish its laps with room for avoidance: 1.6x nominal + 5 s."""
    v = min(max(c.v_ref_mps, 0.05) for c in scenario.cars)
    return min(1.6 * scenario.sim.laps * track.length_m / v + 5.0, 600.0)


def with_random_obstacles(scenario: Scenario, n: int, seed: int) -> Scenario:
    """The scenario with its obstacles replaced by a seeded random layout (see random_obstacle_layout)."""
    layout = random_obstacle_layout(scenario, n, seed)
    return replace(scenario, obstacles=[msgspec.to_builtins(o) for o in layout])


def thesis_score(progress: float, completed: bool, delta_v_abs: float, m_safety: float, mean_abs_cte: float,
                 collided: bool) -> float:
    """S = 70 r_prog + 100 I_completed - 3 dv_abs - 100 max(0, -m_safety)^2 - 200 |e_cte| - 80 I_collided
    (thesis sec. 5.2)."""
    return (
        70.0 * progress
        + 100.0 * float(completed)
        - 3.0 * delta_v_abs
        - 100.0 * max(0.0, -m_safety) ** 2
        - 200.0 * mean_abs_cte
        - 80.0 * float(collided)
    )


def simulate(scenario: Scenario, duration_s: float | None = None, seed: int | None = None) -> SimResult:
    """Run the scenario in process and return summary and traces."""
    track = build_track(scenario.track)
    obstacles = place_obstacles(track, scenario.obstacles)
    sim = scenario.sim
    veh = scenario.vehicle
    rng = np.random.default_rng(sim.seed if seed is None else seed)
    dt = sim.dt_s
    T = duration_s if duration_s is not None else (sim.duration_s or default_duration_s(scenario, track))
    n_steps = int(round(T / dt))
    plant = PlantParams(sim.speed_lag_s, sim.steer_lag_s, sim.steer_quantization_rad)
    n_cars = len(scenario.cars)
    runs: list[CarRun] = []
    for car in scenario.cars:
        x, y, th = track.station(car.start_s_frac * track.length_m, car.start_offset_m)
        ctrl = SafetyController(track, car, veh, scenario.controller, obstacles, max_neighbours=n_cars - 1)
        run = CarRun(cfg=car, controller=ctrl, state=PlantState(x, y, th, 0.0, 0.0))
        pr = track.project(x, y)
        run.hint, run.s_prev = pr.index, pr.s_m
        runs.append(run)
    obs_xy = np.array([[o.x_m, o.y_m] for o in obstacles]).reshape(-1, 2)
    obs_r = np.array([o.radius_m for o in obstacles])
    body = veh.body_radius_m
    half = track.lane_width_m / 2
    goal_m = sim.laps * track.length_m
    window_steps = max(1, int(round(sim.trapped_window_s / dt)))
    steps_done = 0

    for k in range(n_steps):
        t = k * dt
        # Controllers all see the same snapshot of the world (synchronous update).
        snapshot = [(r.state.x_m, r.state.y_m, r.state.theta_rad, r.state.v_mps) for r in runs]
        commands: list[tuple[float, float]] = []
        for i, r in enumerate(runs):
            if r.collided:  # a crashed car stays where it is; everyone else keeps driving
                commands.append((0.0, 0.0))
                continue
            x, y, th, v = snapshot[i]
            if sim.pose_noise_m > 0 or sim.heading_noise_rad > 0:
                x += float(rng.normal(0.0, sim.pose_noise_m)) if sim.pose_noise_m > 0 else 0.0
                y += float(rng.normal(0.0, sim.pose_noise_m)) if sim.pose_noise_m > 0 else 0.0
                th += float(rng.normal(0.0, sim.heading_noise_rad)) if sim.heading_noise_rad > 0 else 0.0
            nbs = [
                Neighbour(sx, sy, sv * math.cos(sth), sv * math.sin(sth))
                for j, (sx, sy, sth, sv) in enumerate(snapshot)
                if j != i
            ]
            res = r.controller.step(Observation(x, y, th, v), nbs, dt)
            r.last = res
            r.qp_times_us.append(res.solve_time_us)
            if res.status != "solved":
                r.infeasible_steps += 1
            if r.v_cmd_prev is not None:
                r.delta_v_abs += abs(res.v_mps - r.v_cmd_prev)
            r.v_cmd_prev = res.v_mps
            commands.append((res.v_mps, res.delta_rad))
            tr = r.trace
            tr["t"].append(t)
            tr["x"].append(snapshot[i][0])
            tr["y"].append(snapshot[i][1])
            tr["theta"].append(snapshot[i][2])
            tr["v"].append(snapshot[i][3])
            tr["omega"].append(res.omega_radps)
            tr["delta"].append(res.delta_rad)
            tr["v_nom"].append(res.v_nom_mps)
            tr["omega_nom"].append(res.omega_nom_radps)
            tr["h_min"].append(res.h_min)
            tr["slack"].append(res.slack)
            tr["status"].append(STATUS_CODES[res.status])
        # Plant update.
        for r, (vc, dc) in zip(runs, commands, strict=True):
            if r.collided:
                r.state = PlantState(r.state.x_m, r.state.y_m, r.state.theta_rad, 0.0, r.state.delta_rad)
                continue
            r.state = bicycle_step(r.state, vc, dc, dt, veh, plant)
        steps_done = k + 1
        t_next = (k + 1) * dt
        # Metrics and collisions on the new states (body circles).
        for i, r in enumerate(runs):
            if r.collided:
                continue
            st = r.state
            pr = track.project_local(st.x_m, st.y_m, r.hint) if r.hint is not None else track.project(st.x_m, st.y_m)
            r.hint = pr.index
            ds = (pr.s_m - r.s_prev + track.length_m / 2) % track.length_m - track.length_m / 2
            r.progress_m += ds
            r.s_prev = pr.s_m
            r.progress_hist.append(r.progress_m)
            clear_b = half - abs(pr.lateral_m) - body
            r.min_clear_bnd = min(r.min_clear_bnd, clear_b)
            if obs_r.size:
                d = np.hypot(obs_xy[:, 0] - st.x_m, obs_xy[:, 1] - st.y_m) - obs_r - body
                j = int(np.argmin(d))
                clear_o = float(d[j])
                r.min_clear_obs = min(r.min_clear_obs, clear_o)
                if clear_o < 0 and not r.collided:
                    r.collided, r.collided_with = True, f"obstacle {j}"
            for j2, other in enumerate(runs):
                if j2 == i:
                    continue
                dc2 = math.hypot(other.state.x_m - st.x_m, other.state.y_m - st.y_m) - 2 * body
                r.min_clear_car = min(r.min_clear_car, dc2)
                if dc2 < 0 and not r.collided:
                    r.collided, r.collided_with = True, f"car {other.cfg.id}"
            if clear_b < 0 and not r.collided:
                r.collided, r.collided_with = True, "boundary"
            r.sum_abs_cte += abs(pr.lateral_m - r.cfg.path_offset_m)
            r.sum_speed += st.v_mps
            r.n_samples += 1
            if not r.completed and r.progress_m >= goal_m:
                r.completed, r.lap_time_s = True, t_next
            if len(r.progress_hist) > window_steps and not r.completed:
                if r.progress_m - r.progress_hist[-window_steps - 1] < sim.trapped_progress_m:
                    r.trapped = True
        if sim.stop_when_done and all(r.done for r in runs):
            break

    cars: dict[str, Any] = {}
    for r in runs:
        n = max(r.n_samples, 1)
        progress = min(max(r.progress_m / goal_m, 0.0), 1.0)
        mean_cte = r.sum_abs_cte / n
        m_safety = min(r.min_clear_obs, r.min_clear_bnd)
        qt = np.array(r.qp_times_us) if r.qp_times_us else np.array([math.nan])
        cars[r.cfg.id] = {
            "collided": r.collided,
            "collided_with": r.collided_with,
            "completed": r.completed,
            "trapped": r.trapped,
            "progress": progress,
            "lap_time_s": r.lap_time_s,
            "min_clearance_obstacles_m": _finite(r.min_clear_obs),
            "min_clearance_boundaries_m": _finite(r.min_clear_bnd),
            "min_clearance_cars_m": _finite(r.min_clear_car),
            "mean_abs_cte_m": mean_cte,
            "mean_speed_mps": r.sum_speed / n,
            "delta_v_abs": r.delta_v_abs,
            "score": thesis_score(progress, r.completed, r.delta_v_abs, m_safety if math.isfinite(m_safety) else 0.0,
                                  mean_cte, r.collided),
            "qp_infeasible_steps": r.infeasible_steps,
            "qp_time_median_us": float(np.median(qt)),
            "qp_time_p99_us": float(np.percentile(qt, 99)),
        }
    summary = {
        "scenario": scenario.name,
        "cars": cars,
        "collided_any": any(c["collided"] for c in cars.values()),
        "steps": steps_done,
        "sim_time_s": steps_done * dt,
        "track_length_m": track.length_m,
        "parameters": msgspec.to_builtins(scenario),
    }
    traces = {r.cfg.id: {k: np.asarray(v) for k, v in r.trace.items()} for r in runs}
    return SimResult(summary, traces, track, obstacles, scenario)


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None
