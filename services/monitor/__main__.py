"""``python -m services.monitor``: where every millisecond goes, live, from any machine on the bus.

Subscribes to every car's timing records (``up2speed/car/*/timing``, published by the actuator side:
the sim, or the BLE bridge) and prints the thesis' Table 7.1 rows (image processing, state transport,
QP solution, command transport, BLE, total loop, state age) as median / p95 / p99, plus the achieved
loop rate, every ``--interval`` seconds and at exit. Undecodable records are dropped and counted.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path

from common import keys
from common.cli import add_bus_args, add_rerun_args, bus_from_args, guarded
from common.errors import UserError
from common.latency import LatencyTable
from common.messages import Decoder, TimingRecord


class Monitor:
    """Collects timing records from a bus into a latency table (and optionally Rerun)."""

    def __init__(self, viz: object | None = None) -> None:
        self.table = LatencyTable()
        self.decoder = Decoder(TimingRecord, name="monitor timing")
        self._lock = threading.Lock()
        self.viz = viz
        self._t0 = time.time_ns()

    def on_timing(self, key: str, payload: bytes) -> None:
        rec = self.decoder.decode(payload)
        if rec is None:
            return
        with self._lock:
            self.table.add(rec)
        if self.viz is not None:
            t_s = (rec.t_cmd_applied_ns - self._t0) / 1e9
            self.viz.log_latency(t_s, "total loop", (rec.t_cmd_applied_ns - rec.t_state_acquired_ns) / 1e6)
            self.viz.log_latency(t_s, "QP solution", (rec.t_solve_end_ns - rec.t_solve_start_ns) / 1e6)
            self.viz.log_latency(t_s, "state age at solve", (rec.t_solve_start_ns - rec.t_state_acquired_ns) / 1e6)

    def report(self) -> str:
        with self._lock:
            text = self.table.format()
            n = sum(self.table.commands.values())
        return f"{n} loops from {len(self.table.commands)} car(s), {self.decoder.dropped_total} dropped\n{text}"

    def summary(self) -> dict:
        with self._lock:
            return {
                "latency": self.table.summary(),
                "loop_rate_hz": self.table.loop_rate_hz(),
                "dropped_messages": self.decoder.dropped_total,
            }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.monitor", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds (default: Ctrl-C)")
    p.add_argument("--interval", type=float, default=2.0, metavar="S", help="print the table every S seconds")
    p.add_argument("--summary", type=Path, default=None, metavar="PATH", help="write the final table as JSON here")
    add_bus_args(p)
    add_rerun_args(p)
    return p


def main(args: argparse.Namespace) -> int:
    if args.duration is not None and args.duration <= 0:
        raise UserError(f"--duration: expected S > 0, got {args.duration}")
    if args.interval <= 0:
        raise UserError(f"--interval: expected S > 0, got {args.interval}")
    viz = None
    if args.rerun.enabled:
        from common.viz import Viz

        viz = Viz.from_target(args.rerun)
    mon = Monitor(viz)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    t_end = time.monotonic() + args.duration if args.duration else None
    try:
        with bus_from_args(args, name="monitor") as bus:
            sub = bus.subscribe(keys.all_car_timings(), mon.on_timing)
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
                pass
            sub.close()
    finally:
        if viz is not None:
            viz.close()
    print(mon.report(), flush=True)
    if args.summary:
        args.summary.write_text(json.dumps(mon.summary(), indent=2))
    return 0


if __name__ == "__main__":
    args = build_parser().parse_args()
    sys.exit(guarded(lambda: main(args)))
