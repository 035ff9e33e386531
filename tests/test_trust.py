"""Trust on the bus without a network: the pure gate and guard (common.trust), the [trust] bounds, and the
controller, sim and bridge under attack on the in-memory bus with a manual clock."""

from __future__ import annotations

import logging
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import keys
from common.bus import InMemoryHub
from common.config import ConfigError, TrustParams, load_scenario, replace, to_json
from common.messages import (
    CarCommand,
    CarState,
    ControllerStatus,
    Decoder,
    ScenarioAnnouncement,
    ServiceStatus,
    WorldStates,
    encode,
)
from common.timing import ManualClock
from common.trust import MAX_SOURCES, SourceGate, StampGuard, Verdict
from services.controller.service import ControllerNode, ControllerServiceConfig
from services.sim.runtime import SimNode

MS = 1_000_000
YEAR_NS = 365 * 24 * 3600 * 10**9


# ---------------------------------------------------------------------------------------------------------
# SourceGate


def test_gate_follows_one_source_and_drops_replayed_forged_and_foreign() -> None:
    g = SourceGate(window_ns=200 * MS, max_seq_jump=1000)
    assert g.admit("real", 1, 0) is Verdict.OK
    assert g.admit("real", 2, 10 * MS) is Verdict.OK
    assert g.admit("real", 2, 20 * MS) is Verdict.REPLAYED
    assert g.admit("real", 1, 20 * MS) is Verdict.REPLAYED
    assert g.admit("real", 2 + 1001, 20 * MS) is Verdict.SEQ_JUMP
    assert g.admit("real", 2**63, 20 * MS) is Verdict.SEQ_JUMP
    assert g.admit("forger", 2**63, 20 * MS) is Verdict.FOREIGN
    assert g.admit("forger", 0, 20 * MS) is Verdict.FOREIGN
    assert g.admit("real", 3, 30 * MS) is Verdict.OK  # nothing above advanced or reset the sequence
    assert g.counts == {
        Verdict.REPLAYED: 2, Verdict.SEQ_JUMP: 2, Verdict.FOREIGN: 2, Verdict.FUTURE: 0, Verdict.PAST: 0,
    }  # fmt: skip
    # silent for longer than the window: a restarted sender (new id, from 1) takes over; the old one is foreign
    assert g.admit("restarted", 1, 30 * MS + 200 * MS + 1) is Verdict.OK
    assert g.admit("real", 4, 240 * MS) is Verdict.FOREIGN
    assert g.active == "restarted" and g.takeovers == 2
    g.release()
    assert g.admit("real", 1, 241 * MS) is Verdict.OK


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from(["forger", "other", "", "real2"]),
            st.one_of(st.integers(0, 3000), st.just(2**63)),
            st.booleans(),
        ),
        max_size=60,
    ),
    st.integers(1, 50),
)
def test_gate_a_live_sender_never_loses_a_command_to_anyone_else(
    attacks: list[tuple[str, int, bool]], period_ms: int
) -> None:
    """A real sender at any period under the window, interleaved with any messages of other publishers (and of
    its own id with a forged jump): every real message is accepted, no other publisher's is."""
    g = SourceGate(window_ns=200 * MS, max_seq_jump=1000)
    t, seq = 0, 0
    for source, forged_seq, copy_id in attacks:
        seq += 1
        assert g.admit("real", seq, t) is Verdict.OK
        src = "real" if copy_id else source
        got = g.admit(src, seq + 1001 + forged_seq if copy_id else forged_seq, t + 1)
        if src == "real":
            assert got is Verdict.SEQ_JUMP
        else:
            assert got is Verdict.FOREIGN
        t += period_ms * MS
    assert g.active is None or g.active == "real"


# ---------------------------------------------------------------------------------------------------------
# StampGuard

P = TrustParams()  # 50 ms future, 1000 ms past, re-synchronised after 500 ms within 50 ms


def feed(
    guard: StampGuard, source: str, offset_ns: int, t0_ns: int, n: int, period_ms: int = 10, delay_ms: float = 1.0
) -> list:
    """``n`` messages of a sender whose clock is ``offset_ns`` ahead of ours, each ``delay_ms`` in transit;
    returns the guard's answers (receiver: wall = t0 + k period, monotonic = k period)."""
    out = []
    for k in range(n):
        t_recv = t0_ns + k * period_ms * MS
        stamp = t_recv - int(delay_ms * MS) + offset_ns
        out.append(guard.check(source, stamp, t_recv, k * period_ms * MS))
    return out


