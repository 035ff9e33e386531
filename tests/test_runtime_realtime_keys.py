"""The real-time summary's on-time fraction and controller CPU per state, and re-solves between states only
when they help (their commands marked, so they neither count as answers nor as late)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import msgspec
import pytest

from common import keys
from common.bus import Bus, InMemoryHub
from common.config import load_scenario, to_json
from common.latency import LatencyTable, OnTimeCycles
from common.messages import CarCommand, CarState, Decoder, ScenarioAnnouncement, TimingRecord, encode
from common.timing import ManualClock
from services.controller.service import ControllerNode, ControllerServiceConfig
from services.sim.runtime import SimNode

DT_NS = 10_000_000


class ScriptedController:
    """A stand-in controller: answers each state of ``car_id`` at once or ``delay_steps(seq)`` sim steps later
    (None: never), first sending a command marked as a re-solve for it at once if ``resolve_first(seq)``. The
    sim applies the newest command of a car per step, so the rules below send at most one per step."""

    def __init__(
        self,
        bus: Bus,
        clock: ManualClock,
        car_id: str,
        delay_steps: Callable[[int], int | None],
        resolve_first: Callable[[int], bool],
    ) -> None:
        self.bus, self.clock, self.car_id, self.delay_steps = bus, clock, car_id, delay_steps
        self.resolve_first = resolve_first
        self.key = keys.car_cmd(car_id)
        self.pid = bus.publisher_id(self.key)
        self.seq = 0
        self.due: list[tuple[int, int]] = []  # (step countdown, state seq)
        self.dec = Decoder(CarState)
        self.acquired: dict[int, int] = {}
        bus.subscribe(keys.car_state(car_id), self._on_state)

    def _send(self, state_seq: int, *, resolve: bool = False) -> None:
        now = self.clock.now_ns()
        self.seq += 1
        cmd = CarCommand(
            car_id=self.car_id,
            seq=self.seq,
            state_seq=state_seq,
            v_mps=0.1,
            omega_radps=0.0,
            delta_rad=0.0,
            stop=False,
            status="solved",
            t_state_acquired_ns=self.acquired[state_seq],
            t_state_processed_ns=self.acquired[state_seq],
            t_received_ns=now,
            t_solve_start_ns=now,
            t_solve_end_ns=now,
            t_published_ns=now,
            publisher_id=self.pid,
            resolve=resolve,
        )
        self.bus.publish(self.key, encode(cmd))

    def _on_state(self, key: str, payload: bytes) -> None:
        st = self.dec.decode(payload)
        assert st is not None
        self.acquired[st.seq] = st.t_acquired_ns
        if self.resolve_first(st.seq):
            self._send(st.seq, resolve=True)
        d = self.delay_steps(st.seq)
        if d == 0:
            self._send(st.seq)
        elif d is not None:
            self.due.append((d, st.seq))

    def tick(self) -> None:
        """Once per sim step, before it: answer the states whose delay ran out."""
        keep = []
        for d, seq in self.due:
            if d <= 1:
                self._send(seq)
            else:
                keep.append((d - 1, seq))
        self.due = keep


def run_scripted(
    delay_steps: Callable[[int], int | None], steps: int = 200, resolve_first: Callable[[int], bool] = lambda s: False
):
    """SimNode on ``lab`` (one car) with a scripted controller; returns (summary, what the bus showed):
    the publication time of each state and the applied time of each command's timing record."""
    sc = load_scenario("lab", ["sim.cmd_latency_ms=0", "sim.state_delay_ms=0", "sim.stop_when_done=false"])
    hub, clock = InMemoryHub(), ManualClock()
    sim = SimNode(hub.bus("sim"), sc, clock)
    ctrl = ScriptedController(hub.bus("ctrl"), clock, "car1", delay_steps, resolve_first)
    watch = hub.bus("watch")
    published: dict[int, int] = {}
    timings: list[TimingRecord] = []
    sdec, tdec = Decoder(CarState), Decoder(TimingRecord)
    watch.subscribe(keys.car_state("car1"), lambda k, p: published.setdefault(sdec.decode(p).seq, clock.now_ns()))
    watch.subscribe(keys.car_timing("car1"), lambda k, p: timings.append(tdec.decode(p)))
    sim.start()
    for _ in range(steps):
        ctrl.tick()
        sim.step()
        clock.advance_ns(int(sc.sim.dt_s * 1e9))
    summary = sim.summary()
    # none was overwritten in the car's mailbox by a newer one (the last may still wait in it)
    assert summary["cars"]["car1"]["commands_applied"] >= ctrl.seq - 1
    return summary, published, timings, int(sc.sim.dt_s * 1e9)


