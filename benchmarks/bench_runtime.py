"""Runtime benchmark: on-time cycles at scale, CPU, latency through Zenoh across processes, delay compensation.

    python benchmarks/bench_runtime.py [--json PATH] [--runs 20@50,12@100,4@100] [--duration S]

1. Scale: ``python -m services.sim --cars N --set sim.dt_s=DT`` (``lab``, one controller process per car)
   for each N@HZ of ``--runs``: the summary's ``on_time_fraction`` (a cycle is on time when the first command
   answering a published state is applied within one step of it), late sim steps, collisions, the CPU of the
   whole process tree (start-up included) and the controllers' own CPU per state (steady state, from their
   status), state -> command from the timing records on the bus (state published by the sim -> command
   received by the sim, first answers only). Targets: 20 cars at 50 Hz and 12 cars at 100 Hz with
   on_time_fraction >= 0.99; 4 cars at 100 Hz with state -> command p99 <= 5 ms.
2. State-in -> command-out, one car: this process publishes CarState at 100 Hz to a controller *process*
   and times the CarCommand that comes back (wall clock, same host).
3. Controller service CPU per own state without Zenoh: a ControllerNode on the in-memory bus fed the states
   of every car of ``four_cars`` (decode, trust checks, prediction, step, encode, publish), with the share
   of the step (``ControlAgent.solve``); the rest of the process cost in item 1 is Zenoh's and the kernel's.
4. Delay compensation on ``lab`` with 60 ms state age and heading from consecutive positions (the
   thesis' camera), through the real service logic on the deterministic in-memory bus: with and
   without prediction, side by side.
5. The floor under item 1's CPU per state (``--floor CARS@HZ``, default 20@50): this process replays the
   WorldStates of an in-process run of ``lab`` with that many cars at that rate to one process, alternately
   the controller of car1 and ``benchmarks/floor_peer.py`` (the same bus; it only decodes each WorldStates and
   publishes a prebuilt command), and reads each process's CPU over the steady part from its threads'
   schedstat (Linux). The difference is what the controller's own work costs in a process that sleeps between
   states; the floor is Zenoh's threads, the interpreter and the kernel waking for one message.

The machine is shared with whatever else runs: the figures are those of this run, not of a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from common import keys  # noqa: E402
from common.bus import Bus, open_bus  # noqa: E402
from common.config import Scenario, load_scenario, to_json  # noqa: E402
from common.messages import (  # noqa: E402
    CarCommand,
    CarState,
    Decoder,
    ScenarioAnnouncement,
    TimingRecord,
    WorldStates,
    encode,
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(REPO))


def _announce(bus: Bus, sc: Scenario, seconds: float) -> None:
    """Publish ``sc``'s announcement every 50 ms for ``seconds``: a controller process started just before
    connects, learns the scenario and loads its compiled code meanwhile."""
    ann = encode(ScenarioAnnouncement(scenario_json=to_json(sc), t_published_ns=time.time_ns()))
    for _ in range(int(seconds / 0.05)):
        bus.publish(keys.world_scenario(), ann)
        time.sleep(0.05)


def state_to_command(n: int = 2000) -> dict:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    sc = load_scenario("lab")
    sent: dict[int, int] = {}
    lat_ms: list[float] = []
    dec = Decoder(CarCommand)
    with open_bus(listen=[ep], connect=[ep], name="bench", express=True) as bus:

        def on_cmd(key: str, payload: bytes) -> None:
            t = time.time_ns()
            c = dec.decode(payload)
            if c is not None and c.status == "solved" and c.state_seq in sent:
                lat_ms.append((t - sent.pop(c.state_seq)) / 1e6)

        bus.subscribe(keys.car_cmd("car1"), on_cmd)
        ctrl = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "services.controller",
                "--car",
                "car1",
                "--connect",
                ep,
                "--listen",
                "tcp/127.0.0.1:0",
            ],
            cwd=REPO,
            env=env(),
        )
        try:
            x0, y0, th = 0.0, 0.0, 0.0
            _announce(bus, sc, 5.0)
            t_next = time.monotonic()
            for k in range(1, n + 1):
                now = time.time_ns()
                sent[k] = now
                x = x0 + 0.004 * (k % 100)  # 0.2-0.6 m along the first straight, clear of obstacles
                bus.publish(
                    keys.car_state("car1"),
                    encode(
                        CarState(
                            car_id="car1",
                            seq=k,
                            x_m=x,
                            y_m=y0,
                            theta_rad=th,
                            v_mps=0.4,
                            omega_radps=0.0,
                            t_acquired_ns=now,
                            t_processed_ns=now,
                            source="sim",
                        )
                    ),
                )
                t_next += 0.01
                time.sleep(max(t_next - time.monotonic(), 0))
            time.sleep(0.2)
        finally:
            ctrl.send_signal(signal.SIGINT)
            ctrl.wait(10)
    a = np.array(lat_ms)
    return {
        "states": n,
        "answered": int(a.size),
        "median_ms": float(np.median(a)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
    }


def capacity(n_cars: int, rate_hz: float, duration_s: float) -> dict:
    """One real-time run of ``lab`` with ``n_cars`` cars at ``rate_hz`` (see module docstring)."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    dt_s = 1.0 / rate_hz
    out = REPO / "out" / f"bench_runtime_{n_cars}cars_{rate_hz:g}hz.json"
    out.parent.mkdir(exist_ok=True)
    out.unlink(missing_ok=True)
    s2c_ms: list[float] = []
    last_seq: dict[str, int] = {}
    dec = Decoder(TimingRecord)

    def on_timing(key: str, payload: bytes) -> None:
        r = dec.decode(payload)
        if r is None or r.resolve or last_seq.get(r.car_id) == r.state_seq:
            return
        last_seq[r.car_id] = r.state_seq
        s2c_ms.append((r.t_cmd_received_ns - r.t_state_processed_ns) / 1e6)

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    with open_bus(connect=[ep], listen=["tcp/127.0.0.1:0"], name="bench-timing") as bus:
        bus.subscribe(keys.all_car_timings(), on_timing)
        t0 = time.monotonic()
        cmd = [sys.executable, "-m", "services.sim", "--cars", str(n_cars), "--set", f"sim.dt_s={dt_s:.6g}",
               "--duration", str(duration_s), "--listen", ep, "--connect", ep, "--summary", str(out), "--quiet",
               "--wait-controllers-s", "180"]  # fmt: skip
        proc = subprocess.run(cmd, cwd=REPO, env=env(), timeout=duration_s + 300)
        wall = time.monotonic() - t0
        time.sleep(0.3)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if not out.exists():  # refused (e.g. no room on the track for that many cars): said on stderr
        return {"cars": n_cars, "rate_hz": rate_hz, "exit_status": proc.returncode, "error": "no summary written"}
    s = json.loads(out.read_text())
    a = np.array(s2c_ms) if s2c_ms else np.array([np.nan])
    per_state = [c["controller_cpu_ms_per_state"] for c in s["cars"].values()]
    known = [v for v in per_state if v is not None]
    return {
        "cars": n_cars,
        "rate_hz": rate_hz,
        "command": " ".join(["python", *cmd[1:]]),
        "exit_status": proc.returncode,
        "collided_any": s["collided_any"],
        "sim_steps": s["steps"],
        "late_steps": s["late_steps"],
        "on_time_fraction": s["on_time_fraction"],
        "loop_rate_hz": s["loop_rate_hz"],
        "cycles_timed": int(np.isfinite(a).sum()),
        "state_to_command_median_ms": float(np.median(a)),
        "state_to_command_p99_ms": float(np.percentile(a, 99)),
        "total_loop_p99_ms": s["latency"].get("total loop", {}).get("p99_ms"),
        "controller_cpu_ms_per_state_median": float(np.median(known)) if known else None,
        "controller_cpu_ms_per_state_max": max(known) if known else None,
        # the controllers' steady-state CPU: ms per state x states per second, all cars [cores]
        "controllers_cpu_cores_steady": sum(known) * rate_hz / 1e3 if known else None,
        "cpu_cores_used_with_startup": cpu / wall,
        "wall_s": wall,
    }


