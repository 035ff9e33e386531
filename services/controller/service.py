"""The controller service logic for one car, over any :class:`common.bus.Bus` (thin: decode, call, encode).

* Learns the scenario from ``up2speed/world/scenario`` (so a controller needs only its car id).
* Solves on every new state of its car, using the newest states of the other cars for the multi-vehicle
  barriers, and publishes a :class:`CarCommand` stamped at every stage. With ``neighbours="world"`` (the
  default) the states come in the :class:`WorldStates` on ``up2speed/world/states``, one message per sample for
  all of them, the car's own included: each controller wakes once per sample whatever the number of cars. Its
  own key (``up2speed/car/<id>/state``) is listened to until the WorldStates carry its state, and again after
  OWN_FROM_WORLD_FALLBACK_S without (a source that publishes only the cars' keys still drives it). With
  ``"cars"`` every state comes on its car's key (one message per car per sample).
* Stale or missing state (older than ``stale_state_ms``) -> publishes stop (status ``stale_stop``).
* An infeasible or failed QP -> publishes stop with the solver's status.
* Delay compensation (``predict``), re-solves between slow states and the hold time: the control agent
  (services.controller.agent), the same logic the in-process simulator runs: re-solves only while the
  measured own-state period exceeds agent.RESOLVE_PERIOD_RATIO x ``control_period_ms``
  (``ControlAgent.resolve_helps``). A re-solve's command says so (``CarCommand.resolve``): it carries the
  state it was computed from, predicted forward to its solve start, and answers no state.
* Its CPU cost: CPU time of the whole process between the receipts of its first and newest own state, per
  interval between them (``ControllerStatus.cpu_ms_per_state``).
* Declares the liveliness token ``up2speed/car/<id>/controller`` once it has a scenario with its car (so
  a sim waiting for its controllers starts when they can solve); publishes :class:`ControllerStatus`.

What it believes (common.trust, bounds in the scenario's ``[trust]``): a state whose ``car_id`` is not the
one of its key, or of a car not in the scenario, is dropped; a stamp too far in the future or the past on
this process's clock is dropped (a source whose clock stepped is re-synchronised); each car's states follow
one publisher at a time with its own sequence (another publisher's, a replayed or a forged sequence number
is dropped); the scenario too follows one publisher. Freshness is judged on this process's monotonic clock:
the age of a state is its age on receipt (>= 0) plus the monotonic time since, so the stale stop fires
whatever the sender stamped. Every drop is counted by reason (``counters``, in ControllerStatus); nothing
received is ever raised.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, cast

from common import keys
from common.bus import Bus, LivelinessToken, Subscription
from common.config import ConfigError, Scenario, TrustParams, from_json
from common.geometry import build_track, place_obstacles
from common.lifecycle import freeze_heap
from common.messages import (
    MAX_BARRIER_ROWS,
    BarrierKind,
    CarCommand,
    CarState,
    ControllerStatus,
    Decoder,
    ScenarioAnnouncement,
    WorldStates,
    clip,
    encode,
)
from common.models import car_dynamics
from common.timing import Clock, WallClock
from common.trust import DROP_VERDICTS, SCENARIO_HOLD_NS, SCENARIO_MAX_SEQ_JUMP, Judged, SourceGate, StampGuard, Verdict
from services.controller.agent import ControlAgent, StateSample
from services.controller.core import KIND_NAMES, ControlResult, SafetyController

log = logging.getLogger("services.controller")


@dataclass(frozen=True)
class ControllerServiceConfig:
    """Runtime parameters of one controller process."""

    car_id: str
    predict: bool = True
    cmd_latency_ms: float = 1.0  # command sent -> applied on the car (BLE ~5 ms; sim: its cmd_latency_ms)
    stale_state_ms: float = 100.0  # own state older than this -> stop
    neighbour_stale_ms: float = 500.0  # neighbours older than this are ignored
    stop_period_ms: float = 50.0  # while stale, repeat the stop command this often
    control_period_ms: float = 15.0  # with predict: re-solve from the newest state at least this often (0: off)
    status_period_s: float = 1.0
    # where the other cars' states come from: "world", the WorldStates of world/states (one message per sample
    # for all of them); "cars", each car's own state key (a lab where every car has its own state source)
    neighbours: Literal["world", "cars"] = "world"


#: Own states coming this long without a WorldStates (neighbours="world", more than one car): a warning [s].
WORLD_SILENCE_WARN_S = 2.0
#: With ``neighbours="world"`` the own state is taken from the WorldStates once they carry it (then the own key
#: is unsubscribed: one message and one wake per sample instead of two); after this long without a WorldStates
#: carrying it, from the own key again [s].
OWN_FROM_WORLD_FALLBACK_S = 0.1

#: Car ids whose state key is remembered (the rest are checked each time).
MAX_CACHED_KEYS = 256

#: Reasons a received message is dropped besides the decoders' (names in ControllerStatus.counters).
KEY_MISMATCH = "key_mismatch"
UNKNOWN_CAR = "unknown_car"


@dataclass
class _Known:
    state: CarState
    t_received_ns: int  # wall clock at receipt
    t_received_mono_ns: int  # monotonic clock at receipt
    t_local_ns: int  # acquisition time on this process's wall clock (<= t_received_ns)

    def t_processed_local_ns(self) -> int:
        """The state's processing stamp moved like its acquisition stamp, between it and the receipt."""
        shifted = self.state.t_processed_ns + (self.t_local_ns - self.state.t_acquired_ns)
        return min(max(shifted, self.t_local_ns), self.t_received_ns)

    def age_ns(self, now_mono_ns: int) -> int:
        """Age on this process's clocks: the age on receipt plus the monotonic time since."""
        return (self.t_received_ns - self.t_local_ns) + max(now_mono_ns - self.t_received_mono_ns, 0)


