"""services.router and the deploy/zenoh configurations, over real Zenoh on loopback.

Every router listens on a unique free 127.0.0.1 port (the lab files' 0.0.0.0 listeners are always
replaced with --listen), multicast scouting is off everywhere. Child processes are bounded by
explicit timeouts and killed in ``finally``.
"""

from __future__ import annotations

import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from _helpers import free_port

from common import keys
from common.bus import BusConfigError, ZenohBus, make_zenoh_config, open_bus

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy" / "zenoh"
BANNER = re.compile(r"^up2speed router ([0-9a-f]+): listening on (.*) \((.*)\)$")


def wait_until(cond: Callable[[], bool], timeout_s: float, step_s: float = 0.01) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(step_s)
    return cond()


class Router:
    """``python -m services.router ARGS`` as a child; stdout lines are read on a thread."""

    def __init__(self, *args: str, cwd: Path = REPO) -> None:
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.router", *args],
            cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def banner(self, timeout_s: float = 8.0) -> re.Match[str]:
        try:
            line = self.lines.get(timeout=timeout_s)
        except queue.Empty:
            self.kill()
            assert self.proc.stderr is not None
            raise AssertionError(
                f"router printed nothing in {timeout_s} s; stderr: {self.proc.stderr.read()}"
            ) from None
        m = BANNER.match(line)
        assert m, line
        return m

    def stop(self, sig: signal.Signals, timeout_s: float = 5.0) -> tuple[int, float, list[str]]:
        t0 = time.monotonic()
        self.proc.send_signal(sig)
        try:
            rc = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"router still running {timeout_s} s after {sig.name}") from None
        dt = time.monotonic() - t0
        time.sleep(0.05)  # let the reader thread drain stdout
        rest = []
        while not self.lines.empty():
            rest.append(self.lines.get())
        return rc, dt, rest

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=5)


@pytest.fixture
def routers() -> Iterator[list[Router]]:
    started: list[Router] = []
    yield started
    for r in started:
        r.kill()


def exchange(pub: ZenohBus, sub: ZenohBus, key: str, payload: bytes, timeout_s: float = 5.0) -> list[bytes]:
    """Publish ``payload`` on ``key`` until ``sub`` receives it; return what ``sub`` received."""
    got: list[bytes] = []
    ev = threading.Event()
    handle = sub.subscribe(key, lambda k, p: (got.append(p), ev.set()))
    t0 = time.monotonic()
    try:
        while not ev.is_set():
            assert time.monotonic() - t0 < timeout_s, f"nothing arrived on {key!r} within {timeout_s} s"
            pub.publish(key, payload)
            ev.wait(0.02)
    finally:
        handle.close()
    return got


def client(ep: str, config_file: Path | None = None, name: str = "client") -> ZenohBus:
    return ZenohBus.open(make_zenoh_config("client", connect=[ep], config_file=config_file), name=name)


# ---------------------------------------------------------------------------------------------
# configuration files (no network)


def test_every_deploy_config_parses_and_says_what_it_documents() -> None:
    import zenoh

    files = sorted(DEPLOY.glob("*.json5"))
    assert {f.name for f in files} >= {
        "single-host.json5", "lab-router.json5", "lab-client.json5", "acl-router.json5",
        "acl-controller.json5", "acl-sim.json5", "acl-monitor.json5", "tls-router.json5", "tls-client.json5",
        "mtls-router.json5", "mtls-client.json5",
    }  # fmt: skip
    cfgs = {f.stem: zenoh.Config.from_file(f) for f in files}

    def get(name: str, key: str) -> object:
        return json.loads(cfgs[name].get_json(key))

    for name in cfgs:
        assert get(name, "scouting/multicast/enabled") is False, f"{name}: multicast must be off"
    assert get("lab-router", "mode") == "router"
    assert get("lab-router", "listen/endpoints") == ["tcp/0.0.0.0:7447"]
    for name in ("lab-client", "acl-controller", "acl-sim", "acl-monitor", "tls-client", "mtls-client"):
        assert get(name, "mode") == "client"
        assert get(name, "listen/endpoints") == []
        (ep,) = get(name, "connect/endpoints")  # type: ignore[misc]
        assert "ROUTER_HOST:7447" in ep, f"{name}: documented placeholder"
    assert get("tls-router", "listen/endpoints") == ["tls/0.0.0.0:7447"]
    assert get("acl-router", "access_control/enabled") is True
    assert get("acl-router", "access_control/default_permission") == "deny"
    # the example passwords of the client files are the ones in the example dictionary
    users = dict(line.split(":", 1) for line in (DEPLOY / "acl-users.example.txt").read_text().split())
    assert get("acl-router", "transport/auth/usrpwd/dictionary_file") == "deploy/zenoh/acl-users.example.txt"
    for role in ("controller", "sim", "monitor"):
        assert get(f"acl-{role}", "transport/auth/usrpwd/user") == role
        assert get(f"acl-{role}", "transport/auth/usrpwd/password") == users[role]