def service_cpu(scenario: str = "four_cars", states: int = 3000) -> dict:
    """CPU per own state of a ControllerNode fed every car's states on the in-memory bus, one WorldStates per sample
    as the sim sends them (see docstring)."""
    from common.bus import InMemoryHub
    from common.geometry import build_track
    from common.timing import ManualClock
    from services.controller.service import ControllerNode, ControllerServiceConfig

    sc = load_scenario(scenario)
    hub, clock = InMemoryHub(), ManualClock()
    own = sc.cars[0].id
    node = ControllerNode(hub.bus("ctrl"), ControllerServiceConfig(own), clock)
    node.start()
    ann = ScenarioAnnouncement(scenario_json=to_json(sc), t_published_ns=clock.now_ns())
    hub.bus("scenario").publish(keys.world_scenario(), encode(ann))
    track = build_track(sc.track)
    feeder = hub.bus("feeder")
    assert node.agent is not None
    agent = node.agent
    solve, step_ns = agent.solve, [0]

    def timed_solve(*a, **kw):  # type: ignore[no-untyped-def]
        t = time.process_time_ns()
        r = solve(*a, **kw)
        step_ns[0] += time.process_time_ns() - t
        return r

    agent.solve = timed_solve  # type: ignore[method-assign]
    payloads = []
    for k in range(1, states + 1):  # every car creeping along its lane, own state last
        row = []
        for c in reversed(sc.cars):
            x, y, th = track.station((c.start_s_frac * track.length_m + 0.004 * (k % 200)) % track.length_m,
                                     c.start_offset_m)  # fmt: skip
            row.append((keys.car_state(c.id), c.id, x, y, th))
        payloads.append(row)

    def feed(rows: list, first_seq: int, publish: bool = True) -> None:
        for k, row in enumerate(rows, start=first_seq):
            t = clock.now_ns()
            sts = tuple(
                CarState(
                    car_id=cid,
                    seq=k,
                    x_m=x,
                    y_m=y,
                    theta_rad=th,
                    v_mps=0.3,
                    omega_radps=0.0,
                    t_acquired_ns=t,
                    t_processed_ns=t,
                    source="sim",
                    publisher_id="bench/1",
                )
                for _, cid, x, y, th in row
            )
            payload = encode(WorldStates(states=sts, seq=k, t_published_ns=t, publisher_id="bench/2"))
            if publish:
                feeder.publish(keys.world_states(), payload)
            if publish:
                clock.advance_ns(10_000_000)
                node.tick()

    feed(payloads[:200], 1)  # warm up
    step_ns[0] = 0
    c0 = time.process_time_ns()
    feed(payloads[200:], 201)
    total_ns = time.process_time_ns() - c0
    c0 = time.process_time_ns()
    feed(payloads[200:], 201, publish=False)  # what making the states costs the feeder itself
    total_ns -= time.process_time_ns() - c0
    n = states - 200
    return {
        "scenario": scenario,
        "cars": len(sc.cars),
        "own_states": n,
        "cpu_ms_per_own_state": total_ns / 1e6 / n,
        "step_ms_per_own_state": step_ns[0] / 1e6 / n,
        "answered": node.steps,
        "neighbours_seen": len(node._others),
    }


