"""Real-time simulator service logic over any :class:`common.bus.Bus`.

At every step of ``sim.dt_s`` (wall-clock schedule) the node applies each car's newest command,
integrates the bicycle plant, updates the metrics and publishes each car's state. It serves the scenario
on ``up2speed/world/scenario`` so a controller needs only its car id. Sim-to-real effects (``[sim]`` in
the scenario): pose noise, state delay, heading from consecutive positions (the thesis' camera), dropped
states, command latency, steering quantization, speed and steering lags. A car-side watchdog emulates the
firmware: no valid command for ``watchdog_timeout_ms`` -> that car brakes to a stop.

The actuator side of the latency chain is here: each applied command completes a :class:`TimingRecord`,
published on ``up2speed/car/<id>/timing`` and kept in a :class:`LatencyTable`.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np

from common import keys
from common.bus import Bus, Subscription
from common.config import Scenario, to_json
from common.geometry import build_track, place_obstacles
from common.latency import LatencyTable
from common.messages import (
    ActuatorOutput,
    CarCommand,
    CarState,
    Decoder,
    ScenarioAnnouncement,
    TimingRecord,
    encode,
)
from common.models import PlantParams, PlantState, bicycle_step
from common.timing import Clock, WallClock
from services.sim.metrics import CarMetrics, MetricParams

log = logging.getLogger("services.sim")


@dataclass
class _Car:
    id: str
    state: PlantState
    metrics: CarMetrics
    mailbox: tuple[CarCommand, int] | None = None  # newest command and its receive time (ns)
    pending: deque[tuple[int, CarCommand, int]] = field(default_factory=deque)  # (apply at, cmd, t_recv)
    v_cmd: float = 0.0
    delta_cmd: float = 0.0
    last_valid_ns: int | None = None
    last_cmd_seq: int = -1
    watchdog_trips: int = 0
    watchdog_active: bool = True  # until the first command arrives the car is held
    seq: int = 0
    outbox: deque[tuple[int, CarState]] = field(default_factory=deque)  # (publish at, state)
    prev_meas: tuple[float, float] | None = None
    heading_est: float | None = None
    commands_applied: int = 0
    stop_commands: int = 0
    viz_last: tuple[CarCommand, TimingRecord] | None = None
    watchdog_trips_actuator: int = 0


class SimNode:
    """All simulated cars of a scenario, attached to a bus. Drive it with :meth:`step` (tests, with a
    ManualClock) or :meth:`run` (real time)."""

    def __init__(
        self,
        bus: Bus,
        scenario: Scenario,
        clock: Clock | None = None,
        viz: Any = None,
        viz_hz: float = 20.0,
        states: str = "sim",
        actuation: str = "direct",
    ) -> None:
        """``states``: "sim" publishes each car's (effect-laden) state on car/<id>/state; "truth" publishes
        the true pose on car/<id>/truth for a synthetic camera (the perception service then publishes
        the states). ``actuation``: "direct" applies CarCommands; "actuator" applies the ActuatorOutputs
        of the BLE bridge's dry run (car/<id>/actuation) and takes the timing records it publishes."""
        if states not in ("sim", "truth") or actuation not in ("direct", "actuator"):
            raise ValueError(f"states={states!r} (sim|truth), actuation={actuation!r} (direct|actuator)")
        self.states_mode = states
        self.actuation = actuation
        self.bus = bus
        self.scenario = scenario
        self.clock: Clock = clock or WallClock()
        self.viz = viz
        self.viz_hz = viz_hz
        self._next_viz_t = 0.0
        sim = scenario.sim
        self.track = build_track(scenario.track)
        self.obstacles = place_obstacles(self.track, scenario.obstacles)
        self.plant = PlantParams(sim.speed_lag_s, sim.steer_lag_s, sim.steer_quantization_rad)
        self.rng = np.random.default_rng(sim.seed)
        self.dt_s = sim.dt_s
        self.state_period_s = sim.state_period_s or sim.dt_s
        self.latency = LatencyTable()
        self._lock = threading.Lock()
        self._dec = Decoder(CarCommand, name="sim commands", logger=log)
        self._out_dec = Decoder(ActuatorOutput, name="sim actuator outputs", logger=log)
        self._timing_dec = Decoder(TimingRecord, name="sim timing", logger=log)
        self._scenario_payload = to_json(scenario)
        self.t_s = 0.0
        self.steps = 0
        self.late_steps = 0
        self._next_state_t = 0.0
        self._last_announce_ns = 0
        self.mismatched_ids = 0
        self.replayed = 0
        mp = dict(
            body_radius_m=scenario.vehicle.body_radius_m,
            goal_m=sim.laps * self.track.length_m,
            trapped_window_s=sim.trapped_window_s,
            trapped_progress_m=sim.trapped_progress_m,
        )
        self.cars: dict[str, _Car] = {}
        for c in scenario.cars:
            x, y, th = self.track.station(c.start_s_frac * self.track.length_m, c.start_offset_m)
            m = CarMetrics(c.id, self.track, self.obstacles, MetricParams(path_offset_m=c.path_offset_m, **mp))
            m.observe(0.0, x, y, 0.0, [])
            self.cars[c.id] = _Car(c.id, PlantState(x, y, th), m)
        self._subs: list[Subscription] = []
        # Plant time (ns since start) runs with the steps; _offset_ns maps it to wall-clock time. It is
        # set when the run starts (first step) so that waiting for controllers does not count.
        self._t_plant_ns = 0
        self._offset_ns: int | None = None

    # --------------------------------------------------------------------------------------- lifecycle
    def start(self) -> None:
        self._subs.append(self.bus.subscribe(keys.all_car_cmds(), self._on_cmd))
        if self.actuation == "actuator":
            self._subs.append(self.bus.subscribe(keys.all_car_actuations(), self._on_output))
            self._subs.append(self.bus.subscribe(keys.all_car_timings(), self._on_timing))
        self.announce()
        if self.viz is not None:
            self.viz.log_world(
                self.track.left,
                self.track.right,
                self.track.xy,
                [(o.x_m, o.y_m, o.radius_m) for o in self.obstacles],
                self.scenario.vehicle.body_radius_m + self.scenario.controller.margin_m,
            )

    def close(self) -> None:
        for s in self._subs:
            s.close()
        self._subs.clear()

    @property
    def dropped(self) -> int:
        return (
            self._dec.dropped_total + self._out_dec.dropped_total + self._timing_dec.dropped_total + self.mismatched_ids
        )

    def announce(self) -> None:
        now = self.clock.now_ns()
        self._last_announce_ns = now
        msg = ScenarioAnnouncement(scenario_json=self._scenario_payload, t_published_ns=now)
        self.bus.publish(keys.world_scenario(), encode(msg))

    # ------------------------------------------------------------------------------------------ inputs
    def _on_cmd(self, key: str, payload: bytes) -> None:
        cmd = self._dec.decode(payload)
        if cmd is None:
            return
        t_recv = self.clock.now_ns()
        try:
            key_id = keys.parse_car_id(key)
        except ValueError:
            key_id = None
        car = self.cars.get(cmd.car_id)
        if car is None or key_id != cmd.car_id:
            with self._lock:
                self.mismatched_ids += 1
            return
        if self.actuation == "actuator":
            # The actuator applies commands; here they only feed the metrics (|dv|, QP failures, times).
            with self._lock:
                car.metrics.command(
                    cmd.v_mps if not cmd.stop else 0.0,
                    cmd.status == "solved",
                    (cmd.t_solve_end_ns - cmd.t_solve_start_ns) / 1e3,
                )
            return
        wd_ns = self.scenario.sim.watchdog_timeout_ms * 1e6
        with self._lock:
            fresh_source = car.last_valid_ns is None or t_recv - car.last_valid_ns > wd_ns
            if cmd.seq <= car.last_cmd_seq and not fresh_source:
                self.replayed += 1  # out of order or replayed while the sender is alive: ignore
                return
            # After the watchdog time without valid commands any sequence number starts afresh, so a
            # restarted controller (counting from 1 again) rejoins.
            car.last_cmd_seq = cmd.seq
            car.mailbox = (cmd, t_recv)

    def _on_output(self, key: str, payload: bytes) -> None:
        out = self._out_dec.decode(payload)
        if out is None:
            return
        t_recv = self.clock.now_ns()
        car = self.cars.get(out.car_id)
        try:
            key_ok = keys.parse_car_id(key) == out.car_id
        except ValueError:
            key_ok = False
        with self._lock:
            if car is None or not key_ok:
                self.mismatched_ids += 1
                return
            car.mailbox = (out, t_recv)  # type: ignore[assignment]

    def _on_timing(self, key: str, payload: bytes) -> None:
        rec = self._timing_dec.decode(payload)
        if rec is not None and rec.car_id in self.cars:
            with self._lock:
                self.latency.add(rec)

    # -------------------------------------------------------------------------------------------- step
    def step(self) -> None:
        """One simulation step of ``dt_s``: commands, watchdog, plant, metrics, states, timing."""
        sim = self.scenario.sim
        now_ns = self.clock.now_ns()
        if self._offset_ns is None:
            self._offset_ns = now_ns - self._t_plant_ns
        lat_ns = int(sim.cmd_latency_ms * 1e6)
        wd_ns = int(sim.watchdog_timeout_ms * 1e6)
        # Catch the plant up to now: real time drives it, so a late step integrates a longer interval.
        t_end = max(self._plant_of(now_ns), self._t_plant_ns)
        for car in self.cars.values():
            with self._lock:
                mb, car.mailbox = car.mailbox, None
            if mb is not None:
                cmd, t_recv = mb
                # An actuator output is already applied on the car; a command takes cmd_latency_ms.
                t_eff = t_recv if isinstance(cmd, ActuatorOutput) else t_recv + lat_ns
                car.pending.append((t_eff, cmd, t_recv))
            # Integrate piecewise over this step: each command takes effect at its own time (receive time
            # + latency, as on the car), not at the next step boundary.
            t = self._t_plant_ns
            while True:
                if car.pending and car.pending[0][0] <= now_ns:
                    t_apply_wall, cmd, t_recv = car.pending.popleft()
                    t_apply = min(max(self._plant_of(t_apply_wall), t), t_end)
                else:
                    t_apply, cmd = t_end, None
                self._advance(car, t, t_apply, wd_ns)
                t = t_apply
                if cmd is None:
                    break
                self._apply(car, cmd, t_recv, self._wall_of(t_apply))
        self._t_plant_ns = t_end
        self.steps += 1
        self.t_s = self._t_plant_ns / 1e9
        positions = [(c.id, c.state.x_m, c.state.y_m) for c in self.cars.values()]
        for car in self.cars.values():
            if not car.metrics.collided:
                car.metrics.observe(
                    self.t_s, car.state.x_m, car.state.y_m, car.state.v_mps, [p for p in positions if p[0] != car.id]
                )
        if self.t_s + 1e-9 >= self._next_state_t:
            self._next_state_t += self.state_period_s
            self._acquire(now_ns)
        self._flush_states()
        if (self.clock.now_ns() - self._last_announce_ns) / 1e9 >= 0.5:
            self.announce()
        if self.viz is not None:
            self._log_viz()

    def _wall_of(self, t_plant_ns: int) -> int:
        return t_plant_ns + (self._offset_ns or 0)

    def _plant_of(self, t_wall_ns: int) -> int:
        return t_wall_ns - (self._offset_ns or 0)

    def _apply(self, car: _Car, cmd: CarCommand | ActuatorOutput, t_recv: int, t_applied_wall: int) -> None:
        """The car starts executing ``cmd`` (stamped for the latency table)."""
        car.v_cmd, car.delta_cmd = (0.0, 0.0) if cmd.stop else (cmd.v_mps, cmd.delta_rad)
        if isinstance(cmd, ActuatorOutput):
            car.last_valid_ns = t_recv
            car.watchdog_active = False
            car.commands_applied += 1
            car.stop_commands += int(cmd.stop)
            car.watchdog_trips_actuator = max(car.watchdog_trips_actuator, int(cmd.watchdog))
            return
        car.last_valid_ns = t_recv
        car.watchdog_active = False
        car.commands_applied += 1
        car.stop_commands += int(cmd.stop)
        car.metrics.command(car.v_cmd, cmd.status == "solved", (cmd.t_solve_end_ns - cmd.t_solve_start_ns) / 1e3)
        rec = TimingRecord.from_command(cmd, t_cmd_received_ns=t_recv, t_cmd_applied_ns=max(t_applied_wall, t_recv))
        self.latency.add(rec)
        self.bus.publish(keys.car_timing(car.id), encode(rec))
        if self.viz is not None:
            car.viz_last = (cmd, rec)  # logged, decimated, by _log_viz

    def _advance(self, car: _Car, t0: int, t1: int, wd_ns: int) -> None:
        """Integrate one car's plant from plant time t0 to t1 (ns) under its current command + watchdog."""
        if t1 <= t0:
            return
        wall1 = self._wall_of(t1)
        if car.last_valid_ns is not None and wall1 - car.last_valid_ns > wd_ns and not car.watchdog_active:
            car.watchdog_active = True
            car.watchdog_trips += 1
            log.warning("car %s: no valid command for %.0f ms, braking", car.id, wd_ns / 1e6)
        if car.watchdog_active:
            car.v_cmd, car.delta_cmd = 0.0, 0.0
        if car.metrics.collided:
            car.state = PlantState(car.state.x_m, car.state.y_m, car.state.theta_rad, 0.0, car.state.delta_rad)
        else:
            car.state = bicycle_step(
                car.state, car.v_cmd, car.delta_cmd, (t1 - t0) / 1e9, self.scenario.vehicle, self.plant
            )

    def _acquire(self, now_ns: int) -> None:
        """Sample every car's state as a camera would and queue it for publication after the delay.
        In "truth" mode the exact pose goes out at once (the camera pipeline adds its own effects)."""
        sim = self.scenario.sim
        if self.states_mode == "truth":
            for car in self.cars.values():
                s = car.state
                car.seq += 1
                omega = s.v_mps * math.tan(s.delta_rad) / self.scenario.vehicle.wheelbase_m
                car.outbox.append(
                    (
                        now_ns,
                        CarState(
                            car_id=car.id,
                            seq=car.seq,
                            x_m=s.x_m,
                            y_m=s.y_m,
                            theta_rad=s.theta_rad,
                            v_mps=s.v_mps,
                            omega_radps=omega,
                            t_acquired_ns=now_ns,
                            t_processed_ns=now_ns,
                            source="sim",
                        ),
                    )
                )
            return
        delay_ns = int(sim.state_delay_ms * 1e6)
        for car in self.cars.values():
            s = car.state
            x, y, th = s.x_m, s.y_m, s.theta_rad
            if sim.pose_noise_m > 0:
                x += float(self.rng.normal(0, sim.pose_noise_m))
                y += float(self.rng.normal(0, sim.pose_noise_m))
            if sim.heading_noise_rad > 0:
                th += float(self.rng.normal(0, sim.heading_noise_rad))
            if sim.heading_from_displacement:
                # theta = atan2(y_t - y_{t-1}, x_t - x_{t-1}) (thesis eq. 7.1), the earlier position being
                # the last one at least 5 noise sigmas (>= 2 mm) away, so noise does not dominate at low speed;
                # the estimate is held while the car barely moves.
                if car.prev_meas is None:
                    car.prev_meas = (x, y)
                dx, dy = x - car.prev_meas[0], y - car.prev_meas[1]
                if math.hypot(dx, dy) > max(5 * sim.pose_noise_m, 0.002):
                    car.heading_est = math.atan2(dy, dx)
                    car.prev_meas = (x, y)
                th = car.heading_est if car.heading_est is not None else th
            drop = sim.state_drop_prob > 0 and float(self.rng.random()) < sim.state_drop_prob
            car.seq += 1
            if drop:
                continue
            omega = s.v_mps * math.tan(s.delta_rad) / self.scenario.vehicle.wheelbase_m
            st = CarState(
                car_id=car.id,
                seq=car.seq,
                x_m=x,
                y_m=y,
                theta_rad=th,
                v_mps=s.v_mps,
                omega_radps=omega,
                t_acquired_ns=now_ns,
                t_processed_ns=now_ns + delay_ns,
                source="sim",
            )
            car.outbox.append((now_ns + delay_ns, st))

    def _flush_states(self) -> None:
        now = self.clock.now_ns()
        for car in self.cars.values():
            while car.outbox and car.outbox[0][0] <= now:
                _, st = car.outbox.popleft()
                if st.t_processed_ns != now:
                    st = msgspec.structs.replace(st, t_processed_ns=now)  # stamp when it actually leaves
                key = keys.car_state(car.id) if self.states_mode == "sim" else keys.car_truth(car.id)
                self.bus.publish(key, encode(st))

    def _log_viz(self) -> None:
        """Log cars and their newest command at ``viz_hz`` (logging costs ~0.5 ms per car; every step
        would steal time from the control loop in this process)."""
        if self.t_s + 1e-9 < self._next_viz_t:
            return
        self._next_viz_t = self.t_s + 1.0 / self.viz_hz
        body = self.scenario.vehicle.body_radius_m
        colors = {c.id: c.color for c in self.scenario.cars}
        l = self.scenario.controller.lookahead_m
        t = self.t_s
        for car in self.cars.values():
            s = car.state
            la = (s.x_m + l * math.cos(s.theta_rad), s.y_m + l * math.sin(s.theta_rad))
            self.viz.log_car(t, car.id, s.x_m, s.y_m, s.theta_rad, body, la, colors[car.id])
            if car.viz_last is None:
                continue
            cmd, rec = car.viz_last
            car.viz_last = None
            self.viz.log_control(
                t,
                car.id,
                cmd.v_mps,
                cmd.v_nom_mps,
                cmd.omega_radps,
                cmd.omega_nom_radps,
                cmd.h_min if cmd.h_min is not None else float("nan"),
                cmd.slack,
                cmd.status,
                np.array(cmd.active_xy, dtype=float).reshape(-1, 2),
            )
            self.viz.log_latency(t, f"{car.id} total loop", (rec.t_cmd_applied_ns - rec.t_state_acquired_ns) / 1e6)
            self.viz.log_latency(t, f"{car.id} state age", (rec.t_solve_start_ns - rec.t_state_acquired_ns) / 1e6)
            self.viz.log_latency(t, f"{car.id} QP solution", (rec.t_solve_end_ns - rec.t_solve_start_ns) / 1e6)

    # --------------------------------------------------------------------------------------------- run
    def done(self) -> bool:
        return all(c.metrics.completed or c.metrics.collided for c in self.cars.values())

    def run(self, duration_s: float, stop: threading.Event | None = None, until_done: bool = True) -> None:
        """Step on a wall-clock schedule for ``duration_s`` (or until every car finished, or ``stop``)."""
        t0 = self.clock.monotonic_ns()
        n = int(round(duration_s / self.dt_s))
        for k in range(n):
            if stop is not None and stop.is_set():
                break
            target = t0 + int((k + 1) * self.dt_s * 1e9)
            self.step()
            lag = target - self.clock.monotonic_ns()
            if lag > 0:
                self.clock.sleep(lag / 1e9)
            elif -lag > self.dt_s * 1e9:
                self.late_steps += 1
            if until_done and self.done():
                break

    def summary(self) -> dict[str, Any]:
        cars = {}
        for cid, car in self.cars.items():
            d = car.metrics.summary()
            d.update(
                watchdog_trips=car.watchdog_trips + car.watchdog_trips_actuator,
                commands_applied=car.commands_applied,
                stop_commands=car.stop_commands,
            )
            cars[cid] = d
        return {
            "scenario": self.scenario.name,
            "cars": cars,
            "collided_any": any(c["collided"] for c in cars.values()),
            "steps": self.steps,
            "sim_time_s": self.t_s,
            "late_steps": self.late_steps,
            "dropped_messages": self.dropped,
            "latency": self.latency.summary(),
            "loop_rate_hz": self.latency.loop_rate_hz(),
            "command_rate_hz": self.latency.command_rate_hz(),
            "parameters": msgspec.to_builtins(self.scenario),
        }
