"""Runtime benchmark: latency through Zenoh across processes, loop capacity, delay compensation.

    python benchmarks/bench_runtime.py [--json PATH] [--cars 1,4,8] [--duration S]

1. State-in -> command-out: this process publishes CarState at 100 Hz to a controller *process* and
   times the CarCommand that comes back (wall clock, same host). Targets: <= 1 ms median, <= 5 ms p99.
2. Loop capacity: ``python -m services.sim --cars N`` (one controller process per car) at 100 Hz for
   N = 1, 4, 8 on this 2-core machine: achieved loop rate, cycles closed within one 10 ms step (from
   the timing records on the bus), late sim steps, CPU use of the whole process tree. Target: 4 cars at
   100 Hz with >= 99 % of cycles on time (a cycle is on time when the command for a state is applied
   within one 10 ms step of its acquisition, and the sim itself falls behind on at most 1 % of steps).
3. Delay compensation on ``lab`` with 60 ms state age and heading from consecutive positions (the
   thesis' camera), through the real service logic on the deterministic in-memory bus: with and
   without prediction, side by side.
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
from common.bus import open_bus  # noqa: E402
from common.config import load_scenario, to_json  # noqa: E402
from common.messages import CarCommand, CarState, Decoder, ScenarioAnnouncement, TimingRecord, encode  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(REPO))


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
            ann = encode(ScenarioAnnouncement(scenario_json=to_json(sc), t_published_ns=time.time_ns()))
            x0, y0, th = 0.0, 0.0, 0.0
            for _ in range(100):  # let it connect and learn the scenario
                bus.publish(keys.world_scenario(), ann)
                time.sleep(0.05)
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


def capacity(n_cars: int, duration_s: float) -> dict:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    out = REPO / "out" / f"bench_runtime_{n_cars}cars.json"
    out.parent.mkdir(exist_ok=True)
    loops: list[float] = []
    dec = Decoder(TimingRecord)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    with open_bus(connect=[ep], listen=["tcp/127.0.0.1:0"], name="bench-timing") as bus:
        bus.subscribe(
            keys.all_car_timings(),
            lambda k, p: (r := dec.decode(p)) and loops.append((r.t_cmd_applied_ns - r.t_state_acquired_ns) / 1e6),
        )
        t0 = time.monotonic()
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "services.sim",
                "--cars",
                str(n_cars),
                "--duration",
                str(duration_s),
                "--listen",
                ep,
                "--connect",
                ep,
                "--summary",
                str(out),
                "--quiet",
            ],
            cwd=REPO,
            env=env(),
            timeout=duration_s + 120,
        )
        wall = time.monotonic() - t0
        time.sleep(0.3)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    s = json.loads(out.read_text())
    a = np.array(loops) if loops else np.array([np.nan])
    dt_ms = 10.0
    return {
        "cars": n_cars,
        "exit_status": proc.returncode,
        "collided_any": s["collided_any"],
        "sim_steps": s["steps"],
        "late_steps": s["late_steps"],
        "loop_rate_hz": s["loop_rate_hz"],
        "cycles": int(a.size),
        "cycles_within_one_step_pct": float(100 * np.mean(a < dt_ms)),
        "total_loop_median_ms": float(np.median(a)),
        "total_loop_p99_ms": float(np.percentile(a, 99)),
        "cpu_cores_used": cpu / wall,
        "wall_s": wall,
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--cars", default="1,4,8", help="car counts for the capacity runs (default 1,4,8)")
    ap.add_argument("--duration", type=float, default=15.0, help="seconds per capacity run (default 15)")
    args = ap.parse_args()
    lat = state_to_command()
    print(
        f"state -> command across processes: median {lat['median_ms']:.3f} ms, p99 {lat['p99_ms']:.3f} ms, "
        f"max {lat['max_ms']:.2f} ms ({lat['answered']}/{lat['states']} answered)"
    )
    caps = []
    for n in [int(x) for x in args.cars.split(",")]:
        c = capacity(n, args.duration)
        caps.append(c)
        print(
            f"{n} car(s) at 100 Hz: loop rate {c['loop_rate_hz']:.1f} Hz, {c['cycles_within_one_step_pct']:.2f} % "
            f"of {c['cycles']} cycles closed within 10 ms (total loop median {c['total_loop_median_ms']:.2f} ms, "
            f"p99 {c['total_loop_p99_ms']:.2f} ms), late sim steps {c['late_steps']}/{c['sim_steps']}, "
            f"CPU {c['cpu_cores_used']:.2f} cores, collision: {c['collided_any']}"
        )
    dc = delay_compensation()
    for k in ("compensated", "uncompensated"):
        r = dc[k]
        print(
            f"lab, 60 ms state age, heading from displacement, {k}: collided {r['collided']}, lap "
            f"{r['lap_time_s']} s, min clearance obstacles {100 * r['min_clearance_obstacles_m']:.1f} cm, "
            f"boundaries {100 * r['min_clearance_boundaries_m']:.1f} cm, mean |cte| {100 * r['mean_abs_cte_m']:.2f} cm"
        )
    four = next((c for c in caps if c["cars"] == 4), None)
    targets = {
        "state_to_command_median<=1ms": lat["median_ms"] <= 1.0,
        "state_to_command_p99<=5ms": lat["p99_ms"] <= 5.0,
        "4cars_100Hz_99pct_on_time": bool(
            four and four["cycles_within_one_step_pct"] >= 99.0 and four["late_steps"] <= 0.01 * four["sim_steps"]
        ),
        "compensated_collision_free": not dc["compensated"]["collided"],
    }
    print("targets:", ", ".join(f"{k}: {'met' if v else 'MISSED'}" for k, v in targets.items()))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps(
                {"state_to_command": lat, "capacity": caps, "delay_compensation": dc, "targets": targets}, indent=2
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