def _clock_source(publisher_id: str) -> str:
    """The session part of a publisher id (``<zid>/<eid>`` -> zid): one process, one clock."""
    return publisher_id.partition("/")[0]


class ControllerNode:
    """One car's controller attached to a bus. Call :meth:`tick` periodically (stale watchdog, status);
    :func:`run_controller` does that in a loop."""

    def __init__(
        self,
        bus: Bus,
        cfg: ControllerServiceConfig,
        clock: Clock | None = None,
        cpu_clock: Callable[[], int] = time.process_time_ns,
        before_alive: Callable[[], None] | None = None,
    ) -> None:
        """``cpu_clock``: this process's CPU time [ns] (injected for tests); ``before_alive``: called once a
        scenario is ready, before the liveliness token (the process runner freezes the heap there)."""
        keys.validate_car_id(cfg.car_id)
        self.bus = bus
        self.cfg = cfg
        self.clock: Clock = clock or WallClock()
        self._cpu_clock = cpu_clock
        self._cpu0_ns: int | None = None  # CPU time on receipt of the first own state
        self._cpu_last_ns = 0  # and of the newest
        self.own_states = 0  # own states accepted
        self.resolves = 0
        self._state_keys: dict[str, str] = {}
        self._lock = threading.Lock()
        self._state_dec = Decoder(CarState, name=f"controller {cfg.car_id} states", logger=log)
        self._scen_dec = Decoder(ScenarioAnnouncement, name=f"controller {cfg.car_id} scenario", logger=log)
        self._world_dec = Decoder(WorldStates, name=f"controller {cfg.car_id} world states", logger=log)
        self.scenario: Scenario | None = None
        self._scenario_raw: bytes | None = None
        self.ctrl: SafetyController | None = None
        self.agent: ControlAgent | None = None
        self._others: dict[str, _Known] = {}
        self._own: _Known | None = None
        self._car_ids: frozenset[str] = frozenset()
        self._set_trust(TrustParams())
        self._scen_gate = SourceGate(SCENARIO_HOLD_NS, SCENARIO_MAX_SEQ_JUMP)
        self._drops: dict[str, int] = {KEY_MISMATCH: 0, UNKNOWN_CAR: 0}
        self._seq = 0
        self._last_stop_ns = 0
        self._last_status_ns = 0
        self.steps = 0
        self.infeasible = 0
        self.stale_stops = 0
        self.errors: deque[str] = deque(maxlen=32)  # scenario problems, newest last
        self._rejected_raw: bytes | None = None  # the last scenario refused (not parsed and logged again)
        self._cmd_publisher = ""
        self._cmd_key = keys.car_cmd(cfg.car_id)  # (validated once, not per command)
        self._subs: list[Subscription] = []
        # neighbours="world": the own key's subscription while the own state comes on it, and whether (and
        # when, monotonic ns) the WorldStates last carried it
        self._own_sub: Subscription | None = None
        self._own_from_world = False
        self._own_world_mono_ns = 0
        self._token: LivelinessToken | None = None
        self._started = False
        self.last_result: ControlResult | None = None
        self.wake = threading.Event()  # set when a tick is due sooner than the last next_tick_s said
        self._before_alive = before_alive
        self._world_quiet_since_ns: int | None = None  # monotonic: own states but no WorldStates since then
        self._world_silence_warned = False

    # --------------------------------------------------------------------------------------- lifecycle
    def start(self) -> None:
        from services.controller import kernels

        kernels.warm_up()  # before the liveliness token: the sim waits for it, so the first step is not late
        self._cmd_publisher = self.bus.publisher_id(self._cmd_key)
        self._subs.append(self.bus.subscribe(keys.world_scenario(), self._on_scenario))
        if self.cfg.neighbours == "world":
            self._own_sub = self.bus.subscribe(keys.car_state(self.cfg.car_id), self._on_state)
            self._subs.append(self.bus.subscribe(keys.world_states(), self._on_world))
        else:
            self._subs.append(self.bus.subscribe(keys.all_car_states(), self._on_state))
        self._started = True
        if self.ctrl is not None:
            self._declare_alive()

    def _declare_alive(self) -> None:
        """The liveliness token, once (started, not closed, a scenario with this car accepted)."""
        with self._lock:
            if self._token is None and self._started:
                self._token = self.bus.declare_liveliness(keys.controller_liveliness(self.cfg.car_id))

    def close(self) -> None:
        with self._lock:
            self._started = False
            own_sub, self._own_sub = self._own_sub, None
        for s in [*self._subs, *([own_sub] if own_sub is not None else [])]:
            s.close()
        self._subs.clear()
        with self._lock:
            token, self._token = self._token, None
        if token is not None:
            token.undeclare()

    def _set_trust(self, trust: TrustParams) -> None:
        """Fresh guards for these bounds (called with the lock held, or before start)."""
        self.trust = trust
        self._guard = StampGuard(trust)
        self._own_gate = SourceGate(int(self.cfg.stale_state_ms * 1e6), trust.max_seq_jump)
        self._nb_gates: dict[str, SourceGate] = {}
        self._world_gate = SourceGate(int(self.cfg.neighbour_stale_ms * 1e6), trust.max_seq_jump)

    @property
    def counters(self) -> dict[str, int]:
        """Every dropped message by reason, and ``resyncs`` (sources whose clock step was absorbed)."""
        with self._lock:
            out = dict(self._drops)
            gates = [self._own_gate, self._scen_gate, self._world_gate, *self._nb_gates.values()]
            for v in DROP_VERDICTS:
                out[str(v)] = self._guard.counts.get(v, 0) + sum(g.counts[v] for g in gates)
            out["resyncs"] = self._guard.resyncs
        for dec in (self._state_dec, self._scen_dec, self._world_dec):
            for reason, n in dec.dropped.items():
                out[reason] = out.get(reason, 0) + n
        return out

    @property
    def dropped(self) -> int:
        """Messages dropped so far, all reasons."""
        return sum(n for k, n in self.counters.items() if k != "resyncs")

    # ----------------------------------------------------------------------------------------- inputs
    def _on_scenario(self, key: str, payload: bytes) -> None:
        msg = self._scen_dec.decode(payload)
        if msg is None:
            return
        with self._lock:
            verdict = self._scen_gate.admit(msg.publisher_id, msg.seq, self.clock.monotonic_ns())
        if verdict is not Verdict.OK or msg.scenario_json in (self._scenario_raw, self._rejected_raw):
            return
        try:
            sc = from_json(msg.scenario_json)
        except ConfigError as exc:
            self._rejected_raw = msg.scenario_json
            self.errors.append(clip(str(exc)))
            log.error("scenario rejected: %s", self.errors[-1])
            return
        car = next((c for c in sc.cars if c.id == self.cfg.car_id), None)
        if car is None:
            self._rejected_raw = msg.scenario_json
            self.errors.append(f"car '{self.cfg.car_id}' is not in scenario '{clip(sc.name, 80)}'")
            log.error("%s", self.errors[-1])
            return
        track = build_track(sc.track)
        plans: dict[tuple[Any, ...], Any] = {}  # the warm-up's controller reuses the real one's plan (~25 ms)

        def make() -> SafetyController:
            return SafetyController(
                track,
                car,
                sc.vehicle,
                sc.controller,
                place_obstacles(track, sc.obstacles),
                max_neighbours=len(sc.cars) - 1,
                dynamics=car_dynamics(sc.vehicle, sc.sim),
                plans=plans,
            )

        ctrl = make()

        def agent_of(c: SafetyController) -> ControlAgent:
            return ControlAgent(
                c,
                predict=self.cfg.predict,
                cmd_latency_ns=int(self.cfg.cmd_latency_ms * 1e6),
                control_period_ns=int(self.cfg.control_period_ms * 1e6),
            )

        agent = agent_of(ctrl)
        warm_compiled_step(agent_of(make()), car.id, car.start_s_frac * track.length_m)
        with self._lock:
            self.scenario, self._scenario_raw, self.ctrl, self.agent = sc, msg.scenario_json, ctrl, agent
            self._car_ids = frozenset(c.id for c in sc.cars)
            self._others = {k: v for k, v in self._others.items() if k in self._car_ids}
            if sc.trust != self.trust:
                self._set_trust(sc.trust)
        if self._before_alive is not None:
            self._before_alive()
        self._declare_alive()
        self.wake.set()  # stale stops are due from now on
        log.info("car %s: scenario '%s' (%s)", self.cfg.car_id, sc.name, sc.controller.mode)

    def _on_state(self, key: str, payload: bytes) -> None:
        if self._own_from_world:
            return  # (the own key, a copy of what the WorldStates brought, until its subscription is closed)
        st = self._state_dec.decode(payload)
        if st is None:
            return
        t_recv = self.clock.now_ns()
        mono = self.clock.monotonic_ns()
        # the subscription gives state keys only: the key is right when it is this car id's state key
        expected = self._state_keys.get(st.car_id)
        if expected is None:
            expected = keys.car_state(st.car_id)
            if len(self._state_keys) < MAX_CACHED_KEYS:  # hostile ids must not grow memory
                self._state_keys[st.car_id] = expected
        key_ok = key == expected
        own = st.car_id == self.cfg.car_id
        with self._lock:
            if not key_ok:
                self._drops[KEY_MISMATCH] += 1
                return
            if not own and st.car_id not in self._car_ids:
                self._drops[UNKNOWN_CAR] += 1  # also before the scenario: neighbours come 100 times a second
                return
            judged = self._guard.check(_clock_source(st.publisher_id), st.t_acquired_ns, t_recv, mono)
            if judged.resynced:
                log.warning(
                    "car %s: states from %s: its clock stepped; re-synchronised (offset %.3f s)",
                    st.car_id,
                    st.publisher_id or "an unnamed publisher",
                    self._guard.offset_ns(_clock_source(st.publisher_id)) / 1e9,
                )
            if judged.verdict is not Verdict.OK:
                return
            if own:
                self._take_own(st, t_recv, mono, judged.t_local_ns)
                return
            gate = self._nb_gates.get(st.car_id)
            if gate is None:
                gate = SourceGate(int(self.cfg.neighbour_stale_ms * 1e6), self.trust.max_seq_jump)
                self._nb_gates[st.car_id] = gate
            if gate.admit(st.publisher_id, st.seq, mono) is not Verdict.OK:
                return
            self._others[st.car_id] = _Known(st, t_recv, mono, judged.t_local_ns)

    def _take_own(self, st: CarState, t_recv: int, mono: int, t_local_ns: int) -> bool:
        """An own state whose stamp was judged believable (lock held): through the own source gate, then solve.
        Returns whether it was admitted."""
        gate = self._own_gate
        takeovers = gate.takeovers
        if gate.admit(st.publisher_id, st.seq, mono) is not Verdict.OK:
            return False
        known = _Known(st, t_recv, mono, t_local_ns)
        self._own = known
        self.own_states += 1
        if self._world_quiet_since_ns is None:
            self._world_quiet_since_ns = mono
        self._cpu_last_ns = self._cpu_clock()
        if self._cpu0_ns is None:
            self._cpu0_ns = self._cpu_last_ns
        self._solve(known, replace=gate.takeovers != takeovers)
        return True

    def _on_world(self, key: str, payload: bytes) -> None:
        """The other cars' states of one sample (``neighbours="world"``). The message follows one publisher at a
        time with its own sequence (a forged, replayed or second source is dropped); each state in it is
        judged like a state on its own key (a car of the scenario, a believable stamp on the sender's clock).
        This car's own entry, judged the same way and then through the own state's gate (the sequence of its
        publisher, as on the own key), is solved on once the others are in: the step sees this sample's
        neighbours."""
        msg = self._world_dec.decode(payload)
        if msg is None:
            return
        t_recv = self.clock.now_ns()
        mono = self.clock.monotonic_ns()
        source = _clock_source(msg.publisher_id)
        with self._lock:
            if self._world_gate.admit(msg.publisher_id, msg.seq, mono) is not Verdict.OK:
                return
            self._world_quiet_since_ns, self._world_silence_warned = mono, False
            mine: tuple[CarState, int] | None = None
            # The states of one sample share their stamp: the sender's clock is judged once per distinct stamp
            # of the message (one reading of it), and a state with the stamp just judged takes that verdict (a
            # dropped one still counted).
            stamp: int | None = None
            judged: Judged | None = None
            for st in msg.states:
                if st.car_id not in self._car_ids and st.car_id != self.cfg.car_id:
                    self._drops[UNKNOWN_CAR] += 1
                    continue
                if judged is None or st.t_acquired_ns != stamp:
                    stamp = st.t_acquired_ns
                    judged = self._guard.check(source, stamp, t_recv, mono)
                    if judged.resynced:
                        log.warning(
                            "car %s: world states from %s: its clock stepped; re-synchronised (offset %.3f s)",
                            self.cfg.car_id,
                            msg.publisher_id or "an unnamed publisher",
                            self._guard.offset_ns(source) / 1e9,
                        )
                elif judged.verdict is not Verdict.OK:
                    self._guard.counts[judged.verdict] += 1
                if judged.verdict is not Verdict.OK:
                    continue
                if st.car_id == self.cfg.car_id:
                    mine = (st, judged.t_local_ns)
                else:
                    self._others[st.car_id] = _Known(st, t_recv, mono, judged.t_local_ns)
            if mine is not None and self._take_own(mine[0], t_recv, mono, mine[1]):
                self._own_world_mono_ns = mono
                if not self._own_from_world:
                    self._own_from_world = True
                    self.wake.set()  # tick closes the own key's subscription

    def _own_source(self) -> None:
        """neighbours="world": close the own key's subscription once the WorldStates carry the own state; open
        it again after OWN_FROM_WORLD_FALLBACK_S without them (a source that stopped sending WorldStates, or no
        longer lists this car). Outside the lock: a subscription closes after its running callbacks."""
        if self.cfg.neighbours != "world" or not self._started:
            return
        closing: Subscription | None = None
        with self._lock:
            quiet_ns = self.clock.monotonic_ns() - self._own_world_mono_ns
            if self._own_from_world and quiet_ns > OWN_FROM_WORLD_FALLBACK_S * 1e9:
                self._own_from_world = False
                log.info("car %s: own state from its key again (no WorldStates carry it)", self.cfg.car_id)
            if self._own_from_world:
                closing, self._own_sub = self._own_sub, None
            opening = not self._own_from_world and self._own_sub is None
        if closing is not None:
            closing.close()
        if opening:
            sub = self.bus.subscribe(keys.car_state(self.cfg.car_id), self._on_state)
            with self._lock:
                kept = self._started and self._own_sub is None
                if kept:
                    self._own_sub = sub
            if not kept:  # (closed meanwhile, or opened by another tick)
                sub.close()

    # ------------------------------------------------------------------------------------------- solve
    def cpu_ms_per_state(self) -> float | None:
        """CPU time of this process between the receipts of the first and the newest own state, per state
        interval [ms] (whatever the process did meanwhile: neighbours, ticks, status); None before two."""
        if self._cpu0_ns is None or self.own_states < 2:
            return None
        return max(self._cpu_last_ns - self._cpu0_ns, 0) / 1e6 / (self.own_states - 1)

    def _resolve_helps(self) -> bool:
        """Whether states come slowly enough for a re-solve between them to help (``ControlAgent.resolve_helps``)."""
        return self.agent is not None and self.agent.resolve_helps()

    def _solve(self, known: _Known, *, replace: bool = False, resolve: bool = False) -> None:
        """Compute and publish the command for a fresh own state, or (``resolve``) again for the held one
        predicted forward (called with the lock held)."""
        cfg = self.cfg
        st, t_recv = known.state, known.t_received_ns
        if self.ctrl is None or self.agent is None:
            self._publish_stop(known, t_recv, "no_scenario")
            return
        if known.age_ns(self.clock.monotonic_ns()) / 1e6 > cfg.stale_state_ms:
            self.stale_stops += 1
            self._publish_stop(known, t_recv, "stale_stop")
            return
        agent = self.agent
        agent.accept(_sample(st, known.t_local_ns), replace=replace)
        t0 = self.clock.now_ns()
        mono0 = self.clock.monotonic_ns()
        others = [
            _sample(k.state, k.t_local_ns)
            for k in self._others.values()
            if k.age_ns(mono0) / 1e6 <= cfg.neighbour_stale_ms
        ]
        res = agent.solve(t0, others)
        t1 = self.clock.now_ns()
        self.steps += 1
        solved = res.status == "solved"
        if not solved:
            self.infeasible += 1
        self._seq += 1
        h_min = res.h_min
        t_pub = self.clock.now_ns()
        cmd = CarCommand(
            car_id=cfg.car_id,
            seq=self._seq,
            state_seq=st.seq,
            v_mps=res.v_mps,
            omega_radps=res.omega_radps,
            delta_rad=res.delta_rad,
            stop=not solved,
            status=res.status,
            t_state_acquired_ns=known.t_local_ns,
            t_state_processed_ns=known.t_processed_local_ns(),
            t_received_ns=t_recv,
            t_solve_start_ns=t0,
            t_solve_end_ns=t1,
            t_published_ns=t_pub,
            v_nom_mps=res.v_nom_mps,
            omega_nom_radps=res.omega_nom_radps,
            h_min=h_min if math.isfinite(h_min) else None,
            slack=res.slack,
            active_xy=self.ctrl.active_circles(res) if res.active.any() else (),
            barriers=_barriers(res),
            t_state_frame_ns=st.t_frame_ready_ns,
            publisher_id=self._cmd_publisher,
            resolve=resolve,
        )
        self.bus.publish(self._cmd_key, encode(cmd))
        self.resolves += resolve
        agent.record(t_pub, res)
        self.last_result = res
        if not resolve and self._resolve_helps():
            self.wake.set()  # the re-solve of this state is due in control_period_ms

    def _publish_stop(self, known: _Known | None, t_recv: int, status: str) -> None:
        now = self.clock.now_ns()
        st = known.state if known is not None else None
        self._seq += 1
        cmd = CarCommand(
            car_id=self.cfg.car_id,
            seq=self._seq,
            state_seq=st.seq if st else 0,
            v_mps=0.0,
            omega_radps=0.0,
            delta_rad=0.0,
            stop=True,
            status=status,
            t_state_acquired_ns=known.t_local_ns if known else now,
            t_state_processed_ns=known.t_processed_local_ns() if known else now,
            t_received_ns=t_recv,
            t_solve_start_ns=now,
            t_solve_end_ns=now,
            t_published_ns=now,
            publisher_id=self._cmd_publisher,
        )
        self.bus.publish(self._cmd_key, encode(cmd))
        if self.agent is not None:
            self.agent.record_stop(now)
        self._last_stop_ns = now

    # -------------------------------------------------------------------------------------------- tick
    def tick(self) -> None:
        """Stale-state watchdog, the own state's source, status; call every few milliseconds."""
        self._own_source()
        now = self.clock.now_ns()
        with self._lock:
            own = self._own
            age_ms = math.inf if own is None else own.age_ns(self.clock.monotonic_ns()) / 1e6
            if self.ctrl is not None and age_ms > self.cfg.stale_state_ms:
                if (now - self._last_stop_ns) / 1e6 >= self.cfg.stop_period_ms:
                    self.stale_stops += 1
                    self._publish_stop(own, now, "stale_stop")
            elif self.ctrl is not None and own is not None and self.agent is not None and self.agent.due(now):
                # States arrive slower than the control rate (a 30 fps camera): solve again from the same
                # state predicted to now with the commands sent since, so the car is not driven open-loop
                # for a whole frame.
                self._solve(own, resolve=True)
        if (now - self._last_status_ns) / 1e9 >= self.cfg.status_period_s:
            self._last_status_ns = now
            self._check_world_states()
            st = ControllerStatus(
                car_id=self.cfg.car_id,
                alive=True,
                steps=self.steps,
                infeasible=self.infeasible,
                stale_stops=self.stale_stops,
                dropped_messages=self.dropped,
                t_published_ns=now,
                counters=self.counters,
                own_states=self.own_states,
                cpu_ms_per_state=self.cpu_ms_per_state(),
            )
            self.bus.publish(keys.car_status(self.cfg.car_id), encode(st))

    def _check_world_states(self) -> None:
        """Warn once per silence when own states come but no WorldStates has for WORLD_SILENCE_WARN_S while the
        scenario has other cars: with ``neighbours="world"`` they are then invisible to the car barriers (a state
        source that publishes only the cars' own keys needs ``--neighbours cars``)."""
        sc, since = self.scenario, self._world_quiet_since_ns
        if self.cfg.neighbours != "world" or sc is None or len(sc.cars) < 2 or since is None:
            return
        quiet_s = (self.clock.monotonic_ns() - since) / 1e9
        if quiet_s >= WORLD_SILENCE_WARN_S and not self._world_silence_warned:
            self._world_silence_warned = True
            log.warning(
                "car %s: no other car's state on %s for %.1f s while own states come: the other cars are not "
                "seen; does the state source publish them there (else run with --neighbours cars)?",
                self.cfg.car_id,
                keys.world_states(),
                quiet_s,
            )

    def next_tick_s(self, max_s: float, min_s: float = 0.001) -> float:
        """How long a caller may wait before :meth:`tick` has something to do [s], within [min_s, max_s]: the
        own state turning stale, the next repeated stop, a re-solve between slow states, the status."""
        cfg = self.cfg
        now, mono = self.clock.now_ns(), self.clock.monotonic_ns()
        waits_ns = [self._last_status_ns + cfg.status_period_s * 1e9 - now]
        with self._lock:
            if self._own_from_world:  # closing the own key's subscription, or the fallback deadline
                waits_ns.append(
                    0
                    if self._own_sub is not None
                    else self._own_world_mono_ns + OWN_FROM_WORLD_FALLBACK_S * 1e9 - mono + 1
                )
            agent = self.agent
            if self.ctrl is not None and agent is not None:
                stale_ns = cfg.stale_state_ms * 1e6
                age_ns = math.inf if self._own is None else self._own.age_ns(mono)
                if age_ns > stale_ns:
                    waits_ns.append(self._last_stop_ns + cfg.stop_period_ms * 1e6 - now)
                else:
                    waits_ns.append(stale_ns - age_ns + 1)  # tick stops on an age strictly above the bound
                    if (
                        agent.predict
                        and agent.control_period_ns > 0
                        and agent.last_solve_ns is not None
                        and self._resolve_helps()
                    ):
                        waits_ns.append(agent.last_solve_ns + agent.control_period_ns - now)
        return min(max(min(waits_ns) / 1e9, min_s), max_s)


