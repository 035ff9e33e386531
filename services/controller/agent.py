"""What one car's controller does with what it hears, whatever carries it (pure apart from its memory).

Used by the controller service (services.controller.service, over a bus) and by the in-process simulator
(services.sim.core), so both run the same control logic:

* a state is used only if it is newer than the last one used (by acquisition time and sequence);
* delay compensation: the own car is predicted from the state's acquisition time to the time the command
  takes effect (now + command latency) with the car model and the commands already sent, which is what
  the car is executing meanwhile; neighbours move on at their measured velocity;
* between slow states (a 30 fps camera) the controller solves again from the newest state predicted
  forward, at most every ``control_period_ns``, so the car is not driven open-loop for a whole frame; only
  while the measured state period (the mean interval between the acquisition stamps of the last
  PERIOD_WINDOW + 1 states taken) exceeds RESOLVE_PERIOD_RATIO x ``control_period_ns``: at a faster state
  rate the next state comes before a re-solve could help;
* the step's hold time is the time since the previous solve (the car keeps a command until the next one);
* other cars the step would give no row (farther than both stopping distances and the sensing reach) are
  not made into neighbours at all: the same command, less work with many cars.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from typing import NamedTuple

from services.controller.core import ControlResult, Neighbour, Observation, SafetyController
from services.controller.kernels import plant_args, plant_step

#: Re-solves between states run only while the state period exceeds this many control periods.
RESOLVE_PERIOD_RATIO = 2.0
#: Intervals the state period is the mean of.
PERIOD_WINDOW = 8


class StateSample(NamedTuple):
    """A car's measured state as the controller receives it (SI; stamps in ns; a named tuple: one is made per
    car and state)."""

    car_id: str
    seq: int
    x_m: float
    y_m: float
    theta_rad: float
    v_mps: float
    omega_radps: float
    t_acquired_ns: int


class Sent(NamedTuple):
    """A command as the car will execute it: from ``t_effective_ns`` on, (v_cmd, delta_cmd)."""

    t_effective_ns: int
    v_mps: float
    delta_rad: float


class ControlAgent:
    """One car's control logic around a :class:`SafetyController` (see module docstring)."""

    def __init__(
        self,
        ctrl: SafetyController,
        predict: bool = True,
        cmd_latency_ns: int = 0,
        control_period_ns: int = 15_000_000,
        min_hold_ns: int = 2_000_000,
        max_hold_ns: int = 100_000_000,
    ) -> None:
        self.ctrl = ctrl
        self.predict = predict
        self.cmd_latency_ns = cmd_latency_ns
        self.control_period_ns = control_period_ns
        self.min_hold_ns = min_hold_ns
        self.max_hold_ns = max_hold_ns
        self.own: StateSample | None = None
        self._stamps: deque[int] = deque(maxlen=PERIOD_WINDOW + 1)  # acquisition stamps of the states taken
        self.last_solve_ns: int | None = None
        self.sent: deque[Sent] = deque(maxlen=64)
        # Whether ``sent`` is in effective-time order (it is when commands are recorded in time order, the
        # usual case): then predicted_own reads only the commands after the acquisition time, from the end.
        self._sent_ordered = True
        self.steps = 0
        self.last_prediction: tuple[int, Observation] | None = None  # (time it is for, ns; the pose solved from)
        self._plant = plant_args(ctrl.car_dyn)  # the compiled plant's car (prediction)
        self._steer_model = (ctrl.car_dyn.wheelbase_m, ctrl.car_dyn.delta_max_rad)  # (neighbour)

    def accept(self, st: StateSample, *, replace: bool = False) -> bool:
        """Keep ``st`` as the own state if it is newer than the one held (``replace``: whatever its stamp,
        for a caller that orders states itself, e.g. when another source took the stream over)."""
        if not replace and self.own is not None and st.t_acquired_ns <= self.own.t_acquired_ns:
            return False
        self.own = st
        self._stamps.append(st.t_acquired_ns)
        return True

    def state_period_ns(self) -> float | None:
        """The own states' period: mean interval between the acquisition stamps of the last PERIOD_WINDOW + 1
        states taken [ns] (a state sampled on a coarser step grid, e.g. 30 fps on 10 ms steps, keeps its true
        mean); None before two."""
        ts = self._stamps
        if len(ts) < 2:
            return None
        return (ts[-1] - ts[0]) / (len(ts) - 1)

    def resolve_helps(self) -> bool:
        """Whether states come slowly enough for a re-solve between them to help: state period >
        RESOLVE_PERIOD_RATIO x control period (see module docstring)."""
        period = self.state_period_ns()
        return period is not None and period > RESOLVE_PERIOD_RATIO * self.control_period_ns

    def due(self, now_ns: int) -> bool:
        """Solve again from the held state (predicted forward): prediction on, a period set and elapsed, and
        states slow enough for it to help (:meth:`resolve_helps`)."""
        return (
            self.own is not None
            and self.predict
            and self.control_period_ns > 0
            and self.last_solve_ns is not None
            and now_ns - self.last_solve_ns >= self.control_period_ns
            and self.resolve_helps()
        )

    def hold_s(self, now_ns: int) -> float:
        """How long the command will be held: the time since the previous solve, clamped."""
        if self.last_solve_ns is None:
            return 0.01
        return min(max(now_ns - self.last_solve_ns, self.min_hold_ns), self.max_hold_ns) / 1e9

    def predicted_own(self, now_ns: int) -> Observation:
        """The own car where the command will take effect (see module docstring)."""
        st = self.own
        assert st is not None
        ctrl = self.ctrl
        if not self.predict:
            return Observation(st.x_m, st.y_m, st.theta_rad, st.v_mps)
        t_to = now_ns + self.cmd_latency_ns
        k = self._plant
        # The steering angle is the controller's own model of it (its commands through the declared lag): a
        # camera's yaw rate is too noisy to say it, and nothing else measures it.
        delta = ctrl.mem.delta
        s = (st.x_m, st.y_m, st.theta_rad, st.v_mps, delta)
        t = st.t_acquired_ns
        if t_to <= t:
            return Observation(st.x_m, st.y_m, st.theta_rad, st.v_mps)
        # The command in force at the acquisition time (the last one effective by then), then each later one
        # from its effective time.
        v_cmd, d_cmd = st.v_mps, delta
        later: Iterable[Sent] = self.sent
        if self._sent_ordered:
            # In time order the commands effective by the acquisition time are a prefix: read from the end.
            tail: list[Sent] = []
            for c in reversed(self.sent):
                if c.t_effective_ns <= t:
                    v_cmd, d_cmd = c.v_mps, c.delta_rad
                    break
                tail.append(c)
            later = reversed(tail)
        else:
            for c in self.sent:
                if c.t_effective_ns <= t:
                    v_cmd, d_cmd = c.v_mps, c.delta_rad
        for c in later:
            if c.t_effective_ns <= t:  # effective by then (a command after another with the same time)
                continue
            if c.t_effective_ns >= t_to:
                break
            s = plant_step(*s, v_cmd, d_cmd, (c.t_effective_ns - t) / 1e9, *k)
            t = c.t_effective_ns
            v_cmd, d_cmd = c.v_mps, c.delta_rad
        x, y, th, v, _ = plant_step(*s, v_cmd, d_cmd, (t_to - t) / 1e9, *k)
        return Observation(x, y, th, v)

    def neighbour(self, st: StateSample, now_ns: int) -> Neighbour:
        """Another car, moved on at its measured velocity to when the command takes effect."""
        v, th = st.v_mps, st.theta_rad
        vx, vy = v * math.cos(th), v * math.sin(th)
        x, y = st.x_m, st.y_m
        if self.predict:
            dt = (now_ns + self.cmd_latency_ns - st.t_acquired_ns) / 1e9
            x, y = x + vx * dt, y + vy * dt
        # Its steering angle behind the measured yaw rate, delta = atan(L omega / v) within the limits; 0 when
        # the car is too slow for the yaw rate to say anything.
        if abs(v) < 0.02:
            return Neighbour(x, y, vx, vy, 0.0, th)
        wheelbase_m, delta_max = self._steer_model
        return Neighbour(x, y, vx, vy, min(max(math.atan(wheelbase_m * st.omega_radps / v), -delta_max), delta_max), th)

    @property
    def neighbour_model(self) -> tuple[bool, int, float, float]:
        """What :meth:`neighbour` depends on besides its arguments: agents with equal models give equal
        neighbours for the same state and time (so a caller running several can compute each once)."""
        dyn = self.ctrl.car_dyn
        return (self.predict, self.cmd_latency_ns, dyn.wheelbase_m, dyn.delta_max_rad)

    def solve(self, now_ns: int, others: list[StateSample], neighbours: list[Neighbour] | None = None) -> ControlResult:
        """One safety step from the held own state and the given neighbours (``neighbours``: ``others`` already
        through :meth:`neighbour` at ``now_ns``); records the command sent."""
        obs = self.predicted_own(now_ns)
        self.last_prediction = (now_ns + self.cmd_latency_ns, obs)
        nbs = self._neighbours_in_reach(obs, others, now_ns) if neighbours is None else neighbours
        dt = self.hold_s(now_ns)
        self.last_solve_ns = now_ns
        res = self.ctrl.step(obs, nbs, dt)
        self.steps += 1
        return res

    def _neighbours_in_reach(self, obs: Observation, others: list[StateSample], now_ns: int) -> list[Neighbour]:
        """:meth:`neighbour` of every other car but those the step leaves out anyway
        (SafetyController.car_rows_reach_m; with twenty cars on a track, most), in the order given. A car is
        moved on by |v| |dt| at most (:meth:`neighbour`), the slack allowed for its reported position."""
        reach = self.ctrl.car_rows_reach_m(obs.v_mps)
        t_to_ns = now_ns + self.cmd_latency_ns
        out = []
        for o in others:
            slack_m = abs(o.v_mps) * abs(t_to_ns - o.t_acquired_ns) / 1e9 if self.predict else 0.0
            # (written so that a NaN anywhere keeps the car: the step then judges it as before)
            if not math.hypot(o.x_m - obs.x_m, o.y_m - obs.y_m) - slack_m > reach(o.v_mps):
                out.append(self.neighbour(o, now_ns))
        return out

    def record(self, t_sent_ns: int, res: ControlResult) -> None:
        """Remember a published command (for prediction): it takes effect after the command latency."""
        if res.status != "solved":  # (res.stopped)
            self._remember(Sent(t_sent_ns + self.cmd_latency_ns, 0.0, 0.0))
        else:
            self._remember(Sent(t_sent_ns + self.cmd_latency_ns, res.v_mps, res.delta_rad))

    def record_stop(self, t_sent_ns: int) -> None:
        self._remember(Sent(t_sent_ns + self.cmd_latency_ns, 0.0, 0.0))

    def _remember(self, c: Sent) -> None:
        sent = self.sent
        if sent and c.t_effective_ns < sent[-1].t_effective_ns:
            self._sent_ordered = False
        sent.append(c)
