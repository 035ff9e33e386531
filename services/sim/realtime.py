"""The real-time run behind ``python -m services.sim``: bus, sim node, controller processes, report."""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import msgspec

from common import keys
from common.bus import BusClosedError
from common.cli import CERTS_ENV, EXIT_INTERRUPTED, bus_from_args, certs_dir
from common.errors import UserError
from common.lifecycle import child_env, freeze_heap
from common.logs import LOG_LEVEL_ENV
from services.sim.runtime import SimNode

if TYPE_CHECKING:
    from services.sim.__main__ import InProcessConfig

REPO = Path(__file__).resolve().parent.parent.parent


def child_bus_flags(args: argparse.Namespace) -> list[str]:
    """Bus flags for spawned processes: connect to where the sim listens (or the shared default). With
    ``--certs`` every child gets the same directory and presents its own identity's certificate (its bus
    name: ``controller-<car>``, ``actuator-<car>``, ``perception``), so the router's access control grants
    each only its own role."""
    flags: list[str] = []
    certs = certs_dir(args)
    if args.zenoh_config:
        flags += ["--zenoh-config", args.zenoh_config]
    if args.zenoh_mode:
        flags += ["--zenoh-mode", "client" if args.zenoh_mode == "router" else args.zenoh_mode]
    if certs:
        flags += ["--certs", str(Path(certs).resolve())]
    targets = [ep.replace("0.0.0.0", "127.0.0.1") for ep in args.listen] or list(args.connect)
    for ep in targets:
        flags += ["--connect", ep]
    if (args.listen or args.connect) and not certs:
        flags += ["--listen", "tcp/127.0.0.1:0"]
    return flags


def spawn(module_args: list[str], log_name: str, args: argparse.Namespace) -> subprocess.Popen:
    """Start ``python -m <module_args> <bus flags>`` with this checkout on the path. The child ends when
    this process dies, however it dies (common.lifecycle)."""
    env = child_env()
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    certs = certs_dir(args)
    if certs:
        env[CERTS_ENV] = str(Path(certs).resolve())  # for children whose parser does not pass --certs on
    out: Any = subprocess.DEVNULL
    if args.log_dir:
        args.log_dir.mkdir(parents=True, exist_ok=True)
        out = open(args.log_dir / f"{log_name}.log", "w")  # noqa: SIM115 (closed with the process)
    return subprocess.Popen(
        [sys.executable, "-m", *module_args, *child_bus_flags(args)],
        stdout=out,
        stderr=subprocess.STDOUT if args.log_dir else None,
        env=env,
    )


def spawn_controllers(car_ids: list[str], args: argparse.Namespace, cmd_latency_ms: float) -> list[subprocess.Popen]:
    return [
        spawn(
            [
                "services.controller",
                "--car",
                cid,
                "--cmd-latency-ms",
                f"{cmd_latency_ms:.3f}",
                "--predict" if args.predict else "--no-predict",
            ],
            f"controller-{cid}",
            args,
        )
        for cid in car_ids
    ]


