"""One world model for every simulator: the cars, what each car's firmware does with the commands it is
sent, and what the camera delivers (pure: no bus, no clock; its own seeded random streams).

The in-process simulator (services.sim.core.simulate), the real-time sim service (services.sim.runtime)
and the tuner all drive this one model, so the same scenario and seed give the same physics everywhere:

* **plant**: the kinematic bicycle with the car's declared dynamics (common.models.plant_step, compiled:
  services.controller.kernels.plant_step);
* **car side** (the firmware): commands take effect ``cmd_latency_ms`` after they arrive; the car follows
  one sender (publisher id) at a time (common.trust.SourceGate): a command from another sender while that one
  is live, one whose sequence number is not newer than the sender's last accepted one, or one far ahead of it
  (forged) is ignored and counted (a sender silent for longer than the watchdog loses the car, and the next
  one starts afresh, so a restarted controller rejoins); with no valid command for
  ``watchdog_timeout_ms`` the car brakes (v = 0, neutral steering). Until its first command a car is held;
* **sensor** (the camera): a sample every ``state_period_s`` with pose noise, heading noise, heading from
  consecutive positions (the thesis' camera), dropped samples; the caller delivers each ``state_delay_ms``
  after it was taken.

Time is plant time in integer nanoseconds from the start of the run. Collision means the car's body
touching an obstacle, a boundary or another car's body (services.sim.metrics); a crashed car stays where
it is.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from common.config import Scenario
from common.geometry import Circle, Track, build_track, place_obstacles
from common.models import CarDynamics, PlantState, car_dynamics
from common.trust import SourceGate, Verdict
from services.controller.kernels import plant_args, plant_step
from services.sim.metrics import CarMetrics, MetricParams

NS = 1_000_000_000
_tuple_new = tuple.__new__
_OK = Verdict.OK


class Command(NamedTuple):
    """A command as the car receives it (what the firmware needs of a CarCommand; a named tuple: one is made
    per car and step)."""

    v_mps: float
    delta_rad: float
    stop: bool
    seq: int = 0
    source: str = ""  # who sent it (a publisher id); sequence numbers are per source
    solved: bool = True
    qp_time_us: float | None = None
    metrics: bool = True  # counted in the car's metrics (|dv|, QP failures) when applied
    tag: object = None  # opaque payload returned to the caller when the command is applied


class Sample(NamedTuple):
    """A camera sample of one car (true time of acquisition, plant ns)."""

    car_id: str
    seq: int
    x_m: float
    y_m: float
    theta_rad: float
    v_mps: float
    omega_radps: float
    t_acquired_ns: int


@dataclass
class CarSide:
    """The firmware's state: the command in force, the queue of commands still in flight, the watchdog."""

    v_cmd: float = 0.0
    delta_cmd: float = 0.0
    pending: deque[tuple[int, Command]] = field(default_factory=deque)  # (takes effect at, command)
    last_valid_ns: int | None = None
    gate: SourceGate | None = None  # whose commands the car follows (made on the first command)
    watchdog_active: bool = True  # held until the first command
    watchdog_trips: int = 0
    commands_applied: int = 0
    stop_commands: int = 0
    replayed: int = 0  # sequence not newer than the sender's last
    foreign: int = 0  # from another sender while one was live
    seq_jumps: int = 0  # sequence too far ahead (forged)

    @property
    def sender(self) -> str | None:
        """The sender the car follows (None before the first command)."""
        return None if self.gate is None else self.gate.active


@dataclass
class SimCar:
    """One simulated car."""

    id: str
    state: PlantState
    metrics: CarMetrics
    side: CarSide = field(default_factory=CarSide)
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    seq: int = 0
    prev_meas: tuple[float, float] | None = None
    heading_est: float | None = None

    @property
    def v_cmd(self) -> float:
        return self.side.v_cmd

    @property
    def watchdog_trips(self) -> int:
        return self.side.watchdog_trips

    @property
    def watchdog_active(self) -> bool:
        return self.side.watchdog_active


