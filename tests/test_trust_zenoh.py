"""Attacks on real Zenoh over loopback: the access-controlled router (mutual TLS, one identity per car), a
2-car real-time run under attack with and without it, and kill -9 of the sim.

Unique ports, multicast off, every child bounded in time and killed in ``finally``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from _helpers import free_port

from common import keys
from common.bus import BusConfigError, Credentials, ZenohBus, open_bus
from common.config import load_scenario, replace, to_json
from common.messages import (
    CarCommand,
    CarState,
    ControllerStatus,
    Decoder,
    ScenarioAnnouncement,
    WorldStates,
    encode,
)

pytestmark = [
    pytest.mark.zenoh,
    pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is needed to make certificates"),
]
REPO = Path(__file__).resolve().parent.parent
MAKE_CERTS = REPO / "deploy" / "zenoh" / "make-certs.sh"
YEAR_NS = 365 * 24 * 3600 * 10**9


def py(*args: str, **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen([sys.executable, *args], cwd=REPO, env=env, **kw)


def wait_for(pred: Callable[[], bool], timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def make_certs(tmp_path: Path, cars: str = "car1,car2") -> Path:
    out = tmp_path / "certs"
    r = subprocess.run(["sh", str(MAKE_CERTS), str(out), "--cars", cars], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return out


@contextmanager
def router(certs: Path, ep: str) -> Iterator[subprocess.Popen]:
    proc = py("-m", "services.router", "--certs", str(certs), "--listen", ep, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "access control on" in line and "mutual TLS" in line and "cars car1, car2" in line, line
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(5)


def as_identity(certs: Path, ep: str, identity: str) -> ZenohBus:
    return open_bus(connect=[ep], credentials=Credentials(certs, identity), name=identity)


def children_of(pid: int) -> list[int]:
    """Live processes whose parent is ``pid`` (Linux /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid and fields[0] != "Z":
                out.append(int(d.name))
    return out


def alive(pid: int) -> bool:
    """Running (a zombie waiting for its reaper has ended)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def kill_all(procs: list[subprocess.Popen], pids: list[int]) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait(5)
    for pid in pids:
        if alive(pid):
            os.kill(pid, signal.SIGKILL)


def _cmd(car: str, seq: int, pid: str, *, v: float = 0.8, delta: float = 0.45, stop: bool = False) -> CarCommand:
    t = time.time_ns()
    return CarCommand(car_id=car, seq=seq, state_seq=seq, v_mps=v, omega_radps=0.0, delta_rad=delta, stop=stop,
                      status="solved", t_state_acquired_ns=t, t_state_processed_ns=t, t_received_ns=t,
                      t_solve_start_ns=t, t_solve_end_ns=t, t_published_ns=t, publisher_id=pid)  # fmt: skip


def _state(car: str, seq: int, x: float, y: float, t_ns: int, pid: str) -> CarState:
    return CarState(car_id=car, seq=seq, x_m=x, y_m=y, theta_rad=0.0, v_mps=0.0, omega_radps=0.0, t_acquired_ns=t_ns,
                    t_processed_ns=t_ns, source="sim", publisher_id=pid)  # fmt: skip


# ---------------------------------------------------------------------------------------------------------
# the router's access control


@pytest.mark.timeout(60)
def test_each_forbidden_publish_is_refused_by_the_router(tmp_path: Path) -> None:
    certs = make_certs(tmp_path)
    # a certificate the CA signed for a name the access control does not know
    subprocess.run(
        "printf 'basicConstraints=critical,CA:FALSE\\nextendedKeyUsage=clientAuth\\n' > intruder.ext && "
        "openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -keyout intruder-key.pem "
        "-out intruder.csr -subj /CN=intruder && openssl x509 -req -in intruder.csr -CA ca.pem -CAkey ca-key.pem "
        "-CAcreateserial -out intruder.pem -days 1 -extfile intruder.ext",
        shell=True, cwd=certs, check=True, capture_output=True, timeout=30,
    )  # fmt: skip
    ep = f"tls/127.0.0.1:{free_port()}"
    c1, c2 = "car1", "car2"
    attempts = [  # (identity, key, allowed)
        ("controller-car1", keys.car_cmd(c1), True),
        ("controller-car1", keys.car_status(c1), True),
        ("controller-car1", keys.car_cmd(c2), False),  # another car's commands
        ("controller-car1", keys.world_scenario(), False),  # a scenario
        ("controller-car1", keys.car_state(c1), False),  # states
        ("controller-car1", keys.world_states(), False),  # the neighbours' states
        ("controller-car1", keys.car_actuation(c1), False),
        ("controller-car2", keys.car_cmd(c2), True),
        ("controller-car2", keys.car_cmd(c1), False),
        ("sim", keys.car_state(c1), True),
        ("sim", keys.car_truth(c2), True),
        ("sim", keys.car_timing(c1), True),
        ("sim", keys.world_scenario(), True),
        ("sim", keys.world_status(), True),
        ("sim", keys.world_states(), True),
        ("sim", keys.car_cmd(c1), False),
        ("scenario", keys.world_scenario(), True),
        ("scenario", keys.car_state(c1), False),
        ("perception", keys.car_state(c2), True),
        ("perception", keys.world_states(), True),
        ("actuator-car1", keys.world_states(), False),
        ("perception", keys.car_cmd(c1), False),
        ("perception", keys.world_scenario(), False),
        ("actuator-car1", keys.car_actuation(c1), True),
        ("actuator-car1", keys.car_timing(c1), True),
        ("actuator-car1", keys.car_bridge_status(c1), True),
        ("actuator-car1", keys.car_cmd(c1), False),  # the bridge cannot drive its own car
        ("actuator-car1", keys.car_actuation(c2), False),
        ("recorder", keys.world_scenario(), False),
        ("intruder", keys.car_cmd(c1), False),
    ]
    with router(certs, ep):
        # no certificate at all: the session is refused, with a one-line reason
        with pytest.raises(BusConfigError, match=r"^the router at tls/127\.0\.0\.1:\d+ refused this session"):
            open_bus(mode="client", connect=[ep], name="anonymous")
        buses: dict[str, ZenohBus] = {}
        try:
            for ident in sorted({a[0] for a in attempts} | {"monitor"}):
                buses[ident] = as_identity(certs, ep, ident)
            got: dict[str, set[bytes]] = {"monitor": set(), "sim": set()}
            for watcher, seen in got.items():
                buses[watcher].subscribe(keys.everything(), lambda k, p, seen=seen: seen.add(p))
            tokens: list[tuple[str, bool]] = []
            buses["monitor"].watch_liveliness(keys.all_controller_liveliness(), lambda k, a: tokens.append((k, a)))
            time.sleep(0.5)
            buses["controller-car1"].declare_liveliness(keys.controller_liveliness(c1))
            buses["controller-car1"].declare_liveliness(keys.controller_liveliness(c2))  # another car's token
            for _ in range(20):
                for ident, key, _allowed in attempts:
                    buses[ident].publish(key, f"{ident} -> {key}".encode())
                buses["monitor"].publish(keys.car_cmd(c1), b"monitor -> cmd")
                time.sleep(0.02)
            time.sleep(0.3)
            for watcher, seen in got.items():
                # a session's own puts reach its own subscribers locally: judge what came from the others
                want = {f"{i} -> {k}".encode() for i, k, ok in attempts if ok and i != watcher}
                sent = {f"{i} -> {k}".encode() for i, k, _ in attempts if i != watcher}
                sent |= {b"monitor -> cmd"} if watcher != "monitor" else set()
                assert seen & sent == want, (watcher, sorted(seen & sent ^ want))
            assert tokens == [(keys.controller_liveliness(c1), True)]
        finally:
            for b in buses.values():
                b.close()


# ---------------------------------------------------------------------------------------------------------
# 2-car real-time runs under attack


def _moving(speeds: dict[str, float]) -> bool:
    return all(speeds.get(c, 0.0) > 0.2 for c in ("car1", "car2"))


@pytest.mark.timeout(120)
def test_spawned_two_car_run_under_access_control_survives_forgeries_through_the_acl(tmp_path: Path) -> None:
    """The sim spawns its controllers with their own certificates; a stolen controller-car1 certificate, the
    perception's and the monitor's try to drive car2, rewrite the world and inject states: the router refuses
    all of it, no car collides or is silenced."""
    certs = make_certs(tmp_path)
    ep = f"tls/127.0.0.1:{free_port()}"
    s_json = tmp_path / "s.json"
    procs: list[subprocess.Popen] = []
    pids: list[int] = []
    with router(certs, ep):
        sim = py("-m", "services.sim", "--cars", "2", "--certs", str(certs), "--connect", ep, "--duration", "7",
                 "--summary", str(s_json), "--quiet", "--log-dir", str(tmp_path / "logs"),
                 stderr=subprocess.PIPE, text=True)  # fmt: skip
        procs.append(sim)
        speeds: dict[str, float] = {}
        dec = Decoder(CarState)

        def on_state(key: str, payload: bytes) -> None:
            st = dec.decode(payload)
            if st is not None:
                speeds[st.car_id] = st.v_mps

        try:
            with (
                as_identity(certs, ep, "monitor") as mon,
                as_identity(certs, ep, "controller-car1") as stolen,
                as_identity(certs, ep, "perception") as cam,
            ):
                mon.subscribe(keys.all_car_states(), on_state)
                assert wait_for(lambda: _moving(speeds), 60), f"cars never got going: {speeds}"
                pids = children_of(sim.pid)
                assert len(pids) == 2, pids
                sc = load_scenario("lab")
                empty = encode(ScenarioAnnouncement(scenario_json=to_json(replace(sc, obstacles=[])),
                                                    t_published_ns=time.time_ns(), seq=2**40))  # fmt: skip
                for k in range(150):  # 1.5 s
                    stolen.publish(keys.car_cmd("car2"), encode(_cmd("car2", 2**40 + k, "evil/1")))
                    stolen.publish(keys.world_scenario(), empty)
                    stolen.publish(keys.car_state("car2"), encode(_state("car2", 2**40 + k, 50.0, 50.0,
                                                                         time.time_ns(), "evil/2")))  # fmt: skip
                    cam.publish(keys.car_cmd("car1"), encode(_cmd("car1", 2**40 + k, "evil/3")))
                    mon.publish(keys.world_scenario(), empty)
                    time.sleep(0.01)
            _, err = sim.communicate(timeout=60)
            assert sim.returncode in (0, 3), err
            assert wait_for(lambda: not any(alive(p) for p in pids), 5.0), "spawned controllers still running"
        finally:
            kill_all(procs, pids)
    s = json.loads(s_json.read_text())
    assert not s["collided_any"], s["cars"]
    for cid in ("car1", "car2"):
        assert s["cars"][cid]["watchdog_trips"] == 0 and s["cars"][cid]["foreign_commands"] == 0
    assert s["counters"]["foreign_source"] == 0 and s["counters"]["seq_jump"] == 0  # nothing got through


@pytest.mark.timeout(120)
def test_hidden_attacks_on_an_open_two_car_run_end_without_collision_or_silenced_car(tmp_path: Path) -> None:
    """No access control: anyone on the bus sends future- and past-dated states (50 m away) on the cars' keys
    and in WorldStates, forged sequence numbers (their own publisher ids and the real ones), commands of their
    own and a scenario without obstacles. Every one is dropped and counted; the run is what it would have
    been."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    s_json = tmp_path / "s.json"
    sim = py("-m", "services.sim", "--cars", "2", "--listen", ep, "--connect", ep, "--duration", "8",
             "--summary", str(s_json), "--quiet", stderr=subprocess.PIPE, text=True)  # fmt: skip
    pids: list[int] = []
    speeds: dict[str, float] = {}
    real_cmd_pid: dict[str, str] = {}
    real_state_pid: dict[str, str] = {}
    statuses: dict[str, ControllerStatus] = {}
    sdec, cdec, tdec = Decoder(CarState), Decoder(CarCommand), Decoder(ControllerStatus)
    lock = threading.Lock()

    def on_state(key: str, payload: bytes) -> None:
        st = sdec.decode(payload)
        if st is not None and not st.publisher_id.startswith("evil") and abs(st.x_m) < 20:
            with lock:
                speeds[st.car_id] = st.v_mps
                real_state_pid[st.car_id] = st.publisher_id

    real_world_pid: list[str] = []
    wdec = Decoder(WorldStates)

    def on_world(key: str, payload: bytes) -> None:
        w = wdec.decode(payload)
        if w is not None and not w.publisher_id.startswith("evil") and not real_world_pid:
            real_world_pid.append(w.publisher_id)

    real_stops: dict[str, int] = {"car1": 0, "car2": 0}  # stop commands of the real controllers (no scenario yet)

    def on_cmd(key: str, payload: bytes) -> None:
        c = cdec.decode(payload)
        if c is not None and not c.publisher_id.startswith("evil") and c.seq < 2**40:
            real_cmd_pid.setdefault(c.car_id, c.publisher_id)
            if c.publisher_id == real_cmd_pid[c.car_id] and c.stop:
                real_stops[c.car_id] += 1

    def on_status(key: str, payload: bytes) -> None:
        st = tdec.decode(payload)
        if st is not None:
            statuses[st.car_id] = st

    try:
        with open_bus(connect=[ep], listen=["tcp/127.0.0.1:0"], name="attacker") as bus:
            bus.subscribe(keys.all_car_states(), on_state)
            bus.subscribe(keys.all_car_cmds(), on_cmd)
            bus.subscribe(keys.all_car_statuses(), on_status)
            bus.subscribe(keys.world_states(), on_world)
            assert wait_for(lambda: _moving(speeds) and len(real_cmd_pid) == 2 and real_world_pid, 60), (
                f"never got going: {speeds}"
            )
            pids = children_of(sim.pid)
            sc = load_scenario("lab")
            empty = encode(ScenarioAnnouncement(scenario_json=to_json(replace(sc, obstacles=[])),
                                                t_published_ns=time.time_ns(), seq=2**40))  # fmt: skip
            t_end = time.monotonic() + 3.0
            k = 0
            while time.monotonic() < t_end:
                now = time.time_ns()
                for cid in ("car1", "car2"):
                    for t, who in (
                        (now + 10 * YEAR_NS, "evil/1"),
                        (now + 10 * YEAR_NS, real_state_pid[cid]),
                        (now - 10 * 10**9, "evil/1"),
                        (now - 10 * 10**9, real_state_pid[cid]),
                    ):
                        bus.publish(keys.car_state(cid), encode(_state(cid, 2**40 + k, 50.0, 50.0, t, who)))
                        # the same in a WorldStates of both cars, from us and with the real source's id
                        forged = tuple(_state(c, 2**40 + k, 50.0, 50.0, t, who) for c in ("car1", "car2"))
                        for w_who in ("evil/4", real_world_pid[0]):
                            w = WorldStates(states=forged, seq=2**40 + k, t_published_ns=now, publisher_id=w_who)
                            bus.publish(keys.world_states(), encode(w))
                    bus.publish(keys.car_cmd(cid), encode(_cmd(cid, 1 + k, "evil/2")))  # v 0.8, full lock
                    if k % 15 == 0:  # every 150 ms: stop with seq 2**63, from us and with the real id
                        for who in ("evil/3", real_cmd_pid[cid]):
                            bus.publish(keys.car_cmd(cid), encode(_cmd(cid, 2**63, who, v=0.0, stop=True)))
                if k % 10 == 0:
                    bus.publish(keys.world_scenario(), empty)
                k += 1
                time.sleep(0.01)
            seen = {cid: statuses[cid].counters for cid in ("car1", "car2")} if len(statuses) == 2 else statuses
            _, err = sim.communicate(timeout=60)
            assert sim.returncode in (0, 3), err
            assert wait_for(lambda: not any(alive(p) for p in pids), 5.0), "spawned controllers still running"
    finally:
        kill_all([sim], pids)
    s = json.loads(s_json.read_text())
    assert not s["collided_any"], s["cars"]
    for cid in ("car1", "car2"):
        car = s["cars"][cid]
        # no forged stop was applied: every stop the car took is one its own controller sent
        assert car["watchdog_trips"] == 0 and car["stop_commands"] <= real_stops[cid], (car, real_stops)
        assert car["foreign_commands"] >= 250 and car["seq_jump_commands"] >= 15, car
    for cid, c in seen.items():  # the controllers' status messages carry their counters
        # The own state comes in the WorldStates, the own key unsubscribed: the forged WorldStates are dropped by
        # their source gate (another publisher; the real one's id with a sequence jump), whatever they carry.
        assert c["foreign_source"] >= 250 and c["seq_jump"] >= 250, (cid, c)
        assert c["resyncs"] == 0, (cid, c)


# ---------------------------------------------------------------------------------------------------------
# no orphans


@pytest.mark.timeout(90)
def test_kill_9_of_the_sim_leaves_no_spawned_process(tmp_path: Path, core: object) -> None:
    """Controller, perception and BLE bridge spawned by the sim all end within seconds of a kill -9."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    sim = py("-m", "services.sim", "--cars", "1", "--perception", "sim", "--actuator", "dry-run", "--listen", ep,
             "--connect", ep, "--duration", "60", stdout=subprocess.PIPE, stderr=subprocess.PIPE,
             text=True)  # fmt: skip
    pids: list[int] = []
    try:
        assert sim.stdout is not None
        started = [False]

        def read() -> None:
            for line in sim.stdout:  # type: ignore[union-attr]
                if line.startswith("running"):
                    started[0] = True

        threading.Thread(target=read, daemon=True).start()
        assert wait_for(lambda: started[0], 60), "the run never started"
        pids = children_of(sim.pid)
        assert len(pids) == 3, pids  # perception, bridge, controller
        sim.send_signal(signal.SIGKILL)
        sim.wait(5)
        t0 = time.monotonic()
        assert wait_for(lambda: not any(alive(p) for p in pids), 10.0), [p for p in pids if alive(p)]
        print(f"\nall {len(pids)} children ended {time.monotonic() - t0:.2f} s after kill -9 of the sim")
    finally:
        kill_all([sim], pids)