def warm_compiled_step(agent: ControlAgent, car_id: str, s_m: float) -> None:
    """Run a throwaway agent of the scenario (prediction and step) through a few states near station ``s_m``
    [m], alone and with a neighbour close ahead at speed: numba loads a compiled function's code for the
    argument types of its first call, so without this the first real steps each take 5-40 ms, and with twenty
    controllers on two cores the cars' watchdogs brake before the first commands come."""
    tr = agent.ctrl.track
    t_ns = 10**9
    for k, (ds_m, v_mps, ahead_m) in enumerate(((0.0, 0.0, None), (0.1, 0.4, 0.3), (0.2, 0.8, 0.15), (0.3, 0.8, None))):
        x, y, th = tr.station((s_m + ds_m) % tr.length_m)
        t_ns += 10_000_000
        agent.accept(StateSample(car_id, k + 1, x, y, th, v_mps, 0.0, t_ns))
        others = []
        if ahead_m is not None:
            nx, ny = x + ahead_m * math.cos(th), y + ahead_m * math.sin(th)
            others.append(StateSample(car_id + "-warm", k + 1, nx, ny, th, 0.0, 0.0, t_ns))
        agent.record(t_ns + 1_000_000, agent.solve(t_ns + 1_000_000, others))


def _barriers(res: ControlResult) -> tuple[tuple[BarrierKind, float], ...]:
    """(kind, h) of every QP row with a finite value, at most MAX_BARRIER_ROWS (for the Rerun plots). On plain
    lists: this runs on every command, and numpy scalars one by one cost three times as much."""
    names = cast(tuple[BarrierKind, ...], KIND_NAMES)
    rows = [(names[k], h) for k, h in zip(res.kinds.tolist(), res.h.tolist(), strict=True) if math.isfinite(h)]
    return tuple(rows[:MAX_BARRIER_ROWS])