def test_stamps_in_bounds_pass_and_are_never_after_receipt() -> None:
    g = StampGuard(P)
    j = g.check("a", 1_000 * MS - 2 * MS, 1_000 * MS, 0)
    assert j.verdict is Verdict.OK and j.t_local_ns == 998 * MS
    j = g.check("a", 1_000 * MS + 30 * MS, 1_000 * MS, 1)  # 30 ms ahead: within bounds, taken as "now"
    assert j.verdict is Verdict.OK and j.t_local_ns == 1_000 * MS


def test_one_wild_stamp_costs_only_itself() -> None:
    g = StampGuard(P)
    t0 = 10**18
    assert all(j.verdict is Verdict.OK for j in feed(g, "cam", 0, t0, 20))
    assert g.check("cam", t0 + 10 * YEAR_NS, t0 + 200 * MS, 200 * MS).verdict is Verdict.FUTURE
    assert g.check("cam", t0 - 10 * YEAR_NS, t0 + 201 * MS, 201 * MS).verdict is Verdict.PAST
    j = g.check("cam", t0 + 205 * MS, t0 + 206 * MS, 206 * MS)
    assert j.verdict is Verdict.OK and j.t_local_ns == t0 + 205 * MS
    assert g.resyncs == 0 and g.counts == {Verdict.FUTURE: 1, Verdict.PAST: 1}


@pytest.mark.parametrize("step_ns", [-10 * 10**9, -3 * 10**9, 2 * 10**9, 10 * YEAR_NS])
def test_a_source_whose_clock_steps_is_resynchronised_keeping_its_usual_age(step_ns: int) -> None:
    g = StampGuard(P)
    t0 = 10**18
    before = feed(g, "cam", 0, t0, 50, delay_ms=4.0)
    assert all(j.verdict is Verdict.OK for j in before)
    # its clock steps by step_ns: 100 more messages at 10 ms (1 s), each still 4 ms in transit
    after = []
    for k in range(50, 150):
        t_recv = t0 + k * 10 * MS
        after.append((t_recv, g.check("cam", t_recv - 4 * MS + step_ns, t_recv, k * 10 * MS)))
    verdicts = [j.verdict for _, j in after]
    bad = Verdict.FUTURE if step_ns > 0 else Verdict.PAST
    first_ok = verdicts.index(Verdict.OK)
    # dropped for resync_after_ms (500 ms = 50 messages), then followed again; never frozen out
    assert set(verdicts[:first_ok]) == {bad} and 50 <= first_ok <= 52
    assert all(v is Verdict.OK for v in verdicts[first_ok:])
    assert g.resyncs == 1 and after[first_ok][1].resynced
    # the age after the step is what it was before (4 ms, the usual age; the running mean is in whole ns)
    for t_recv, j in after[first_ok:]:
        assert t_recv - j.t_local_ns == pytest.approx(4 * MS, abs=10)


def test_a_copied_id_with_consistent_future_stamps_is_never_resynchronised() -> None:
    """Interleaved with the real sender's in-bound stamps, a forger's far-future stamps never count as a step."""
    g = StampGuard(P)
    t0 = 10**18
    for k in range(300):  # 3 s
        t = t0 + k * 10 * MS
        assert g.check("cam", t - MS, t, k * 10 * MS).verdict is Verdict.OK
        assert g.check("cam", t + 10 * YEAR_NS, t + 1, k * 10 * MS + 1).verdict is Verdict.FUTURE
    assert g.resyncs == 0 and g.offset_ns("cam") == 0


def test_a_flood_of_made_up_sources_is_bounded() -> None:
    g = StampGuard(P)
    for k in range(5000):
        g.check(f"src{k}", 10**18, 10**18, k)
    assert len(g._sources) == MAX_SOURCES


