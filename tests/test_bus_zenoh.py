"""ZenohBus over real Zenoh sessions on loopback (unique free ports, multicast scouting off).

Each test is bounded (``timeout(10)``); child processes are bounded by explicit timeouts and killed
in ``finally``. Latency numbers printed here are loose sanity checks, not speed targets.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import statistics
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from _helpers import free_port

from common import keys
from common.bus import (
    DEFAULT_ENDPOINT,
    EPHEMERAL_LOOPBACK,
    BusClosedError,
    BusConfigError,
    BusError,
    ZenohBus,
    make_zenoh_config,
    open_bus,
)
from common.cli import UserError, bus_from_args
from common.messages import CarCommand, CarState, ControllerStatus, Decoder, encode

REPO = Path(__file__).resolve().parents[1]
zenoh_test = [pytest.mark.zenoh, pytest.mark.timeout(10)]


def loopback() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def wait_until(cond: Callable[[], bool], timeout_s: float, step_s: float = 0.005) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(step_s)
    return cond()


def state(car_id: str = "c1", seq: int = 0, t_ns: int = 0) -> CarState:
    return CarState(
        car_id=car_id, seq=seq, x_m=0.1 * seq, y_m=0.0, theta_rad=0.0, v_mps=0.5, omega_radps=0.0,
        t_acquired_ns=t_ns, t_processed_ns=t_ns, source="sim",
    )  # fmt: skip


def connect_route(pub: ZenohBus, sub: ZenohBus, key: str, timeout_s: float = 5.0) -> float:
    """Publish on ``key`` until ``sub`` receives it (subscription propagated); return seconds taken."""
    got = threading.Event()
    handle = sub.subscribe(key, lambda k, p: got.set())
    t0 = time.monotonic()
    try:
        while not got.is_set():
            assert time.monotonic() - t0 < timeout_s, f"no route for {key!r} within {timeout_s} s"
            pub.publish(key, b"ping")
            got.wait(0.01)
    finally:
        handle.close()
    return time.monotonic() - t0


@pytest.fixture
def pair() -> Iterator[tuple[ZenohBus, ZenohBus]]:
    """Two peer sessions in this process: ``a`` listens on a free port, ``b`` connects to it."""
    ep = loopback()
    with open_bus(listen=[ep], connect=[], name="a") as a, open_bus(connect=[ep], listen=[], name="b") as b:
        yield a, b


class Child:
    """A Python child process running ``script``; its stdout lines are read on a thread."""

    def __init__(self, script: str, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", textwrap.dedent(script), *args],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def expect(self, text: str, timeout_s: float) -> None:
        try:
            line = self.lines.get(timeout=timeout_s)
        except queue.Empty:
            raise AssertionError(f"child did not print {text!r} within {timeout_s} s") from None
        assert line == text

    def finish(self, timeout_s: float) -> tuple[int, str]:
        """Wait for exit (the child must not hang at exit); return (returncode, stderr)."""
        try:
            rc = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"child still running after {timeout_s} s (hang at exit?)") from None
        assert self.proc.stderr is not None
        return rc, self.proc.stderr.read()

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=5)


# ---------------------------------------------------------------------------------------------
# configuration (no network)


def test_default_config_is_loopback_peer_without_multicast() -> None:
    cfg = make_zenoh_config()
    get = lambda k: json.loads(cfg.get_json(k))  # noqa: E731
    assert get("mode") == "peer"
    assert get("connect/endpoints") == [DEFAULT_ENDPOINT] == ["tcp/127.0.0.1:7447"]
    assert get("listen/endpoints") == [DEFAULT_ENDPOINT, EPHEMERAL_LOOPBACK]
    assert get("listen/exit_on_failure") is False
    assert get("scouting/multicast/enabled") is False
    assert get("scouting/gossip/enabled") is True
    assert get("transport/shared_memory/enabled") is False  # (Zenoh's own default is on)
    router = make_zenoh_config("router")
    assert json.loads(router.get_json("listen/endpoints")) == [DEFAULT_ENDPOINT]
    assert json.loads(router.get_json("connect/endpoints")) == []
    client = make_zenoh_config("client")
    assert json.loads(client.get_json("listen/endpoints")) == []
    assert json.loads(client.get_json("connect/endpoints")) == [DEFAULT_ENDPOINT]


def test_flags_override_config_file_and_file_overrides_defaults(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text(
        "{ mode: 'client', connect: { endpoints: ['tcp/127.0.0.1:9001'] }, scouting: { multicast: { enabled: true } },"
        " transport: { shared_memory: { enabled: true } } }"
    )
    cfg = make_zenoh_config(config_file=f)
    assert json.loads(cfg.get_json("transport/shared_memory/enabled")) is True  # the file said so
    f2 = tmp_path / "z2.json5"
    f2.write_text("{ transport: { shared_memory: { enabled: false } } }")
    assert json.loads(make_zenoh_config(config_file=f2).get_json("transport/shared_memory/enabled")) is False
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9001"]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is True  # the file said so
    cfg = make_zenoh_config("peer", connect=["tcp/127.0.0.1:9002"], listen=["tcp/127.0.0.1:9003"], config_file=f)
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9002"]
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:9003"]


def test_bad_config_inputs_raise_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(BusConfigError, match="invalid zenoh mode 'broker'"):
        make_zenoh_config("broker")  # type: ignore[arg-type]
    with pytest.raises(BusConfigError, match="invalid zenoh endpoint '127.0.0.1:1'"):
        make_zenoh_config(connect=["127.0.0.1:1"])
    with pytest.raises(BusConfigError, match="does not exist"):
        make_zenoh_config(config_file=tmp_path / "missing.json5")
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', oops }")
    with pytest.raises(BusConfigError, match=f"zenoh config file '{bad}' is invalid"):
        make_zenoh_config(config_file=bad)


# ---------------------------------------------------------------------------------------------
# one process, two sessions


@pytest.mark.zenoh
@pytest.mark.timeout(10)
def test_pubsub_between_two_sessions_in_order_with_wildcards(pair: tuple[ZenohBus, ZenohBus]) -> None:
    a, b = pair
    dec = Decoder(CarState)
    got: list[tuple[str, int]] = []
    cmds: list[str] = []

    def on_state(key: str, payload: bytes) -> None:
        msg = dec.decode(payload)
        if msg is not None:
            got.append((keys.parse_car_id(key), msg.seq))

    b.subscribe(keys.all_car_states(), on_state)
    b.subscribe(keys.all_car_cmds(), lambda k, p: cmds.append(k))
    connect_route(a, b, "test/route")  # declared after ours: once it routes, ours does too
    for i in range(200):
        a.publish(keys.car_state("c1" if i % 2 else "c2"), encode(state("c1" if i % 2 else "c2", i)))
    assert wait_until(lambda: len(got) >= 200, 5.0), f"only {len(got)} of 200 arrived"
    assert [s for _, s in got] == list(range(200))  # reliable and in publish order
    assert {c for c, _ in got} == {"c1", "c2"}
    assert cmds == [] and dec.dropped_total == 0 and b.callback_errors == 0


@pytest.mark.zenoh
@pytest.mark.timeout(10)
def test_subscribe_latest_over_zenoh_keeps_newest(pair: tuple[ZenohBus, ZenohBus]) -> None:
    a, b = pair
    latest = b.subscribe_latest(keys.car_cmd("c1"))
    connect_route(a, b, "test/route")
    for i in range(50):
        a.publish(keys.car_cmd("c1"), bytes([i]))
    assert wait_until(lambda: (s := latest.latest()) is not None and s.payload == bytes([49]), 5.0)
    assert latest.try_recv() is None  # 0..48 were overwritten, 49 already read
    a.publish(keys.car_cmd("c1"), b"\xff")
    assert wait_until(lambda: latest.latest() is not None and latest.latest().payload == b"\xff", 5.0)  # type: ignore[union-attr]
    assert str(latest.latest().key) == keys.car_cmd("c1")  # type: ignore[union-attr]


@pytest.mark.zenoh
@pytest.mark.timeout(10)
def test_garbage_is_dropped_and_counted_and_later_messages_arrive(pair: tuple[ZenohBus, ZenohBus]) -> None:
    a, b = pair
    dec = Decoder(CarState)
    out: list[int] = []
    b.subscribe(keys.car_state("c1"), lambda k, p: (m := dec.decode(p)) is not None and out.append(m.seq))
    connect_route(a, b, "test/route")
    a.publish(keys.car_state("c1"), encode(state(seq=1)))
    a.publish(keys.car_state("c1"), b"\x00\xffgarbage")
    other = ControllerStatus(
        car_id="c1", alive=True, steps=1, infeasible=0, stale_stops=0, dropped_messages=0, t_published_ns=1
    )
    a.publish(keys.car_state("c1"), encode(other))
    a.publish(keys.car_state("c1"), encode(state(seq=2)))
    assert wait_until(lambda: out == [1, 2], 5.0), out
    assert dec.dropped == {"malformed": 1, "wrong_type": 1, "schema_version": 0, "invalid": 0, "oversized": 0}
    assert b.callback_errors == 0


@pytest.mark.zenoh
@pytest.mark.timeout(10)
def test_callback_exception_counted_not_raised_into_zenoh(pair: tuple[ZenohBus, ZenohBus]) -> None:
    a, b = pair
    ok: list[int] = []

    def flaky(key: str, payload: bytes) -> None:
        if payload[0] % 2:
            raise ValueError(f"odd {payload[0]}")
        ok.append(payload[0])

    b.subscribe("t/flaky", flaky)
    connect_route(a, b, "test/route")
    for i in range(20):
        a.publish("t/flaky", bytes([i]))
    assert wait_until(lambda: len(ok) == 10 and b.callback_errors == 10, 5.0), (ok, b.callback_errors)
    assert ok == list(range(0, 20, 2))


@pytest.mark.zenoh
@pytest.mark.timeout(10)
def test_closed_zenoh_bus_refuses_use_and_bad_keys_are_refused() -> None:
    bus = open_bus(listen=[loopback()], connect=[], name="ctrl")
    with pytest.raises(BusError, match="must be concrete"):
        bus.publish("up2speed/car/*/cmd", b"x")
    bus.publish(keys.car_cmd("c1"), b"x")  # declares and caches a publisher
    bus.close()
    bus.close()
    assert bus.session.is_closed()
    for fn in (
        lambda: bus.publish(keys.car_cmd("c1"), b"x"),
        lambda: bus.publish(keys.car_cmd("c2"), b"x"),
        lambda: bus.subscribe("k", lambda k, p: None),
        lambda: bus.declare_liveliness("k"),
    ):
        with pytest.raises(BusClosedError, match="on closed bus 'ctrl'"):
            fn()


# ---------------------------------------------------------------------------------------------
# across processes

STREAM_CHILD = """
import sys, threading, time
from common import keys
from common.bus import open_bus
from common.messages import CarState, ControllerStatus, encode
ep, n = sys.argv[1], int(sys.argv[2])
go, stop = threading.Event(), threading.Event()
def st(car_id, seq, t):
    return CarState(car_id=car_id, seq=seq, x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=0.0, omega_radps=0.0,
                    t_acquired_ns=t, t_processed_ns=t, source="sim")