def independent_fraction(published: dict[int, int], timings: list[TimingRecord], dt_ns: int, last_ns: int) -> float:
    """The same measure from the bus: first non-re-solve answer per state within dt of its publication;
    states published in the last 3 dt and unanswered are not counted."""
    first: dict[int, int] = {}
    for r in timings:
        if not r.resolve:
            first.setdefault(r.state_seq, r.t_cmd_applied_ns)
    on_time = decided = 0
    for seq, t in published.items():
        if seq in first:
            decided += 1
            on_time += first[seq] - t <= dt_ns
        elif t + 3 * dt_ns < last_ns:
            decided += 1
    return on_time / decided


@pytest.mark.parametrize(
    ("rule", "want"),
    [
        # of 8, one answered two steps late, the next never (the late answer takes its step)
        (lambda seq: {0: 2, 1: None}.get(seq % 8, 0), 0.75),
        (lambda seq: 1 if seq % 2 == 0 else 0, 1.0),  # one step exactly is within one step
        (lambda seq: None if seq % 5 == 0 else 0, 0.8),  # every 5th never answered
        (lambda seq: 3 if seq % 3 == 0 else None, 0.0),
    ],
)
def test_on_time_fraction_counts_the_late_share(rule, want) -> None:
    summary, published, timings, dt_ns = run_scripted(rule)
    f = summary["on_time_fraction"]
    assert len(published) > 150
    assert f == pytest.approx(want, abs=0.02)
    last_ns = max(published.values()) + dt_ns
    assert f == pytest.approx(independent_fraction(published, timings, dt_ns, last_ns), abs=1e-9)


def test_resolves_are_not_answers() -> None:
    """Every third state gets an immediate command marked as a re-solve, then its answer three steps late
    (the two states between: none): all late, though a command for each was applied at once."""
    marked, _, timings, _ = run_scripted(lambda seq: 3 if seq % 3 == 0 else None, resolve_first=lambda s: s % 3 == 0)
    assert marked["on_time_fraction"] == pytest.approx(0.0, abs=0.02)
    assert sum(r.resolve for r in timings) > 60 and sum(not r.resolve for r in timings) > 60  # both applied
    # the latency table counts one loop per answered state, the late answer (three steps)
    assert marked["latency"]["total loop"]["median_ms"] == pytest.approx(30.0, abs=0.1)


def test_on_time_cycles_bookkeeping() -> None:
    c = OnTimeCycles(DT_NS)
    c.published("a", 1, 0)
    c.published("a", 2, DT_NS)
    c.answered("a", 1, DT_NS)  # exactly one deadline: on time
    c.answered("a", 1, 0)  # a second answer to the same state is ignored
    c.answered("a", 7, 0)  # a state never published here is ignored
    assert c.counts(DT_NS) == (1, 1)  # state 2 is still undecided
    assert c.counts(DT_NS + 3 * DT_NS + 1) == (1, 2)  # unanswered after 3 deadlines: late
    c.answered("a", 2, 10 * DT_NS)  # too late to change anything
    assert c.fraction(100 * DT_NS) == 0.5
    assert OnTimeCycles(DT_NS).fraction(0) is None
    with pytest.raises(ValueError):
        OnTimeCycles(0)


# ------------------------------------------------------------------------------------------ controller CPU
def _lab_node(hub: InMemoryHub, clock: ManualClock, control_period_ms: float = 15.0, **kw) -> ControllerNode:
    sc = load_scenario("lab")
    node = ControllerNode(
        hub.bus("ctrl"), ControllerServiceConfig("car1", control_period_ms=control_period_ms), clock, **kw
    )
    node.start()
    hub.bus("scen").publish(
        keys.world_scenario(), encode(ScenarioAnnouncement(scenario_json=to_json(sc), t_published_ns=clock.now_ns()))
    )
    assert node.ctrl is not None
    return node