@pytest.mark.parametrize(
    "override,key",
    [
        ("trust.max_future_ms=inf", "trust.max_future_ms"),
        ("trust.max_past_ms=0", "trust.max_past_ms"),
        ("trust.max_seq_jump=0", "trust.max_seq_jump"),
        ("trust.resync_after_ms=-1", "trust.resync_after_ms"),
        ("trust.bogus=1", "trust.bogus"),
    ],
)
def test_trust_bounds_are_checked_like_every_config_key(override: str, key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_scenario("lab", [override])
    assert load_scenario("lab", ["trust.max_past_ms=250"]).trust.max_past_ms == 250.0


# ---------------------------------------------------------------------------------------------------------
# The controller under attack (in memory, manual clock)


def _state(car_id: str, seq: int, x: float, y: float, th: float, t_ns: int, pid: str = "sim/1", v: float = 0.4):
    return CarState(car_id=car_id, seq=seq, x_m=x, y_m=y, theta_rad=th, v_mps=v, omega_radps=0.0,
                    t_acquired_ns=t_ns, t_processed_ns=t_ns, source="sim", publisher_id=pid)  # fmt: skip


class _Rig:
    """A lab controller for car1 (2 cars) on an in-memory hub, a test bus, and the commands it publishes.
    ``neighbours``: "cars", car2's states on its own key; "world", in a WorldStates per sample (as the sim)."""

    def __init__(self, cars: int = 2, neighbours: Literal["world", "cars"] = "cars") -> None:
        self.neighbours = neighbours
        self.world_seq = 0
        self.hub, self.clock = InMemoryHub(), ManualClock()
        sc = load_scenario("lab")
        if cars == 2:
            other = msgspec.structs.replace(sc.cars[0], id="car2", start_s_frac=0.5)
            sc = replace(sc, cars=[msgspec.to_builtins(sc.cars[0]), msgspec.to_builtins(other)])
        self.sc = sc
        self.bus = self.hub.bus("test")
        self.cmds: list[CarCommand] = []
        self.statuses: list[ControllerStatus] = []
        dec, sdec = Decoder(CarCommand), Decoder(ControllerStatus)
        self.bus.subscribe(keys.car_cmd("car1"), lambda k, p: self.cmds.append(dec.decode(p)))
        self.bus.subscribe(keys.car_status("car1"), lambda k, p: self.statuses.append(sdec.decode(p)))
        cfg = ControllerServiceConfig(
            "car1", stale_state_ms=100, control_period_ms=0, status_period_s=0.5, neighbours=neighbours
        )
        self.node = ControllerNode(self.hub.bus("ctrl"), cfg, self.clock)
        self.node.start()
        self.bus.publish(
            keys.world_scenario(),
            encode(ScenarioAnnouncement(scenario_json=to_json(sc), t_published_ns=self.clock.now_ns(), seq=1,
                                        publisher_id="simsession/1")),
        )  # fmt: skip
        assert self.node.ctrl is not None
        self.track = self.node.ctrl.track
        self.seq = 0

    def real_state(self, s_m: float = 0.3, car: str = "car1", pid: str = "simsession/2") -> None:
        self.seq += 1
        x, y, th = self.track.station(s_m if car == "car1" else s_m + self.track.length_m / 2)
        st = _state(car, self.seq, x, y, th, self.clock.now_ns(), pid)
        if car != "car1" and self.neighbours == "world":
            self.world(st)
        else:
            self.bus.publish(keys.car_state(car), encode(st))

    def world(self, *states: CarState, pid: str = "simsession/4", seq: int | None = None) -> None:
        """One WorldStates from ``pid`` (by default the real source's next one)."""
        if seq is None:
            self.world_seq += 1
            seq = self.world_seq
        msg = WorldStates(states=states, seq=seq, t_published_ns=self.clock.now_ns(), publisher_id=pid)
        self.bus.publish(keys.world_states(), encode(msg))

    def run(self, seconds: float, each: Callable[[int], None] | None = None, states: bool = True) -> None:
        for k in range(int(round(seconds / 0.01))):
            if states:
                self.real_state()
                self.real_state(car="car2", pid="simsession/3")
            if each is not None:
                each(k)
            self.node.tick()
            self.clock.advance(0.01)


def test_one_future_dated_own_state_does_not_hijack_the_controller() -> None:
    r = _Rig()
    r.run(0.2)
    x, y, th = r.track.station(0.3)
    n = len(r.cmds)
    # one state ten years ahead, from anyone (here the real publisher's own id)
    r.bus.publish(keys.car_state("car1"), encode(_state("car1", r.seq + 1, x, y, th, r.clock.now_ns() + 10 * YEAR_NS,
                                                        "simsession/2")))  # fmt: skip
    r.run(0.2)
    solved = [c for c in r.cmds[n:] if c.status == "solved"]
    assert len(solved) >= 19, [c.status for c in r.cmds[n:]]  # every real state is still solved
    assert r.node.counters["future_stamp"] == 1
    # the stale stop still fires 100 ms after the real states stop
    t_last = r.clock.now_ns()
    r.run(0.3, states=False)
    stops = [c for c in r.cmds if c.status == "stale_stop"]
    assert stops and (stops[0].t_published_ns - t_last) / MS <= 110
    st = r.statuses[-1]
    assert st.counters["future_stamp"] == 1 and st.dropped_messages == r.node.dropped


def test_a_far_future_neighbour_fifty_metres_away_is_dropped() -> None:
    r = _Rig()
    t = r.clock.now_ns()
    r.bus.publish(keys.car_state("car2"), encode(_state("car2", 10**6, 50.0, 50.0, 0.0, t + 10 * YEAR_NS, "evil/1")))
    r.run(0.5)
    assert all(c.status == "solved" for c in r.cmds), {c.status for c in r.cmds}
    assert r.node.counters["future_stamp"] == 1 and "car2" in r.node._others
    assert r.node._others["car2"].state.publisher_id == "simsession/3"


def test_world_states_from_another_publisher_or_replayed_do_not_move_a_neighbour() -> None:
    r = _Rig(neighbours="world")
    r.run(0.3)
    real = r.node._others["car2"].state
    n = len(r.cmds)
    x, y, th = r.track.station(0.35)  # just ahead of car1: would make it brake if believed

    def attack(k: int) -> None:
        now = r.clock.now_ns()
        near = _state("car2", 10**6 + k, x, y, th, now, "evil/1")
        r.world(near, pid="evil/1", seq=10**6 + k)  # another publisher: not followed
        r.world(near, seq=r.world_seq)  # the real publisher's sequence number again: replayed
        r.world(near, seq=r.world_seq + 10**7)  # the real publisher's id, a forged jump

    r.run(1.0, attack)
    c = r.node.counters
    assert c["foreign_source"] == 100 and c["replayed"] == 100 and c["seq_jump"] == 100, c
    nb = r.node._others["car2"].state
    assert nb.publisher_id == real.publisher_id and math.dist((nb.x_m, nb.y_m), (x, y)) > 1.0
    assert all(cmd.status == "solved" for cmd in r.cmds[n:]) and len(r.cmds) - n == 100


def test_each_state_of_a_world_message_is_judged_and_the_own_entry_is_not_taken() -> None:
    r = _Rig(neighbours="world")
    r.run(0.3)
    n, own = len(r.cmds), r.node.own_states
    t = r.clock.now_ns()
    x, y, th = r.track.station(1.5)
    good = _state("car2", 999, x, y, th, t, "simsession/3")
    r.world(
        _state("car2", 1000, 50.0, 50.0, 0.0, t + 10 * YEAR_NS, "simsession/3"),  # far future: dropped
        _state("car9", 1, x, y, th, t, "simsession/3"),  # not in the scenario: dropped
        _state("car1", 10**6, x, y, th, t, "simsession/3"),  # this car's own entry: not its state source
        good,
    )
    c = r.node.counters
    assert c["future_stamp"] == 1 and c["unknown_car"] == 1, c
    assert r.node._others["car2"].state == good and set(r.node._others) == {"car2"}
    assert r.node.own_states == own and len(r.cmds) == n  # no solve on a world message
    own_known = r.node._own
    assert own_known is not None and math.dist((own_known.state.x_m, own_known.state.y_m), (x, y)) > 0.5


def test_states_sharing_a_stamp_in_a_world_message_share_its_verdict_and_each_drop_is_counted() -> None:
    r = _Rig(neighbours="world")
    r.run(0.3)
    t = r.clock.now_ns()
    x, y, th = r.track.station(1.5)
    ahead = t + 10 * YEAR_NS
    r.world(
        _state("car2", 1000, 50.0, 50.0, 0.0, ahead, "simsession/3"),
        _state("car2", 1001, 50.0, 50.0, 0.0, ahead, "simsession/3"),  # the stamp just judged: dropped too
        _state("car2", 1002, x, y, th, t, "simsession/3"),  # another stamp: judged on its own, kept
        _state("car2", 1003, 50.0, 50.0, 0.0, ahead, "simsession/3"),  # the far stamp again, after a good one
    )
    assert r.node.counters["future_stamp"] == 3, r.node.counters
    known = r.node._others["car2"]
    assert known.state.seq == 1002 and known.t_local_ns == t


def test_own_states_without_world_states_warn_that_the_other_cars_are_not_seen(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.WARNING, logger="services.controller")
    r = _Rig(neighbours="world")
    r.run(3.0)  # car2 in WorldStates every step: no warning
    assert not [m for m in caplog.messages if "not seen" in m]

    def own_only(k: int) -> None:
        r.real_state()

    r.run(3.0, own_only, states=False)  # a state source that publishes only the cars' own keys
    warned = [m for m in caplog.messages if "not seen" in m]
    assert len(warned) == 1 and "--neighbours cars" in warned[0] and "world/states" in warned[0]
    r.run(0.5)
    r.run(3.0, own_only, states=False)  # again after the world messages came back: warned again, once
    assert len([m for m in caplog.messages if "not seen" in m]) == 2


def test_with_world_states_the_controller_ignores_neighbour_states_on_their_own_keys() -> None:
    """Neighbours from world/states only: a state on car2's own key (anyone's) never reaches the barriers."""
    r = _Rig(neighbours="world")
    r.run(0.3)
    before = r.node._others["car2"].state
    x, y, th = r.track.station(0.35)
    r.bus.publish(keys.car_state("car2"), encode(_state("car2", 10**6, x, y, th, r.clock.now_ns(), "simsession/3")))
    assert r.node._others["car2"].state == before


def test_past_dated_and_forged_states_from_another_publisher_are_dropped_and_counted() -> None:
    r = _Rig()

    def attack(k: int) -> None:
        x, y, th = r.track.station(1.5)  # a pose far from the car: would change the commands if used
        now = r.clock.now_ns()
        r.bus.publish(keys.car_state("car1"), encode(_state("car1", 2**63, x, y, th, now, "evil/1")))
        r.bus.publish(keys.car_state("car1"), encode(_state("car1", r.seq + 5000, x, y, th, now, "simsession/2")))
        r.bus.publish(keys.car_state("car1"), encode(_state("car1", r.seq + 1, x, y, th, now - 5 * 10**9, "evil/2")))
        r.bus.publish(keys.car_state("car1"), encode(_state("car9", 1, x, y, th, now, "evil/3")))  # wrong key
        r.bus.publish(keys.car_state("car9"), encode(_state("car9", 1, x, y, th, now, "evil/3")))  # unknown car

    r.run(1.0, attack)
    c = r.node.counters
    assert c["foreign_source"] == 100 and c["seq_jump"] == 100 and c["past_stamp"] == 100
    assert c["key_mismatch"] == 100 and c["unknown_car"] == 100
    assert all(cmd.status == "solved" for cmd in r.cmds) and len(r.cmds) == 100
    assert set(r.node._others) == {"car2"}  # unknown cars are not stored


def test_a_state_source_whose_clock_steps_back_is_followed_again() -> None:
    r = _Rig()
    r.run(0.3)
    n = len(r.cmds)

    def stepped(k: int) -> None:
        x, y, th = r.track.station(0.3)
        r.seq += 1
        t = r.clock.now_ns() - 3 * 10**9  # its clock is now 3 s behind
        r.bus.publish(keys.car_state("car1"), encode(_state("car1", r.seq, x, y, th, t, "simsession/2")))

    r.run(1.5, stepped, states=False)
    statuses = [c.status for c in r.cmds[n:]]
    first_solved = statuses.index("solved")
    assert set(statuses[:first_solved]) == {"stale_stop"}  # meanwhile: stopped
    assert all(s == "solved" for s in statuses[first_solved:]) and len(statuses) - first_solved >= 90
    assert r.node.counters["resyncs"] == 1


def test_a_scenario_from_another_publisher_is_ignored() -> None:
    r = _Rig()
    empty = replace(r.sc, obstacles=[])
    r.bus.publish(keys.world_scenario(), encode(ScenarioAnnouncement(
        scenario_json=to_json(empty), t_published_ns=r.clock.now_ns(), seq=99, publisher_id="evil/1")))  # fmt: skip
    assert r.node.scenario == r.sc and r.node.counters["foreign_source"] == 1


def test_an_oversized_payload_writes_no_long_log_line(caplog: pytest.LogCaptureFixture) -> None:
    r = _Rig()
    caplog.set_level(logging.DEBUG)
    huge_tag = msgspec.msgpack.encode({"type": "X" * 40_000})
    for key in (keys.car_state("car1"), keys.world_scenario(), keys.car_state("car2")):
        r.bus.publish(key, huge_tag)
        r.bus.publish(key, b"\x00" * 2_000_000)
    bad_scenario = ScenarioAnnouncement(scenario_json=b"{" + b'"x":' * 200_000, t_published_ns=1, seq=5,
                                        publisher_id="simsession/1")  # fmt: skip
    r.bus.publish(keys.world_scenario(), encode(bad_scenario))
    assert caplog.records and max(len(rec.getMessage()) for rec in caplog.records) < 1000
    assert r.node.counters["oversized"] == 2 and r.node.counters["wrong_type"] == 3  # a scenario may be 16 MB


# ---------------------------------------------------------------------------------------------------------
# The sim's car side under attack


def _cmd(car: str, seq: int, t_ns: int, pid: str, *, stop: bool = False, v: float = 0.3) -> CarCommand:
    return CarCommand(car_id=car, seq=seq, state_seq=seq, v_mps=v, omega_radps=0.0, delta_rad=0.0, stop=stop,
                      status="solved", t_state_acquired_ns=t_ns, t_state_processed_ns=t_ns, t_received_ns=t_ns,
                      t_solve_start_ns=t_ns, t_solve_end_ns=t_ns, t_published_ns=t_ns, publisher_id=pid)  # fmt: skip


def test_forged_and_flooded_commands_neither_silence_nor_drive_the_car() -> None:
    hub, clock = InMemoryHub(), ManualClock()
    sc = load_scenario("lab")
    sim = SimNode(hub.bus("sim"), sc, clock)
    sim.start()
    statuses: list[ServiceStatus] = []
    sdec = Decoder(ServiceStatus)
    bus = hub.bus("attacker")
    bus.subscribe(keys.world_status(), lambda k, p: statuses.append(sdec.decode(p)))
    seq, v_max = 0, 0.0
    for k in range(300):  # 3 s at 100 Hz
        now = clock.now_ns()
        seq += 1
        bus.publish(keys.car_cmd("car1"), encode(_cmd("car1", seq, now, "ctrl/1")))
        if k % 15 == 0:  # every 150 ms: stop commands with seq 2**63 from another publisher and with the copied id
            bus.publish(keys.car_cmd("car1"), encode(_cmd("car1", 2**63, now, "evil/1", stop=True)))
            bus.publish(keys.car_cmd("car1"), encode(_cmd("car1", 2**63, now, "ctrl/1", stop=True)))
        for j in range(8):  # a flood from made-up publishers, full speed
            bus.publish(keys.car_cmd("car1"), encode(_cmd("car1", seq, now, f"flood/{j}", v=0.8)))
        if k == 100:  # one command ten years ahead, one ten years old
            bus.publish(keys.car_cmd("car1"), encode(_cmd("car1", seq + 1, now + 10 * YEAR_NS, "ctrl/1", stop=True)))
            bus.publish(keys.car_cmd("car1"), encode(_cmd("car1", seq + 1, now - 10 * YEAR_NS, "ctrl/1", stop=True)))
        clock.advance(0.002)  # the command is in the mailbox when the step takes it
        sim.step()
        v_max = max(v_max, sim.cars["car1"].state.v_mps)
        clock.advance(0.008)
    s = sim.summary()
    car = s["cars"]["car1"]
    assert car["watchdog_trips"] == 0 and car["stop_commands"] == 0 and car["commands_applied"] == 300
    assert car["foreign_commands"] == 300 * 8 + 20
    assert car["seq_jump_commands"] == 20 and s["counters"]["future_stamp"] == 1 and s["counters"]["past_stamp"] == 1
    assert len(statuses) == 3  # at the first step, then every second
    sim.publish_status()
    assert statuses[-1].service == "sim" and statuses[-1].counters == s["counters"]
    assert 0.25 < v_max <= 0.3 + 1e-9  # driven by the real 0.3 m/s, never by the flood's 0.8
    assert math.isfinite(s["dropped_messages"]) and s["dropped_messages"] == sum(
        v for k, v in s["counters"].items() if k != "resyncs"
    )


# ---------------------------------------------------------------------------------------------------------
# No orphans (common.lifecycle), without a bus


_PARENT = """
import subprocess, sys, time
from common.lifecycle import child_env
child = subprocess.Popen([sys.executable, "-c", sys.argv[1]], env=child_env(), stdout=subprocess.PIPE, text=True)
print(child.pid, child.stdout.readline().strip(), flush=True)
time.sleep(60)
"""
_CHILD = """
import os, sys, time
from common import lifecycle
if {no_prctl}:
    lifecycle._request_parent_death_signal = lambda sig: False  # only the polling thread is left
parent = lifecycle.bind_to_parent(poll_s=0.05)
print(parent == os.getppid(), lifecycle.PARENT_ENV in os.environ, flush=True)
time.sleep(60)
"""


@pytest.mark.timeout(30)
@pytest.mark.parametrize("no_prctl", [False, True], ids=["pdeathsig", "parent-watch thread"])
def test_a_bound_child_ends_when_its_parent_is_killed_with_sigkill(no_prctl: bool) -> None:
    repo = Path(__file__).resolve().parent.parent
    env = dict(os.environ, PYTHONPATH=str(repo))
    parent = subprocess.Popen([sys.executable, "-c", _PARENT, _CHILD.format(no_prctl=no_prctl)], env=env,
                              stdout=subprocess.PIPE, text=True)  # fmt: skip
    child_pid = None
    try:
        assert parent.stdout is not None
        pid_text, bound, inherited = parent.stdout.readline().split()
        child_pid = int(pid_text)
        assert (bound, inherited) == ("True", "False")  # bound to its parent; its own children would not be
        parent.send_signal(signal.SIGKILL)
        parent.wait(5)
        t0 = time.monotonic()

        def alive() -> bool:
            try:
                return Path(f"/proc/{child_pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
            except OSError:
                return False

        while alive() and time.monotonic() - t0 < 5.0:
            time.sleep(0.01)
        assert not alive(), "the child outlived its parent"
    finally:
        if parent.poll() is None:
            parent.kill()
        if child_pid is not None:
            try:
                os.kill(child_pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


# ---------------------------------------------------------------------------------------------------------
# The synthetic camera's truths


def test_a_far_future_truth_does_not_freeze_the_synthetic_camera() -> None:
    from common.geometry import build_track
    from services.perception.service import PerceptionNode, PerceptionServiceConfig, SourceSpec

    hub, clock = InMemoryHub(), ManualClock()
    sc = load_scenario("lab")
    track = build_track(sc.track)
    bus = hub.bus("sim")
    states: list[CarState] = []
    dec = Decoder(CarState)
    bus.subscribe(keys.all_car_states(), lambda k, p: states.append(dec.decode(p)))
    node = PerceptionNode(hub.bus("perception"), PerceptionServiceConfig(SourceSpec("sim"), frame_budget_ms=None),
                          clock)  # type: ignore[arg-type]  # fmt: skip
    node.start()
    # a truth before the scenario, for a car nobody knows: not stored
    bus.publish(keys.car_truth("car7"), encode(_state("car7", 1, 0.0, 0.0, 0.0, clock.now_ns(), "simsession/9")))
    bus.publish(keys.world_scenario(), encode(ScenarioAnnouncement(scenario_json=to_json(sc),
                                                                   t_published_ns=clock.now_ns())))  # fmt: skip
    for k in range(1, 101):  # 1 s at 100 Hz, frames at 30 fps
        clock.advance(0.01)
        x, y, th = track.station(0.3 + 0.4 * k / 100)
        bus.publish(keys.car_truth("car1"), encode(_state("car1", k, x, y, th, clock.now_ns(), "simsession/2")))
        if k == 30:  # one truth ten years ahead, with the real publisher's id and the next sequence number
            far = _state("car1", k + 1, 5.0, 5.0, 0.0, clock.now_ns() + 10 * YEAR_NS, "simsession/2")
            bus.publish(keys.car_truth("car1"), encode(far))
        if (k * 30) // 100 != ((k - 1) * 30) // 100:
            node.tick()
    after = [s for s in states if s.t_acquired_ns > clock.now_ns() - 500 * MS]
    assert len(after) >= 10 and node.counters.truth_untrusted == 1 and node.counters.truth_unknown_car == 1
    xs = [s.x_m for s in after]
    assert xs == sorted(xs) and xs[-1] - xs[0] > 0.15  # still following the car (0.4 m/s), not a frozen pose