def test_mtls_router_file_is_what_the_router_builds_from_certificates() -> None:
    import zenoh

    from services.router.acl import access_control

    def without_nulls(x: object) -> object:
        if isinstance(x, dict):
            return {k: without_nulls(v) for k, v in x.items() if v is not None}
        if isinstance(x, list):
            return [without_nulls(v) for v in x]
        return x

    cfg = zenoh.Config.from_file(DEPLOY / "mtls-router.json5")
    shipped = without_nulls(json.loads(cfg.get_json("access_control")))
    assert shipped == access_control(["car1", "car2"]), "regenerate the access_control of mtls-router.json5"
    tls = json.loads(cfg.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] == "build/certs/ca.pem"
    client = zenoh.Config.from_file(DEPLOY / "mtls-client.json5")
    assert json.loads(client.get_json("transport/link/tls/connect_certificate")) == "build/certs/controller-car1.pem"
    # every put grant names only its own car's keys (the grants of car1 never mention car2)
    for rule in shipped["rules"]:
        if rule["id"].endswith(("-put", "-liveliness")) and "car1" in rule["id"]:
            assert all("/car1/" in k for k in rule["key_exprs"]), rule


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not on PATH")
@pytest.mark.timeout(60)
def test_make_certs_makes_one_identity_per_role_and_car_and_adds_cars_later(tmp_path: Path) -> None:
    script = str(DEPLOY / "make-certs.sh")
    out = tmp_path / "certs"

    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(["sh", script, str(out), *args], capture_output=True, text=True, timeout=30)

    assert run("--cars", "car1,car2").returncode == 0
    ids = {"sim", "scenario", "perception", "monitor", "recorder", "controller-car1", "controller-car2",
           "actuator-car1", "actuator-car2", "router"}  # fmt: skip
    assert {p.name for p in out.iterdir()} == {"ca.pem", "ca-key.pem"} | {
        f"{i}{s}" for i in ids for s in (".pem", "-key.pem")
    }
    for p in out.glob("*-key.pem"):
        assert p.stat().st_mode & 0o077 == 0, p
    subject = subprocess.run(["openssl", "x509", "-in", str(out / "controller-car2.pem"), "-noout", "-subject"],
                             capture_output=True, text=True, check=True).stdout  # fmt: skip
    assert subject.strip().replace(" ", "") == "subject=CN=controller-car2"
    ca_before = (out / "ca.pem").read_bytes()
    sim_before = (out / "sim.pem").read_bytes()
    added = run("--cars", "car3")
    assert added.returncode == 0 and "controller-car3 actuator-car3" in added.stdout
    assert (out / "ca.pem").read_bytes() == ca_before and (out / "sim.pem").read_bytes() == sim_before
    verify = subprocess.run(["openssl", "verify", "-CAfile", str(out / "ca.pem"), str(out / "controller-car3.pem")],
                            capture_output=True, text=True)  # fmt: skip
    assert verify.returncode == 0, verify.stderr
    for bad in (("--cars", "car/1"), ("--oops",)):
        r = run(*bad)
        assert r.returncode == 2 and r.stderr.startswith("error: "), (bad, r.stderr)


def test_single_host_file_equals_the_bus_defaults() -> None:
    from_file = make_zenoh_config(config_file=DEPLOY / "single-host.json5")
    default = make_zenoh_config()
    for key in (
        "mode", "listen/endpoints", "listen/exit_on_failure", "connect/endpoints", "connect/retry",
        "scouting/multicast/enabled", "scouting/gossip/enabled", "transport/shared_memory/enabled",
    ):  # fmt: skip
        assert json.loads(from_file.get_json(key)) == json.loads(default.get_json(key)), key


# ---------------------------------------------------------------------------------------------
# the router process