def stop_processes(procs: list[subprocess.Popen], timeout_s: float = 5.0) -> None:
    # SIGTERM, not SIGINT: every service shuts down cleanly on it, and a child still importing its modules
    # ends quietly instead of printing a KeyboardInterrupt traceback.
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    for p in procs:
        try:
            p.wait(max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()  # SIGKILL cannot be refused; on a loaded machine reaping may take seconds


def wait_for_controllers(bus: Any, car_ids: list[str], timeout_s: float, procs: list[subprocess.Popen]) -> None:
    """Block until every car's controller liveliness token is seen. Raise UserError when a spawned process
    exits first, or when no further controller has appeared for ``timeout_s``: each one that appears gives the
    rest another ``timeout_s`` (twenty controllers importing numba and zenoh on two cores take longer to come
    up than one, and a fixed total would fail a large run that is only slow)."""
    alive: set[str] = set()
    ev = threading.Event()
    lock = threading.Lock()
    last_new = [time.monotonic()]  # when the newest controller appeared (or the wait began)

    def on_token(key: str, up: bool) -> None:
        try:
            cid = keys.parse_car_id(key)
        except ValueError:
            return
        with lock:
            if up and cid in car_ids and cid not in alive:
                last_new[0] = time.monotonic()
            (alive.add if up else alive.discard)(cid)
            if set(car_ids) <= alive:
                ev.set()

    sub = bus.watch_liveliness(keys.all_controller_liveliness(), on_token)
    try:
        while not ev.wait(0.05):
            dead = [p for p in procs if p.poll() is not None]
            if dead:
                cmd = dead[0].args  # [python, -m, module, --car, ID, ...] as spawn() made it
                what = " ".join(map(str, cmd[2:5])) if isinstance(cmd, list) else "a spawned process"
                raise UserError(f"{what} exited with status {dead[0].returncode} before the run started")
            with lock:
                quiet_s = time.monotonic() - last_new[0]
                missing = sorted(set(car_ids) - alive)
                some = bool(alive & set(car_ids))
            if quiet_s > timeout_s and missing:
                since = "the last one appeared" if some else "the wait began"
                raise UserError(
                    f"no controller appeared for car(s) {', '.join(missing)} within {timeout_s:g} s of when "
                    f"{since} (start: python -m services.controller --car {missing[0]}; a slow start needs a "
                    "longer --wait-controllers-s)"
                )
    finally:
        sub.close()


def format_report(summary: dict, latency_text: str) -> str:
    from services.sim.__main__ import format_summary

    lines = [format_summary(summary)]
    extra = [
        f"{cid}: watchdog trips {c['watchdog_trips']}, stop commands {c['stop_commands']}, "
        f"commands applied {c['commands_applied']}"
        for cid, c in summary["cars"].items()
    ]
    lines += extra
    lines.append(f"late steps {summary['late_steps']}, dropped messages {summary['dropped_messages']}")
    lines.append("")
    lines.append("latency (thesis Table 7.1 rows; wall-clock stamps at every hop):")
    lines.append(latency_text)
    return "\n".join(lines)


def run_realtime(cfg: InProcessConfig, args: argparse.Namespace) -> int:
    """Run the scenario in real time over the bus; returns the exit status."""
    sc = cfg.scenario
    if cfg.plot_path or cfg.trace_path:
        raise UserError("--plot and --trace are for --inprocess runs (real-time runs record with --rerun save:PATH)")
    if not (1.0 <= args.wait_controllers_s <= 300):
        raise UserError(f"--wait-controllers-s: expected 1..300, got {args.wait_controllers_s}")
    try:
        camera_args = shlex.split(args.camera_args)
    except ValueError as exc:
        raise UserError(f"--camera-args {args.camera_args!r}: {exc}") from None
    if args.perception == "sim":
        _check_camera_frame(sc, camera_args)
    car_ids = [c.id for c in sc.cars]
    if args.actuator == "dry-run":
        _ensure_firmware_core()
    from services.sim.__main__ import log_start

    log_start(cfg, args)
    viz = None
    if args.rerun.enabled:
        from common.viz import Viz

        viz = Viz.from_target(args.rerun)
        viz.log_metadata(msgspec.to_builtins(sc), {"tool": "services.sim", "rerun_hz": args.rerun_hz})
    procs: list[subprocess.Popen] = []
    stop = threading.Event()
    interrupted = False
    old = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    old_env = os.environ.get(LOG_LEVEL_ENV)
    os.environ[LOG_LEVEL_ENV] = _child_log_level(args)  # the default --log-level of the processes spawned
    try:
        with bus_from_args(args, name="sim") as bus:
            node = SimNode(
                bus,
                sc,
                viz=viz,
                viz_hz=args.rerun_hz,
                states="truth" if args.perception == "sim" else "sim",
                actuation="actuator" if args.actuator == "dry-run" else "direct",
            )
            duration = _run_bound_s(cfg, node)
            node.start()
            if args.perception == "sim":
                procs.append(spawn(["services.perception", "run", "--source", "sim", *camera_args], "perception", args))
            if args.actuator == "dry-run":
                procs += [
                    spawn(["services.actuator_ble", "--car", cid, "--dry-run"], f"actuator-{cid}", args)
                    for cid in car_ids
                ]
            if args.controllers == "spawn":
                procs += spawn_controllers(car_ids, args, sc.sim.cmd_latency_ms)
            announcer = threading.Thread(target=_announce_until, args=(node, stop), daemon=True)
            announcer.start()
            if not cfg.quiet:
                print(f"waiting for controllers of {', '.join(car_ids)} ...", flush=True)
            wait_for_controllers(bus, car_ids, args.wait_controllers_s, procs)
            if not cfg.quiet:
                until = (
                    "until every car has finished its laps, collided or is trapped, " if sc.sim.stop_when_done else ""
                )
                print(
                    f"running '{sc.name}' at {1 / sc.sim.dt_s:.0f} Hz {until}for at most {duration:.1f} s", flush=True
                )
            freeze_heap()  # no 30 ms full collection over the start-up's objects in the middle of a step
            try:
                node.run(duration, stop, until_done=sc.sim.stop_when_done)
            except KeyboardInterrupt:
                interrupted = True  # report what we have, then exit 130
            stop.set()
            summary = node.summary()
            node.close()
    finally:
        stop.set()
        signal.signal(signal.SIGTERM, old)
        if old_env is None:
            os.environ.pop(LOG_LEVEL_ENV, None)
        else:
            os.environ[LOG_LEVEL_ENV] = old_env
        stop_processes(procs)
        if viz is not None:
            viz.close()
    if cfg.summary_path:
        cfg.summary_path.write_text(json.dumps(summary, indent=2))
    if not cfg.quiet:
        print(format_report(summary, node.latency.format()))
        if cfg.summary_path:
            print(f"summary: {cfg.summary_path}")
        if args.rerun.enabled and args.rerun.mode == "save":
            print(f"recording: {args.rerun.path} (open with: rerun {args.rerun.path})")
    if interrupted:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    from services.sim.__main__ import exit_status

    return exit_status(summary)


def _run_bound_s(cfg: InProcessConfig, node: SimNode) -> float:
    """The longest the run lasts [s]: --duration, else the scenario's sim.duration_s, else the in-process
    simulator's default (services.sim.core.default_duration_s, from the controllers' planned laps)."""
    sc = cfg.scenario
    if cfg.duration_s:
        return cfg.duration_s
    if sc.sim.duration_s:
        return sc.sim.duration_s
    from services.sim.core import default_duration_s, make_controller

    return default_duration_s(sc, node.world.track, [make_controller(sc, node.world, c) for c in sc.cars])


def _child_log_level(args: argparse.Namespace) -> str:
    """Spawned processes log into --log-dir at the sim's level; into this terminal only warnings and errors
    unless the sim's level asks for less (their start-up lines would bury the run's own output)."""
    level = getattr(args, "log_level", "INFO")
    if args.log_dir is None and level in ("DEBUG", "INFO"):
        return "WARNING"
    return level


def _ensure_firmware_core() -> None:
    """Build the firmware core here, once, before the per-car bridges start and would each wait for it."""
    from services.actuator_ble.core_build import ensure_core_library
    from services.actuator_ble.core_ffi import CoreLibraryMissing

    try:
        ensure_core_library()
    except CoreLibraryMissing as exc:
        raise UserError(f"--actuator dry-run needs the firmware core: {exc}") from None


def _check_camera_frame(sc: Any, camera_args: list[str]) -> None:
    """The circuit must fit one synthetic-camera frame at the resolution the camera will use."""
    from common.geometry import build_track, camera_frame_check, place_obstacles

    res = camera_args[camera_args.index("--resolution") + 1] if "--resolution" in camera_args[:-1] else "1280x720"
    w, _, h = res.lower().partition("x")
    if not (w.isdigit() and h.isdigit()):
        return  # the camera service reports a bad --resolution itself
    tr = build_track(sc.track)
    problem = camera_frame_check(
        tr, [(o.x_m, o.y_m, o.radius_m) for o in place_obstacles(tr, sc.obstacles)], int(w), int(h)
    )
    if problem:
        raise UserError(f"--perception sim: {problem}")


def _announce_until(node: SimNode, stop: threading.Event) -> None:
    """Serve the scenario while waiting for controllers (the run loop announces by itself later). The bus may
    close under it (the wait gave up with an error, or Ctrl-C): then it ends quietly, the error is the main
    thread's to report."""
    while not stop.wait(0.25):
        if node.steps:
            return
        try:
            node.announce()
        except BusClosedError:
            return


def serve_scenario(cfg: InProcessConfig, args: argparse.Namespace) -> int:
    """Publish the scenario every 0.5 s until Ctrl-C / SIGTERM (the lab: no simulated plant)."""
    from common.config import to_json
    from common.messages import ScenarioAnnouncement, encode

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    payload = to_json(cfg.scenario)
    with bus_from_args(args, name="scenario") as bus:
        if not cfg.quiet:
            cars = ", ".join(c.id for c in cfg.scenario.cars)
            print(f"serving scenario '{cfg.scenario.name}' ({cars}); Ctrl-C to stop", flush=True)
        key = keys.world_scenario()
        publisher, seq = bus.publisher_id(key), 0
        try:
            while True:
                seq += 1
                msg = ScenarioAnnouncement(
                    scenario_json=payload, t_published_ns=time.time_ns(), seq=seq, publisher_id=publisher
                )
                bus.publish(key, encode(msg))
                if stop.wait(0.5):
                    break
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED
    return 0