with open_bus(connect=[ep], listen=[], name="child") as bus:
    bus.subscribe("test/go", lambda k, p: go.set())
    bus.subscribe("test/stop", lambda k, p: stop.set())
    end = time.monotonic() + 5
    while not go.is_set():
        if time.monotonic() > end:
            sys.exit(3)
        bus.publish(keys.car_state("warmup"), encode(st("warmup", 0, time.time_ns())))
        go.wait(0.01)
    for i in range(n):
        if i == n // 2:
            bus.publish(keys.car_state("c1"), b"\\x00 not msgpack")
            bus.publish(keys.car_state("c1"), encode(ControllerStatus(car_id="c1", alive=True, steps=0,
                infeasible=0, stale_stops=0, dropped_messages=0, t_published_ns=0)))
        t = time.time_ns()
        bus.publish(keys.car_state("c1"), encode(st("c1", i, t)))
        time.sleep(0.001)
    if not stop.wait(5):
        sys.exit(4)
print("bye", flush=True)
"""


@pytest.mark.zenoh
@pytest.mark.timeout(10)
def test_two_processes_stream_latency_and_bad_payloads() -> None:
    n = 500
    ep = loopback()
    dec = Decoder(CarState)
    seqs: list[int] = []
    lat_ns: list[int] = []
    warm = threading.Event()

    def on_state(key: str, payload: bytes) -> None:
        t_rx = time.time_ns()
        msg = dec.decode(payload)
        if msg is None:
            return
        if msg.car_id == "warmup":
            warm.set()
            return
        seqs.append(msg.seq)
        lat_ns.append(t_rx - msg.t_processed_ns)

    with open_bus(listen=[ep], connect=[], name="parent") as bus:
        bus.subscribe(keys.all_car_states(), on_state)
        child = Child(STREAM_CHILD, ep, str(n))
        try:
            assert warm.wait(6), "no warm-up message from the child"
            bus.publish("test/go", b"")
            assert wait_until(lambda: len(seqs) >= n, 6.0), f"{len(seqs)} of {n} arrived"
            bus.publish("test/stop", b"")
            rc, err = child.finish(5)
            assert rc == 0, err
        finally:
            child.kill()
    assert seqs == list(range(n))  # none lost around the bad payloads, in order
    assert dec.dropped == {"malformed": 1, "wrong_type": 1, "schema_version": 0, "invalid": 0, "oversized": 0}
    med_ms = statistics.median(lat_ns) / 1e6
    p99_ms = sorted(lat_ns)[int(0.99 * n)] / 1e6
    print(f"\none-way latency across processes over {n} msgs: median {med_ms:.3f} ms, p99 {p99_ms:.3f} ms")
    assert 0 < med_ms < 20.0  # sanity bound only; speed targets live in benchmarks/


TOKEN_CHILD = """
import sys, time
from common.bus import open_bus
with open_bus(connect=[sys.argv[1]], listen=[], name="child") as bus:
    bus.declare_liveliness(sys.argv[2])
    print("ready", flush=True)
    time.sleep(30)