@pytest.mark.zenoh
@pytest.mark.timeout(10)
def test_help_and_bad_inputs_exit_2_with_a_clear_error(tmp_path: Path) -> None:
    def run(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "services.router", *args], cwd=cwd, capture_output=True, text=True,
            timeout=8, env={**os.environ, "PYTHONPATH": str(REPO)},
        )  # fmt: skip

    h = run("--help")
    assert h.returncode == 0 and "--acl" in h.stdout and "--listen ENDPOINT" in h.stdout
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'router', oops }")
    port = free_port()
    cases = [
        (("--config", str(bad)), f"error: zenoh config file '{bad}' is invalid"),
        (("--config", str(tmp_path / "missing.json5")), "does not exist or is not a file"),
        (("--zenoh-mode", "peer"), "--zenoh-mode peer: this service always runs in router mode"),
        (("--acl", "--config", str(bad)), "not allowed with argument"),
        (
            ("--listen", f"tcp/127.0.0.1:{port}", "--listen", f"tcp/127.0.0.1:{port}"),
            "Address already in use",
        ),
    ]
    for args, message in cases:
        r = run(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert message in r.stderr, (args, r.stderr)
        assert "Traceback" not in r.stderr
    empty = tmp_path / "empty-certs"
    empty.mkdir()
    for args, message in [
        (("--certs", str(tmp_path / "nope")), f"--certs {tmp_path / 'nope'}: not a directory"),
        (("--certs", str(empty)), f"--certs {empty}: no ca.pem for identity 'router'"),
        (("--acl", "--certs", str(empty)), "--acl (user/password) and --certs (mutual TLS) are mutually exclusive"),
    ]:
        r = run(*args)
        assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
    # --acl from another directory: the dictionary path is relative to the current directory
    r = run("--acl", "--listen", f"tcp/127.0.0.1:{port}", cwd=tmp_path)
    assert r.returncode == 2
    assert (
        r.stderr.startswith("error: transport/auth/usrpwd/dictionary_file = 'deploy/zenoh/acl-users.example.txt'")
        and f"current directory '{tmp_path}'" in r.stderr
    )


@pytest.mark.zenoh
@pytest.mark.timeout(10)
@pytest.mark.parametrize(("sig", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 0)])
def test_router_routes_between_two_clients_and_exits_on_signal(
    routers: list[Router], sig: signal.Signals, status: int
) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = Router("--listen", ep)
    routers.append(router)
    m = router.banner()
    zid, locs = m.group(1), m.group(2)
    assert locs == ep and "access control off" in m.group(3)
    with client(ep, name="c1") as c1, client(ep, name="c2") as c2:
        got = exchange(c1, c2, keys.car_cmd("c1"), b"hello")
        assert got[0] == b"hello"
        # both clients know only the router process: the sample went through it
        for c in (c1, c2):
            assert [str(z) for z in c.session.info.routers_zid()] == [zid]
            assert c.session.info.peers_zid() == []
        rc, dt, rest = router.stop(sig)
    assert rc == status and dt < 3.0, (rc, dt)  # Ctrl-C 130, SIGTERM 0
    assert rest == [f"up2speed router: stopped ({sig.name})"]


