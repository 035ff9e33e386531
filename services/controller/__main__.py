"""``python -m services.controller --car ID``: the safety controller of one car, over Zenoh.

Gets the scenario from the bus, subscribes to its own state and the other cars', solves the CLF-CBF-QP
on every new state and publishes the command. Stale state -> stop. Runs until Ctrl-C / SIGTERM.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from common.cli import add_bus_args, bus_from_args, guarded
from common.errors import UserError
from common.keys import validate_car_id
from services.controller.service import ControllerServiceConfig, run_controller


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.controller", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--car", required=True, help="car id, as in the scenario")
    p.add_argument(
        "--predict",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="delay compensation: predict the car forward by state age + command latency (default on)",
    )
    p.add_argument("--cmd-latency-ms", type=float, default=1.0, help="command sent -> applied, for prediction")
    p.add_argument("--stale-ms", type=float, default=100.0, help="own state older than this -> stop (default 100)")
    p.add_argument(
        "--control-period-ms",
        type=float,
        default=15.0,
        help="with --predict, solve again from the newest state at least this often (ms; 0: only on new states)",
    )

    p.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    add_bus_args(p)
    return p


def config_from_args(args: argparse.Namespace) -> ControllerServiceConfig:
    try:
        validate_car_id(args.car)
    except ValueError as exc:
        raise UserError(f"--car: {exc}") from None
    if not (0 <= args.cmd_latency_ms <= 1000):
        raise UserError(f"--cmd-latency-ms: expected 0..1000, got {args.cmd_latency_ms}")
    if not (0 <= args.control_period_ms <= 1000):
        raise UserError(f"--control-period-ms: expected 0..1000, got {args.control_period_ms}")
    if not (0 < args.stale_ms <= 10000):
        raise UserError(f"--stale-ms: expected 0 < ms <= 10000, got {args.stale_ms}")
    return ControllerServiceConfig(
        car_id=args.car,
        predict=args.predict,
        cmd_latency_ms=args.cmd_latency_ms,
        stale_state_ms=args.stale_ms,
        control_period_ms=args.control_period_ms,
    )


def main(cfg: ControllerServiceConfig, args: argparse.Namespace) -> int:
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with bus_from_args(args, name=f"controller-{cfg.car_id}", express=True) as bus:
        try:
            node = run_controller(bus, cfg, stop)
        except KeyboardInterrupt:
            return 0
    logging.getLogger("services.controller").info(
        "car %s: %d steps, %d infeasible, %d stale stops, %d dropped",
        cfg.car_id,
        node.steps,
        node.infeasible,
        node.stale_stops,
        node.dropped,
    )
    return 0


def cli(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return guarded(lambda: main(config_from_args(args), args))


if __name__ == "__main__":
    sys.exit(cli())
