"""The least a controller process must do per state, for bench_runtime's floor: a Zenoh session (the services' own
bus and defaults) that decodes each WorldStates on ``up2speed/world/states`` and publishes one prebuilt CarCommand
on ``up2speed/car/<car>/cmd``; no trust checks, no prediction, no step. Runs until SIGINT or SIGTERM.

    python benchmarks/floor_peer.py --connect ENDPOINT [--car car1]
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common import keys  # noqa: E402
from common.bus import open_bus  # noqa: E402
from common.messages import CarCommand, Decoder, WorldStates, encode  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--connect", required=True, help="Zenoh endpoint of the feeder, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--car", default="car1")
    args = ap.parse_args()
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    dec = Decoder(WorldStates)
    # a command of the controller's usual size (a few active circles and barrier rows)
    reply = encode(
        CarCommand(
            car_id=args.car, seq=1, state_seq=1, v_mps=0.5, omega_radps=0.1, delta_rad=0.02, stop=False,
            status="solved", t_state_acquired_ns=1, t_state_processed_ns=1, t_received_ns=1, t_solve_start_ns=1,
            t_solve_end_ns=1, t_published_ns=1, active_xy=((1.0, 2.0), (3.0, 4.0)),
            barriers=tuple(("boundary", 0.01 * i) for i in range(12)),
        )
    )  # fmt: skip
    with open_bus(connect=[args.connect], listen=["tcp/127.0.0.1:0"], name=f"floor-{args.car}", express=True) as bus:
        key = keys.car_cmd(args.car)

        def on_world(_key: str, payload: bytes) -> None:
            if dec.decode(payload) is not None:
                bus.publish(key, reply)

        bus.subscribe(keys.world_states(), on_world)
        stop.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