"""


@pytest.mark.zenoh
@pytest.mark.timeout(10)
def test_liveliness_token_disappears_when_process_is_killed() -> None:
    ep = loopback()
    events: queue.Queue[tuple[str, bool, float]] = queue.Queue()
    with open_bus(listen=[ep], connect=[], name="monitor") as mon:
        mon.watch_liveliness(
            keys.all_controller_liveliness(), lambda k, alive: events.put((k, alive, time.monotonic()))
        )
        child = Child(TOKEN_CHILD, ep, keys.controller_liveliness("c7"))
        try:
            child.expect("ready", 6)
            key, alive, _ = events.get(timeout=3)
            assert (key, alive) == ("up2speed/car/c7/controller", True)
            t_kill = time.monotonic()
            os.kill(child.proc.pid, signal.SIGKILL)
            key, alive, t_gone = events.get(timeout=5)
        finally:
            child.kill()
    assert (key, alive) == ("up2speed/car/c7/controller", False)
    dt = t_gone - t_kill
    print(f"\nliveliness loss seen {dt * 1e3:.1f} ms after SIGKILL")
    assert dt < 2.0  # the kernel closes the TCP link at once; no 10 s lease wait


EXIT_CHILD = """
import logging, sys
logging.basicConfig(level=logging.WARNING)
from common.bus import open_bus
bus = open_bus(connect=[sys.argv[1]], listen=[], name="forgetful")
bus.subscribe("x/**", lambda k, p: None)   # a callback subscriber: would block exit if left open
bus.declare_liveliness(sys.argv[2])
print("ready", flush=True)
# no bus.close(): the shutdown safety net must close it
"""


@pytest.mark.zenoh
@pytest.mark.timeout(10)
def test_process_that_forgets_close_still_exits_and_its_token_vanishes() -> None:
    ep = loopback()
    events: queue.Queue[tuple[str, bool]] = queue.Queue()
    with open_bus(listen=[ep], connect=[], name="monitor") as mon:
        mon.watch_liveliness("test/**", lambda k, alive: events.put((k, alive)))
        child = Child(EXIT_CHILD, ep, "test/forgetful")
        try:
            child.expect("ready", 6)
            rc, err = child.finish(5)
        finally:
            child.kill()
        assert rc == 0, err
        assert "closing the Zenoh session at exit" in err
        seen = [events.get(timeout=3), events.get(timeout=3)]
    assert seen == [("test/forgetful", True), ("test/forgetful", False)]


# ---------------------------------------------------------------------------------------------
# topologies


@pytest.mark.zenoh
@pytest.mark.timeout(10)
def test_router_mode_session_routes_between_two_clients() -> None:
    ep = loopback()
    with (
        open_bus("router", listen=[ep], connect=[], name="router") as router,
        open_bus("client", connect=[ep], name="c1") as c1,
        open_bus("client", connect=[ep], name="c2") as c2,
    ):
        alive: list[tuple[str, bool]] = []
        c2.watch_liveliness(keys.all_controller_liveliness(), lambda k, a: alive.append((k, a)))
        connect_route(c1, c2, keys.car_cmd("c1"))
        c1.declare_liveliness(keys.controller_liveliness("c1"))
        assert wait_until(lambda: alive == [(keys.controller_liveliness("c1"), True)], 5.0), alive
        # the clients only know the router: every sample above went through it
        for c in (c1, c2):
            assert [str(z) for z in c.session.info.routers_zid()] == [str(router.session.zid())]
            assert c.session.info.peers_zid() == []


@pytest.mark.zenoh
@pytest.mark.timeout(10)
def test_default_hub_processes_find_each_other_and_survive_the_hub_exiting() -> None:
    hub = loopback()  # stands in for tcp/127.0.0.1:7447 so parallel runs cannot collide
    t = time.monotonic()
    a = open_bus(default_endpoint=hub, name="a")  # gets the hub port
    t_open_a = time.monotonic() - t
    b = open_bus(default_endpoint=hub, name="b")
    c = open_bus(default_endpoint=hub, name="c")
    d = None
    try:
        route = {
            "a->b": connect_route(a, b, "t/ab"),
            "b->c": connect_route(b, c, "t/bc"),  # b and c met through a's gossip
            "c->a": connect_route(c, a, "t/ca"),
        }
        for bus in (a, b, c):  # every link stays on loopback
            links = bus.session.info.links()
            assert links and all(lk.src.startswith("tcp/127.0.0.1:") for lk in links)
            assert all(lk.dst.startswith("tcp/127.0.0.1:") for lk in links)
        a.close()  # the hub holder exits
        route["b->c after a closed"] = connect_route(b, c, "t/bc2", timeout_s=2.0)
        time.sleep(1.5)  # let b and c's reconnect backoff grow to its cap
        d = open_bus(default_endpoint=hub, name="d")  # takes the hub port over
        route["d->b"] = connect_route(d, b, "t/db", timeout_s=3.0)
        route["c->d"] = connect_route(c, d, "t/cd", timeout_s=3.0)
    finally:
        for bus in (a, b, c, d):
            if bus is not None:
                bus.close()
    print(f"\nhub holder open {t_open_a:.3f} s; " + ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in route.items()))


# ---------------------------------------------------------------------------------------------
# CLI -> bus


@pytest.mark.zenoh
@pytest.mark.timeout(10)
def test_bus_from_args_opens_and_reports_failures_as_user_errors() -> None:
    port_ep = loopback()
    args = argparse.Namespace(zenoh_mode="client", connect=[port_ep], listen=[], zenoh_config=None)
    with pytest.raises(UserError) as ei:
        bus_from_args(args)
    msg = str(ei.value)
    assert msg.startswith(f"no Zenoh router is listening at {port_ep} (start one first") and "\n" not in msg
    assert ".rs:" not in msg  # no Rust source location
    args = argparse.Namespace(zenoh_mode=None, connect=[], listen=[port_ep], zenoh_config=None)
    got: list[bytes] = []
    with bus_from_args(args, name="svc") as bus:
        bus.subscribe("t/self", lambda k, p: got.append(p))
        bus.publish("t/self", b"own")  # a session receives its own publications
        assert wait_until(lambda: got == [b"own"], 3.0)


def test_command_messages_fit_comfortably_in_one_batch() -> None:
    cmd = CarCommand(
        car_id="car-01", seq=2**40, state_seq=2**40, v_mps=1.0, omega_radps=1.0, delta_rad=0.1, stop=False,
        status="infeasible_stop", t_state_acquired_ns=2**60, t_state_processed_ns=2**60, t_received_ns=2**60,
        t_solve_start_ns=2**60, t_solve_end_ns=2**60, t_published_ns=2**60,
    )  # fmt: skip
    assert len(encode(cmd)) < 512  # far below zenoh's 65535-byte batch: one frame per message