class World:
    """The cars of a scenario on its track (see module docstring). ``reset(seed)`` starts again."""

    def __init__(self, scenario: Scenario, seed: int | None = None) -> None:
        self.scenario = scenario
        self.track: Track = build_track(scenario.track)
        self.obstacles: list[Circle] = place_obstacles(self.track, scenario.obstacles)
        self.dyn: CarDynamics = car_dynamics(scenario.vehicle, scenario.sim)
        self._plant = plant_args(self.dyn)  # the compiled plant's car (services.controller.kernels.plant_step)
        sim = scenario.sim
        self._L = self.dyn.wheelbase_m
        # A camera without noise, drops or heading estimate: a sample is the true state (nothing drawn).
        self._noiseless = (
            not sim.pose_noise_m > 0
            and not sim.heading_noise_rad > 0
            and not sim.heading_from_displacement
            and not sim.state_drop_prob > 0
        )
        self.latency_ns = int(round(sim.cmd_latency_ms * 1e6))
        self.watchdog_ns = int(round(sim.watchdog_timeout_ms * 1e6))
        self.state_period_ns = int(round((sim.state_period_s or sim.dt_s) * NS))
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        """Every car at its start, held, metrics cleared; noise streams from ``seed`` (default sim.seed)."""
        sc = self.scenario
        sim = sc.sim
        seed = sim.seed if seed is None else seed
        self.seed = seed
        self.t_ns = 0
        self._next_sample_ns = 0
        tr = self.track
        mp = dict(
            body_radius_m=sc.vehicle.body_radius_m,
            goal_m=sim.laps * tr.length_m,
            trapped_window_s=sim.trapped_window_s,
            trapped_progress_m=sim.trapped_progress_m,
        )
        self.cars: dict[str, SimCar] = {}
        streams = np.random.SeedSequence(seed).spawn(len(sc.cars))
        for c, ss in zip(sc.cars, streams, strict=True):
            x, y, th = tr.station(c.start_s_frac * tr.length_m, c.start_offset_m)
            m = CarMetrics(c.id, tr, self.obstacles, MetricParams(path_offset_m=c.path_offset_m, **mp))
            self.cars[c.id] = SimCar(c.id, PlantState(x, y, th), m, rng=np.random.default_rng(ss))
        self._car_list = list(self.cars.values())
        self.observe()

    # ----------------------------------------------------------------------------------------- car side
    def receive(self, car_id: str, t_recv_ns: int, cmd: Command, latency_ns: int | None = None) -> bool:
        """A command arrives at the car at plant time ``t_recv_ns``; it takes effect after the command latency
        (``latency_ns`` overrides it, e.g. 0 for what the BLE bridge already applied). Returns False for a
        command the car ignores (see module docstring; counted in ``replayed``, ``foreign``, ``seq_jumps``)."""
        side = self.cars[car_id].side
        gate = side.gate
        if gate is None:
            gate = side.gate = SourceGate(self.watchdog_ns, self.scenario.trust.max_seq_jump)
        verdict = gate.admit(cmd[4], cmd[3], t_recv_ns)  # (source, seq)
        if verdict is not _OK:
            if verdict is Verdict.REPLAYED:
                side.replayed += 1
            elif verdict is Verdict.FOREIGN:
                side.foreign += 1
            else:
                side.seq_jumps += 1
            return False
        lat = self.latency_ns if latency_ns is None else latency_ns
        side.pending.append((t_recv_ns + lat, cmd))
        side.last_valid_ns = t_recv_ns
        return True

    def advance(self, t_to_ns: int, on_apply: Callable[[SimCar, Command, int], None] | None = None) -> None:
        """Move every car from the current time to ``t_to_ns``, each command taking effect at its own time
        (``on_apply(car, command, t_applied_ns)`` is called as it does), then update the metrics."""
        t0 = self.t_ns
        t_to = t_to_ns if t_to_ns > t0 else t0  # (integers: max, min as comparisons, without the calls)
        integrate = self._integrate
        for car in self._car_list:
            t = t0
            pending = car.side.pending
            while pending and pending[0][0] <= t_to:
                t_eff, cmd = pending.popleft()
                t_apply = t_eff if t_eff > t else t  # (<= t_to: it was popped for that)
                if t_apply > t:  # (_integrate does nothing over an empty piece)
                    integrate(car, t, t_apply)
                t = t_apply
                # The car takes the command (by position: Command's v, delta, stop, .., solved, qp_time_us, metrics).
                side = car.side
                if cmd[2]:  # stop
                    side.v_cmd = side.delta_cmd = 0.0
                    side.stop_commands += 1
                else:
                    side.v_cmd, side.delta_cmd = cmd[0], cmd[1]
                side.watchdog_active = False
                side.commands_applied += 1
                if cmd[7]:  # metrics
                    car.metrics.command(side.v_cmd, cmd[5], cmd[6])
                if on_apply is not None:
                    on_apply(car, cmd, t_apply)
            if t_to > t:
                integrate(car, t, t_to)
        self.t_ns = t_to
        self.observe()

    def _integrate(self, car: SimCar, t0: int, t1: int) -> None:
        """The car's plant from t0 to t1 under the command in force; the watchdog brakes a car whose last
        valid command is older than the timeout (checked at the end of the piece)."""
        if t1 <= t0:
            return
        side = car.side
        if not side.watchdog_active:
            last = side.last_valid_ns
            if last is not None and t1 - last > self.watchdog_ns:
                side.watchdog_active = True
                side.watchdog_trips += 1
        if side.watchdog_active:
            side.v_cmd, side.delta_cmd = 0.0, 0.0
        s = car.state
        if car.metrics.collided:
            car.state = PlantState(s[0], s[1], s[2], 0.0, s[4])
            return
        # (tuple.__new__: the kernel's tuple as a PlantState without the named tuple's keyword constructor)
        car.state = _tuple_new(
            PlantState,
            plant_step(s[0], s[1], s[2], s[3], s[4], side.v_cmd, side.delta_cmd, (t1 - t0) / NS, *self._plant),
        )

    # ------------------------------------------------------------------------------------------ metrics
    def observe(self) -> None:
        """Update every car's metrics with the true states at the current time (collisions, progress)."""
        t_s = self.t_ns / NS
        cars = self._car_list
        positions = [(c.id, c.state[0], c.state[1]) for c in cars]
        for car in cars:
            m = car.metrics
            if not m.collided:
                s = car.state
                m.observe(t_s, s[0], s[1], s[3], positions)  # (it skips its own entry)

    def done(self) -> bool:
        return all(c.metrics.done for c in self.cars.values())

    # ------------------------------------------------------------------------------------------- sensor
    def sample_due(self) -> bool:
        """Whether the camera takes a sample now (every ``state_period_s`` of plant time)."""
        if self.t_ns + 1 >= self._next_sample_ns:
            self._next_sample_ns += self.state_period_ns
            return True
        return False

    def truth(self, car_id: str) -> Sample:
        """The exact state now (for a synthetic camera that adds its own effects)."""
        car = self.cars[car_id]
        car.seq += 1
        s = car.state
        return Sample(car_id, car.seq, s.x_m, s.y_m, s.theta_rad, s.v_mps, self._omega(s), self.t_ns)

    def sense(self, car_id: str) -> Sample | None:
        """A camera sample now: pose noise, heading noise, heading from consecutive positions, drops (None)."""
        car = self.cars[car_id]
        s = car.state
        x, y, th = s[0], s[1], s[2]
        if self._noiseless:
            seq = car.seq = car.seq + 1
            v = s[3]
            # (Sample's fields in order; tuple.__new__ skips the named tuple's keyword constructor)
            return _tuple_new(Sample, (car_id, seq, x, y, th, v, v * math.tan(s[4]) / self._L, self.t_ns))
        sim = self.scenario.sim
        rng = car.rng
        if sim.pose_noise_m > 0:
            x += float(rng.normal(0.0, sim.pose_noise_m))
            y += float(rng.normal(0.0, sim.pose_noise_m))
        if sim.heading_noise_rad > 0:
            th += float(rng.normal(0.0, sim.heading_noise_rad))
        if sim.heading_from_displacement:
            # theta = atan2(y_t - y_{t-1}, x_t - x_{t-1}) (thesis eq. 7.1), the earlier position being the last
            # one at least 5 noise sigmas (>= 2 mm) away, so noise does not dominate at low speed; the estimate
            # is held while the car barely moves.
            if car.prev_meas is None:
                car.prev_meas = (x, y)
            dx, dy = x - car.prev_meas[0], y - car.prev_meas[1]
            if math.hypot(dx, dy) > max(5 * sim.pose_noise_m, 0.002):
                car.heading_est = math.atan2(dy, dx)
                car.prev_meas = (x, y)
            th = car.heading_est if car.heading_est is not None else th
        drop = sim.state_drop_prob > 0 and float(rng.random()) < sim.state_drop_prob
        car.seq += 1
        if drop:
            return None
        return Sample(car_id, car.seq, x, y, th, s.v_mps, self._omega(s), self.t_ns)

    def _omega(self, s: PlantState) -> float:
        return s.v_mps * math.tan(s.delta_rad) / self.dyn.wheelbase_m