def _feed(hub: InMemoryHub, clock: ManualClock, node: ControllerNode, n: int, period_ns: int, tick_ns: int = 1_000_000):
    """``n`` states of car1 creeping along the first straight, one per ``period_ns``, ticking every ``tick_ns``."""
    bus = hub.bus("feeder")
    for k in range(1, n + 1):
        t = clock.now_ns()
        st = CarState(car_id="car1", seq=k, x_m=0.2 + 0.001 * k, y_m=0.0, theta_rad=0.0, v_mps=0.2, omega_radps=0.0,
                      t_acquired_ns=t, t_processed_ns=t, source="sim")  # fmt: skip
        bus.publish(keys.car_state("car1"), encode(st))
        for _ in range(period_ns // tick_ns):
            clock.advance_ns(tick_ns)
            node.tick()


def test_cpu_per_state_from_an_injected_cpu_clock_reaches_the_summary() -> None:
    """A CPU clock that moves 0.3 ms per own state: 0.3 ms per state in the status and in the sim summary."""
    sc = load_scenario("follow")
    hub, clock = InMemoryHub(), ManualClock()
    sim = SimNode(hub.bus("sim"), sc, clock)
    cpu = {c.id: 0 for c in sc.cars}
    nodes = []
    for c in sc.cars:

        def cpu_clock(cid=c.id) -> int:
            cpu[cid] += 300_000 if cid == "leader" else 700_000
            return cpu[cid]

        nodes.append(ControllerNode(hub.bus(c.id), ControllerServiceConfig(c.id), clock, cpu_clock=cpu_clock))
    for n in nodes:
        n.start()
    sim.start()
    for _ in range(150):
        sim.step()
        for n in nodes:
            n.tick()
        clock.advance(sc.sim.dt_s)
    cars = sim.summary()["cars"]
    assert cars["leader"]["controller_cpu_ms_per_state"] == pytest.approx(0.3, rel=1e-9)
    assert cars["follower"]["controller_cpu_ms_per_state"] == pytest.approx(0.7, rel=1e-9)
    assert all(n.own_states > 100 for n in nodes)


def test_cpu_per_state_is_this_process_cpu_time() -> None:
    """With the real process CPU clock: positive, finite, and at most the CPU this process spent feeding and
    solving the states (most of which is the controller's)."""
    hub, clock = InMemoryHub(), ManualClock()
    node = _lab_node(hub, clock)
    cpu0 = time.process_time_ns()
    _feed(hub, clock, node, 60, DT_NS)
    spent_ms = (time.process_time_ns() - cpu0) / 1e6
    v = node.cpu_ms_per_state()
    assert v is not None and math.isfinite(v) and v > 0
    assert v * (node.own_states - 1) <= spent_ms + 1e-6
    assert v * (node.own_states - 1) >= 0.3 * spent_ms  # the step dominates the test's own feeding


# ------------------------------------------------------------------------------------- re-solves between
@pytest.mark.parametrize(
    ("period_ms", "expect_resolves"), [(10, False), (20, False), (25, False), (40, True), (100, True)]
)
def test_resolves_only_when_states_are_slow(period_ms: int, expect_resolves: bool) -> None:
    hub, clock = InMemoryHub(), ManualClock()
    cmds: list[CarCommand] = []
    dec = Decoder(CarCommand)
    hub.bus("watch").subscribe(keys.car_cmd("car1"), lambda k, p: cmds.append(dec.decode(p)))
    node = _lab_node(hub, clock, control_period_ms=15.0)
    _feed(hub, clock, node, 20, period_ms * 1_000_000)
    answers = [c for c in cmds if not c.resolve]
    resolves = [c for c in cmds if c.resolve]
    assert [c.state_seq for c in answers] == list(range(1, 21))  # one answer per state, in order
    assert bool(resolves) is expect_resolves
    assert node.resolves == len(resolves)
    if expect_resolves:
        # at most one per control period between states, after the state period is known (two states)
        assert len(resolves) <= 19 * (period_ms // 15)
        acquired = {c.state_seq: c.t_state_acquired_ns for c in answers}
        for r in resolves:
            # computed from the newest state, predicted forward to its own solve start
            assert r.t_state_acquired_ns == acquired[r.state_seq]
            assert r.t_solve_start_ns - r.t_state_acquired_ns >= 15_000_000
            newer = [c for c in answers if c.t_published_ns <= r.t_published_ns]
            assert r.state_seq == newer[-1].state_seq
        # the latency table counts the answers only
        table = LatencyTable()
        for c in cmds:
            table.add(
                TimingRecord.from_command(c, t_cmd_received_ns=c.t_published_ns, t_cmd_applied_ns=c.t_published_ns)
            )
        assert table.summary()["total loop"]["n"] == 20
        assert table.cars["car1"].resolves == len(resolves)
        assert table.summary()["total loop"]["p99_ms"] < 1.0


@pytest.mark.parametrize(
    ("period_ms", "expect_resolves"), [(10, False), (20, False), (25, False), (40, True), (100, True)]
)
def test_the_inprocess_simulator_resolves_when_the_service_does(period_ms: int, expect_resolves: bool) -> None:
    """The in-process loop asks the same agent (ControlAgent.due, with its state-period gate) as the service
    above: with a 15 ms control period neither re-solves at 25 ms states (on the sim's 10 ms steps the
    samples come 20 or 30 ms apart, and a loop without the gate solved again 20 ms after each), both do at
    40 ms."""
    from services.sim.core import CONTROL_PERIOD_MS, simulate

    assert CONTROL_PERIOD_MS == 15.0  # the service test's control period
    res = simulate(load_scenario("lab", [f"sim.state_period_s={period_ms / 1000}"]), duration_s=2.0)
    car = res.summary["cars"]["car1"]
    assert not car["collided"] and car["stop_commands"] == 0
    states = math.ceil(2000 / period_ms)  # samples taken in the run (no drops, no delay)
    commands = car["commands_applied"]
    if expect_resolves:
        assert commands >= 1.5 * states, (commands, states)
    else:
        assert states - 1 <= commands <= states + 1, (commands, states)


def test_resolve_flag_survives_old_decoders() -> None:
    """A command or timing record without the field (an older sender) decodes as an answer."""
    import msgspec

    c = CarCommand(car_id="a", seq=1, state_seq=1, v_mps=0, omega_radps=0, delta_rad=0, stop=False, status="solved",
                   t_state_acquired_ns=1, t_state_processed_ns=1, t_received_ns=1, t_solve_start_ns=1,
                   t_solve_end_ns=1, t_published_ns=1)  # fmt: skip
    raw = msgspec.msgpack.decode(encode(c))
    raw.pop("resolve", None)
    got = Decoder(CarCommand).decode(msgspec.msgpack.encode(raw))
    assert got is not None and got.resolve is False
    got = Decoder(CarCommand).decode(encode(msgspec.structs.replace(c, resolve=True)))
    assert got is not None and got.resolve is True
    assert TimingRecord.from_command(got, t_cmd_received_ns=2, t_cmd_applied_ns=3).resolve is True


# ------------------------------------------------------------------------------------- ticks when due
def _event_loop(node: ControllerNode, clock: ManualClock, hub: InMemoryHub, period_ms: int, n_states: int, end_ms: int):
    """Deliver ``n_states`` states every ``period_ms`` and tick the node only when it asks to, until ``end_ms``, as
    ``run_controller`` does: the next tick is asked for (next_tick_s) after each tick, and after a state only
    when the node set its ``wake`` event; returns the tick times [ms since start]."""
    bus = hub.bus("feeder")
    t0 = clock.now_ns()
    next_state, k, ticks = t0, 0, []
    next_tick = t0 + int(node.next_tick_s(0.05) * 1e9)
    while clock.now_ns() - t0 < end_ms * 1_000_000:
        t_state = next_state if k < n_states else math.inf
        t_next = min(t_state, next_tick)
        clock.advance_ns(int(t_next - clock.now_ns()))
        if t_next == t_state:
            k += 1
            t = clock.now_ns()
            st = CarState(car_id="car1", seq=k, x_m=0.2 + 0.001 * k, y_m=0.0, theta_rad=0.0, v_mps=0.2,
                          omega_radps=0.0, t_acquired_ns=t, t_processed_ns=t, source="sim")  # fmt: skip
            bus.publish(keys.car_state("car1"), encode(st))
            next_state += period_ms * 1_000_000
            if not node.wake.is_set():
                continue
        else:
            node.tick()
            ticks.append((clock.now_ns() - t0) / 1e6)
        node.wake.clear()
        next_tick = clock.now_ns() + int(node.next_tick_s(0.05) * 1e9)
    return ticks


def test_ticks_only_when_due_and_the_stale_stop_is_not_later() -> None:
    hub, clock = InMemoryHub(), ManualClock()
    cmds: list[CarCommand] = []
    dec = Decoder(CarCommand)
    hub.bus("watch").subscribe(keys.car_cmd("car1"), lambda k, p: cmds.append(dec.decode(p)))
    node = _lab_node(hub, clock)  # stale after 100 ms, stops repeated every 50 ms
    ticks = _event_loop(node, clock, hub, period_ms=10, n_states=100, end_ms=1400)
    # while states come every 10 ms: a tick every max 50 ms, not every 10 ms
    assert len([t for t in ticks if t < 990]) <= 990 / 50 + 2
    last_state_ms = 990
    stops = [c for c in cmds if c.status == "stale_stop"]
    # the first stale stop as soon as the last state is older than 100 ms, then one every 50 ms
    t0 = cmds[0].t_published_ns  # the first answer went out at the start
    stop_ms = [(c.t_published_ns - t0) / 1e6 for c in stops]
    assert stop_ms[0] == pytest.approx(last_state_ms + 100, abs=1.0)
    assert all(b - a == pytest.approx(50, abs=1.0) for a, b in zip(stop_ms, stop_ms[1:], strict=False))
    assert len([t for t in stop_ms if t < 1400]) == 7  # 1090, 1140, ..., 1390


def test_resolves_come_at_the_control_period_when_ticked_on_demand() -> None:
    hub, clock = InMemoryHub(), ManualClock()
    cmds: list[CarCommand] = []
    dec = Decoder(CarCommand)
    hub.bus("watch").subscribe(keys.car_cmd("car1"), lambda k, p: cmds.append(dec.decode(p)))
    node = _lab_node(hub, clock, control_period_ms=15.0)
    _event_loop(node, clock, hub, period_ms=50, n_states=20, end_ms=990)
    pub = [(c.t_published_ns, c.resolve) for c in cmds if c.status == "solved"]
    gaps = [(b[0] - a[0]) / 1e6 for a, b in zip(pub, pub[1:], strict=False) if b[1]]  # before each re-solve
    assert len(gaps) >= 30  # two or three per 50 ms state period once the period is known
    assert all(g == pytest.approx(15.0, abs=0.01) for g in gaps)


def test_on_time_cycles_start_at_the_perception_service_with_a_camera_in_the_loop() -> None:
    """states="truth": the sim publishes the true pose; a stand-in perception publishes the states (one step
    later), and the cycles start when it does. Every 5th state never answered: 0.8."""
    sc = load_scenario("lab", ["sim.cmd_latency_ms=0", "sim.stop_when_done=false"])
    hub, clock = InMemoryHub(), ManualClock()
    sim = SimNode(hub.bus("sim"), sc, clock, states="truth")
    cam = hub.bus("camera")
    pid, tdec = cam.publisher_id(keys.car_state("car1")), Decoder(CarState)
    held: list[CarState] = []
    cam.subscribe(keys.car_truth("car1"), lambda k, p: held.append(tdec.decode(p)))
    ctrl = ScriptedController(hub.bus("ctrl"), clock, "car1", lambda seq: None if seq % 5 == 0 else 0, lambda s: False)
    sim.start()
    seq = 0
    for _ in range(200):
        ctrl.tick()
        for st in held:  # the frame processed one step after it was taken
            seq += 1
            now = clock.now_ns()
            out = msgspec.structs.replace(st, seq=seq, t_processed_ns=now, source="camera", publisher_id=pid)
            cam.publish(keys.car_state("car1"), encode(out))
        held.clear()
        sim.step()
        clock.advance_ns(int(sc.sim.dt_s * 1e9))
    f = sim.summary()["on_time_fraction"]
    assert seq > 150
    assert f == pytest.approx(0.8, abs=0.02)


def test_the_scenario_announcer_ends_quietly_when_the_bus_closes_under_it() -> None:
    """While the sim waits for its controllers a thread serves the scenario; when the wait gives up with an
    error the bus closes under it: it must end, not print a traceback from its thread."""
    import threading

    from services.sim.realtime import _announce_until

    hub, clock = InMemoryHub(), ManualClock()
    bus = hub.bus("sim")
    node = SimNode(bus, load_scenario("lab"), clock)
    seen: list[bytes] = []
    hub.bus("watch").subscribe(keys.world_scenario(), lambda k, p: seen.append(p))
    node.announce()
    bus.close()
    errors: list[BaseException] = []
    previous = threading.excepthook
    threading.excepthook = lambda a: errors.append(a.exc_value)  # type: ignore[assignment,misc]
    try:
        t = threading.Thread(target=_announce_until, args=(node, threading.Event()))
        t.start()
        t.join(5.0)
    finally:
        threading.excepthook = previous
    assert not t.is_alive() and errors == [] and len(seen) == 1
