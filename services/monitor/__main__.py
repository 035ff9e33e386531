"""``python -m services.monitor``: where every millisecond goes, live, from any machine on the bus.

Subscribes to every car's timing records (``up2speed/car/*/timing``, published by the actuator side:
the sim, or the BLE bridge) and prints, every ``--interval`` seconds, per car the thesis' Table 7.1 rows
over the last ``--window`` seconds (median / p95 / p99) and the loop rate; a car whose loops stopped
arriving more than ``--stale`` seconds ago shows "no data". Rows appear only for the stages present
("image processing" only with a camera in the loop, "BLE communication" only through the bridge). At exit
it prints the same and, with ``--summary``, writes the whole-run table as JSON. Memory stays bounded.
Below the rows, once any came, the newest status of every controller (``car/*/status``: steps, infeasible
QPs, stale stops, CPU per state, every message it dropped by reason), of the sim (``world/status``) and of
every BLE bridge (``car/*/bridge``), with the ones not heard from for 3 s flagged.
Undecodable records, and records whose car id is not the one of their key, are dropped and counted.
Runs until --duration, SIGTERM (exit 0) or Ctrl-C (exit 130).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
import threading
import time
from pathlib import Path

from common import keys
from common.cli import EXIT_INTERRUPTED, add_bus_args, add_duration_arg, add_rerun_args, bus_from_args, guarded
from common.errors import UserError
from common.logs import add_log_level_arg, describe_bus, log_startup, setup_logging
from services.monitor.monitor import Monitor

log = logging.getLogger("services.monitor")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.monitor", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_duration_arg(p, "stop after S seconds (default: run until Ctrl-C or SIGTERM)")
    p.add_argument("--interval", type=float, default=2.0, metavar="S", help="print the table every S seconds")
    p.add_argument("--window", type=float, default=10.0, metavar="S", help="rows over the last S seconds (default 10)")
    p.add_argument(
        "--stale", type=float, default=1.0, metavar="S", help="'no data' for a car silent for S seconds (default 1)"
    )
    p.add_argument("--summary", type=Path, default=None, metavar="PATH", help="write the final table as JSON here")
    add_log_level_arg(p)
    add_bus_args(p)
    add_rerun_args(p)
    return p


def _positive(name: str, value: float | None) -> None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise UserError(f"{name}: expected S > 0, got {value}")


def main(args: argparse.Namespace) -> int:
    _positive("--duration", args.duration)
    _positive("--interval", args.interval)
    _positive("--window", args.window)
    _positive("--stale", args.stale)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())  # before the start-up line: a SIGTERM after it is clean
    log_startup(
        log,
        "monitor",
        cars="every car on " + keys.all_car_timings(),
        bus=describe_bus(args),
        window=f"{args.window:g} s",
        duration=f"{args.duration:g} s" if args.duration else "until Ctrl-C",
    )
    viz = None
    if args.rerun.enabled:
        from common.viz import Viz

        viz = Viz.from_target(args.rerun)
        viz.log_metadata({"name": "monitor"}, {"tool": "services.monitor", "rerun_hz": args.rerun_hz})
    mon = Monitor(viz, window_s=args.window, stale_s=args.stale, viz_hz=args.rerun_hz)
    t_end = time.monotonic() + args.duration if args.duration else None
    interrupted = False
    try:
        with bus_from_args(args, name="monitor") as bus:
            subs = [
                bus.subscribe(keys.all_car_timings(), mon.on_timing),
                bus.subscribe(keys.all_car_statuses(), mon.on_controller_status),
                bus.subscribe(keys.world_status(), mon.on_service_status),
                bus.subscribe(keys.all_car_bridge_statuses(), mon.on_service_status),
            ]
            next_print = time.monotonic() + args.interval
            try:
                while not stop.wait(0.05):
                    now = time.monotonic()
                    if t_end is not None and now >= t_end:
                        break
                    if now >= next_print:
                        next_print = now + args.interval
                        print(mon.report() + "\n", flush=True)
            except KeyboardInterrupt:
                interrupted = True
            for sub in subs:
                sub.close()
    finally:
        if viz is not None:
            viz.close()
    print(mon.report(), flush=True)
    if args.summary:
        args.summary.write_text(json.dumps(mon.summary(), indent=2))
    return EXIT_INTERRUPTED if interrupted else 0


def cli(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level)
    return guarded(lambda: main(args))


if __name__ == "__main__":
    sys.exit(cli())