def _sample(st: CarState, t_acquired_ns: int) -> StateSample:
    """The agent's view of a state, acquired at ``t_acquired_ns`` on this process's wall clock."""
    return StateSample(st.car_id, st.seq, st.x_m, st.y_m, st.theta_rad, st.v_mps, st.omega_radps, t_acquired_ns)


def run_controller(
    bus: Bus, cfg: ControllerServiceConfig, stop: threading.Event, max_tick_s: float = 0.25
) -> ControllerNode:
    """Attach a node to ``bus`` and tick it when something is due (:meth:`ControllerNode.next_tick_s`: a stale
    stop on time to the millisecond, the status) and at least every ``max_tick_s``, until ``stop`` is set (seen
    within ``max_tick_s``); returns the node (closed). A callback that makes something due sooner (a scenario
    accepted, a solve that a re-solve will follow) wakes the loop (``ControllerNode.wake``), so this thread does
    not wake 100 times a second for nothing: with twenty controllers on two cores every wake-up is CPU the
    solves lack. With states every 20 ms the stale-stop deadline (``stale_state_ms`` after the newest) is what
    wakes it, about ten times a second; a 50 ms cap made that twenty, each costing 0.1-0.2 ms of CPU on a
    wake-up with cold caches."""
    node = ControllerNode(bus, cfg, before_alive=freeze_heap)
    node.start()
    try:
        while not stop.is_set():
            node.wake.wait(node.next_tick_s(max_tick_s))
            node.wake.clear()
            if stop.is_set():
                break
            node.tick()
    finally:
        node.close()
    return node