@pytest.mark.zenoh
@pytest.mark.timeout(10)
def test_acl_only_controller_may_publish_commands(routers: list[Router]) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = Router("--config", str(DEPLOY / "acl-router.json5"), "--listen", ep)
    routers.append(router)
    m = router.banner()
    assert m.group(2) == ep
    assert "access control on, 5 rules, default deny; user/password auth on" in m.group(3)

    # no credentials, or a wrong password: the router refuses the session, and says so in one line
    with pytest.raises(BusConfigError, match=f"^the router at {ep} refused this session .*requires credentials"):
        client(ep, name="anonymous")
    wrong = make_zenoh_config("client", connect=[ep], config_file=DEPLOY / "acl-sim.json5")
    wrong.insert_json5("transport/auth/usrpwd/password", json.dumps("not-the-password"))
    with pytest.raises(BusConfigError, match="refused this session .*user 'sim': wrong password") as ei:
        ZenohBus.open(wrong, name="wrong-password")
    assert "\n" not in str(ei.value) and ".rs:" not in str(ei.value)

    with (
        client(ep, DEPLOY / "acl-controller.json5", "controller") as ctrl,
        client(ep, DEPLOY / "acl-sim.json5", "sim") as sim,
        client(ep, DEPLOY / "acl-monitor.json5", "monitor") as mon,
    ):
        buses = {"controller": ctrl, "sim": sim, "monitor": mon}
        received: dict[str, set[bytes]] = {name: set() for name in buses}
        for name, bus in buses.items():
            bus.subscribe(keys.everything(), lambda k, p, name=name: received[name].add(p))
        alive: list[tuple[str, bool]] = []
        sim.watch_liveliness(keys.all_controller_liveliness(), lambda k, a: alive.append((k, a)))
        # allowed: controller -> cmd (received by the sim), sim -> state (received by the controller)
        assert exchange(ctrl, sim, keys.car_cmd("c1"), b"cmd from controller")[0] == b"cmd from controller"
        assert exchange(sim, ctrl, keys.car_state("c1"), b"state from sim")[0] == b"state from sim"
        token = ctrl.declare_liveliness(keys.controller_liveliness("c1"))
        assert wait_until(lambda: alive == [(keys.controller_liveliness("c1"), True)], 3.0), alive
        # denied: sim -> cmd, controller -> state, monitor -> anything; interleaved with allowed puts
        sent = [
            ("sim", keys.car_cmd("c1"), b"cmd from sim"),
            ("controller", keys.car_state("c1"), b"state from controller"),
            ("monitor", keys.car_cmd("c1"), b"cmd from monitor"),
            ("sim", keys.car_state("c1"), b"state from sim 2"),
            ("controller", keys.car_cmd("c1"), b"cmd from controller 2"),
        ]
        allowed = {b"state from sim 2", b"cmd from controller 2"}
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            for who, key, payload in sent:
                buses[who].publish(key, payload)
            time.sleep(0.02)
        time.sleep(0.1)
        for name in buses:
            # a session's own puts reach its own subscribers locally, without the router: leave them out
            from_others = (
                received[name] - {p for who, _, p in sent if who == name} - {b"cmd from controller", b"state from sim"}
            )
            want = {p for who, _, p in sent if who != name and p in allowed}
            assert from_others == want, (name, from_others)
        # a subscriber declared after an earlier one on the same key was undeclared still gets data
        # (needs declare_subscriber allowed on egress too, see acl-router.json5)
        assert exchange(sim, ctrl, keys.car_state("c1"), b"again")[0] == b"again"
        token.undeclare()
        assert wait_until(lambda: alive[-1:] == [(keys.controller_liveliness("c1"), False)], 3.0), alive
    rc, _, _ = router.stop(signal.SIGINT)
    assert rc == 130


def _openssl() -> str | None:
    return shutil.which("openssl")


@pytest.mark.zenoh
@pytest.mark.timeout(10)
@pytest.mark.skipif(_openssl() is None, reason="openssl is not on PATH: cannot make throwaway TLS certificates")
def test_tls_router_and_client_with_generated_certificates(
    routers: list[Router], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # the shipped files name build/certs/...; generate there, inside a temporary working directory
    made = subprocess.run(
        ["sh", str(DEPLOY / "make-certs.sh"), "build/certs"], cwd=tmp_path, capture_output=True, text=True,
        timeout=8,
    )  # fmt: skip
    assert made.returncode == 0, made.stderr
    certs = tmp_path / "build" / "certs"
    assert sorted(p.name for p in certs.iterdir()) == ["ca-key.pem", "ca.pem", "router-key.pem", "router.pem"]
    assert (certs / "router-key.pem").stat().st_mode & 0o077 == 0  # private key not readable by others

    ep = f"tls/127.0.0.1:{free_port()}"
    router = Router("--config", str(DEPLOY / "tls-router.json5"), "--listen", ep, cwd=tmp_path)
    routers.append(router)
    assert router.banner().group(2) == ep
    monkeypatch.chdir(tmp_path)  # the client file's root_ca_certificate is relative too
    with client(ep, DEPLOY / "tls-client.json5", "a") as a, client(ep, DEPLOY / "tls-client.json5", "b") as b:
        assert exchange(a, b, keys.car_state("c1"), b"over tls")[0] == b"over tls"
        links = [str(link.dst) for link in a.session.info.links()]
        assert links == [ep], links
    # a client that does not trust the CA (no root_ca_certificate: system roots only) is refused
    with pytest.raises(BusConfigError, match="refused this session .*not trusted here"):
        open_bus("client", connect=[ep], name="untrusting")
    # and plain TCP to the TLS port gets nowhere
    with pytest.raises(BusConfigError, match="refused this session"):
        open_bus("client", connect=[ep.replace("tls/", "tcp/")], name="plain")
    rc, _, _ = router.stop(signal.SIGTERM)
    assert rc == 0