def _process_cpu_s(pid: int) -> float:
    """CPU time of every thread of process ``pid`` so far [s] (``/proc/<pid>/task/*/schedstat``: ns on a CPU)."""
    total = 0
    task = Path(f"/proc/{pid}/task")
    for t in task.iterdir():
        try:
            total += int((t / "schedstat").read_text().split()[0])
        except (OSError, ValueError, IndexError):
            continue  # a thread that ended meanwhile
    return total / 1e9


def _fed_process_cpu(argv: list[str], sc: Scenario, rows: list[list[tuple]], rate_hz: float) -> dict:
    """Run ``argv`` (connecting to this process's bus, appended), announce ``sc``, publish each row of ``rows``
    ((car id, x, y, theta, v) per car) as a WorldStates stamped when it goes out, at ``rate_hz``, and return the
    process's CPU per state over the last three quarters, with the commands car1 got back in that window."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    answered = [0]
    counting = [False]
    with open_bus(listen=[ep], connect=[ep], name="bench-floor", express=True) as bus:

        def on_cmd(key: str, payload: bytes) -> None:
            answered[0] += counting[0]

        bus.subscribe(keys.car_cmd("car1"), on_cmd)
        proc = subprocess.Popen([*argv, "--connect", ep], cwd=REPO, env=env(), stderr=subprocess.DEVNULL)
        try:
            _announce(bus, sc, 3.0)
            k0 = len(rows) // 4
            c0 = 0.0
            t_next = time.monotonic()
            for k, row in enumerate(rows, start=1):
                if k == k0 + 1:
                    c0, counting[0] = _process_cpu_s(proc.pid), True
                t = time.time_ns()
                sts = tuple(
                    CarState(car_id=cid, seq=k, x_m=x, y_m=y, theta_rad=th, v_mps=v, omega_radps=0.0,
                             t_acquired_ns=t, t_processed_ns=t, source="sim")
                    for cid, x, y, th, v in row
                )  # fmt: skip
                bus.publish(keys.world_states(), encode(WorldStates(states=sts, seq=k, t_published_ns=t)))
                t_next += 1.0 / rate_hz
                time.sleep(max(t_next - time.monotonic(), 0.0))
            c1 = _process_cpu_s(proc.pid)
            time.sleep(0.05)
            counting[0] = False
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(10)
    n = len(rows) - k0
    return {"states": n, "answered": answered[0], "cpu_ms_per_state": (c1 - c0) * 1e3 / n}


def process_floor(n_cars: int = 20, rate_hz: float = 50.0, secs: float = 6.0, rounds: int = 3) -> dict:
    """Item 5 of the docstring: the controller process and the floor peer, fed the same states, alternately."""
    from services.sim.__main__ import with_cars
    from services.sim.core import simulate

    sc = with_cars(load_scenario("lab", [f"sim.dt_s={1.0 / rate_hz:.6g}"]), n_cars)
    n = int(secs * rate_hz)
    traces = simulate(sc, duration_s=n / rate_hz + 1.0).traces
    rows = [
        [(c.id, float(traces[c.id]["x"][k]), float(traces[c.id]["y"][k]), float(traces[c.id]["theta"][k]),
          float(traces[c.id]["v"][k])) for c in sc.cars]
        for k in range(1, n + 1)
    ]  # fmt: skip

    controller = [sys.executable, "-m", "services.controller", "--car", "car1", "--listen", "tcp/127.0.0.1:0"]
    floor = [sys.executable, str(REPO / "benchmarks" / "floor_peer.py"), "--car", "car1"]
    runs: dict[str, list[dict]] = {"controller": [], "floor": []}
    for _ in range(rounds):
        for name, argv in (("controller", controller), ("floor", floor)):
            runs[name].append(_fed_process_cpu(argv, sc, rows, rate_hz))
    med = {k: float(np.median([r["cpu_ms_per_state"] for r in v])) for k, v in runs.items()}
    return {
        "cars": n_cars,
        "rate_hz": rate_hz,
        "rounds": rounds,
        "runs": runs,
        "controller_cpu_ms_per_state_median": med["controller"],
        "floor_cpu_ms_per_state_median": med["floor"],
    }


def delay_compensation() -> dict:
    from services.sim.harness import run_inmemory

    over = ["sim.state_delay_ms=60", "sim.heading_from_displacement=true"]
    res = {}
    for predict in (True, False):
        c = run_inmemory(load_scenario("lab", over), 40.0, predict=predict)["cars"]["car1"]
        res["compensated" if predict else "uncompensated"] = {
            k: c[k]
            for k in (
                "collided",
                "completed",
                "lap_time_s",
                "min_clearance_obstacles_m",
                "min_clearance_boundaries_m",
                "mean_abs_cte_m",
                "mean_speed_mps",
                "score",
            )
        }
    return {"scenario": "lab", "overrides": over, **res}


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--runs", default="20@50,12@100,4@100", help="CARS@HZ real-time runs (default 20@50,12@100,4@100)")
    ap.add_argument("--duration", type=float, default=15.0, help="seconds per real-time run (default 15)")
    ap.add_argument("--skip-single", action="store_true", help="skip the one-car state -> command and delay runs")
    ap.add_argument("--floor", default="20@50", help="CARS@HZ of the controller-against-floor runs (default 20@50)")
    ap.add_argument("--skip-floor", action="store_true", help="skip the controller-against-floor runs")
    args = ap.parse_args()
    try:
        runs = [(int(c), float(h)) for c, h in (r.split("@") for r in args.runs.split(","))]
    except ValueError:
        print(f"--runs: expected CARS@HZ[,CARS@HZ...], got {args.runs!r}", file=sys.stderr)
        return 2
    try:
        floor_cars, floor_hz = (int(args.floor.split("@")[0]), float(args.floor.split("@")[1]))
    except (ValueError, IndexError):
        print(f"--floor: expected CARS@HZ, got {args.floor!r}", file=sys.stderr)
        return 2
    caps = []
    for n, hz in runs:
        c = capacity(n, hz, args.duration)
        caps.append(c)
        if "error" in c:
            print(f"{n} cars at {hz:g} Hz: the sim exited {c['exit_status']} without a summary")
            continue
        print(
            f"{n} cars at {hz:g} Hz: on time {_fmt(c['on_time_fraction'], '.4f')}, late sim steps "
            f"{c['late_steps']}/{c['sim_steps']}, state -> command median {c['state_to_command_median_ms']:.2f} ms "
            f"p99 {c['state_to_command_p99_ms']:.2f} ms ({c['cycles_timed']} cycles), controller CPU per state "
            f"median {_fmt(c['controller_cpu_ms_per_state_median'], '.3f')} ms (max "
            f"{_fmt(c['controller_cpu_ms_per_state_max'], '.3f')}), controllers "
            f"{_fmt(c['controllers_cpu_cores_steady'], '.2f')} cores steady, whole tree "
            f"{c['cpu_cores_used_with_startup']:.2f} cores with start-up, collision: {c['collided_any']}"
        )

    def run(n: int, hz: float) -> dict | None:
        return next((c for c in caps if c["cars"] == n and c["rate_hz"] == hz and "error" not in c), None)

    def on_time(c: dict | None) -> bool | None:
        if c is None:
            return None  # not run
        return c["on_time_fraction"] is not None and c["on_time_fraction"] >= 0.99 and not c["collided_any"]

    c4 = run(4, 100.0)
    targets: dict[str, bool | None] = {
        "20cars_50Hz_on_time>=0.99": on_time(run(20, 50.0)),
        "12cars_100Hz_on_time>=0.99": on_time(run(12, 100.0)),
        "4cars_100Hz_state_to_command_p99<=5ms": None if c4 is None else c4["state_to_command_p99_ms"] <= 5.0,
    }
    result: dict = {"capacity": caps}
    if not args.skip_single:
        lat = state_to_command()
        print(
            f"one car, state -> command across processes: median {lat['median_ms']:.3f} ms, p99 {lat['p99_ms']:.3f} "
            f"ms, max {lat['max_ms']:.2f} ms ({lat['answered']}/{lat['states']} answered)"
        )
        dc = delay_compensation()
        for k in ("compensated", "uncompensated"):
            r = dc[k]
            print(
                f"lab, 60 ms state age, heading from displacement, {k}: collided {r['collided']}, lap "
                f"{r['lap_time_s']} s, min clearance obstacles {100 * r['min_clearance_obstacles_m']:.1f} cm, "
                f"boundaries {100 * r['min_clearance_boundaries_m']:.1f} cm, "
                f"mean |cte| {100 * r['mean_abs_cte_m']:.2f} cm"
            )
        sv = service_cpu()
        print(
            f"controller service on the in-memory bus, {sv['scenario']} ({sv['cars']} cars' states): "
            f"{sv['cpu_ms_per_own_state']:.3f} ms CPU per own state, of which the step "
            f"{sv['step_ms_per_own_state']:.3f} ms"
        )
        result.update(state_to_command=lat, delay_compensation=dc, service_cpu=sv)
        targets["compensated_collision_free"] = not dc["compensated"]["collided"]
    if not args.skip_floor:
        fl = process_floor(floor_cars, floor_hz)
        each = {k: ", ".join(f"{r['cpu_ms_per_state']:.3f}" for r in v) for k, v in fl["runs"].items()}
        short = sum(r["states"] - r["answered"] for r in fl["runs"]["controller"])
        print(
            f"one process fed {floor_cars} cars' WorldStates at {floor_hz:g} Hz, {fl['rounds']} alternating rounds: "
            f"controller {fl['controller_cpu_ms_per_state_median']:.3f} ms CPU per state ({each['controller']}), "
            f"floor (decode and publish only) {fl['floor_cpu_ms_per_state_median']:.3f} ms ({each['floor']})"
            + (f"; {short} states unanswered by the controller" if short else "")
        )
        result["floor"] = fl
    said = {True: "met", False: "MISSED", None: "not run"}
    print("targets:", ", ".join(f"{k}: {said[v]}" for k, v in targets.items()))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({**result, "targets": targets}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
