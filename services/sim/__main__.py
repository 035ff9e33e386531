"""``python -m services.sim``: run a scenario.

By default the real-time simulator runs over Zenoh with one controller process spawned per car
(``--controllers external`` to start them yourself) and prints the per-car summary and the latency table.
``--inprocess`` runs the deterministic closed-loop simulator in this process instead (no bus) and writes
the summary, trace and plot asked for. A run ends when every car has finished its laps, collided or is
trapped (no progress), or at --duration.

Exit status: 0 every car finished its laps, 1 a car collided, 3 not every car finished (trapped, or the
time ran out), 2 bad input (scenario, flags), 130 Ctrl-C (the summary of what ran is still written).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from common.cli import (
    EXIT_COLLISION,
    EXIT_LAPS_NOT_DONE,
    EXIT_OK,
    add_bus_args,
    add_duration_arg,
    add_rerun_args,
    guarded,
)
from common.config import Scenario, load_scenario, replace
from common.errors import UserError
from common.logs import add_log_level_arg, describe_bus, log_startup, setup_logging

if TYPE_CHECKING:
    from common.track import Track

log = logging.getLogger("services.sim")

#: Most cars ``--cars`` places (the controller's QP takes N - 1 neighbour rows; common.config.MAX_CARS is 64).
MAX_CARS_FLAG = 32

DURATION_HELP = (
    "run at most S seconds (simulated in process, wall clock in real time, not counting the wait for the "
    "controllers); the run ends sooner when every car has finished its laps (sim.laps), collided or is "
    "trapped, unless the scenario sets sim.stop_when_done = false. Default: the scenario's sim.duration_s, "
    "else 2.5 x the slowest car's planned lap time x sim.laps + 10 s, at most 3600"
)


@dataclass(frozen=True)
class InProcessConfig:
    """Everything an in-process run needs, resolved from the command line."""

    scenario: Scenario
    duration_s: float | None = None
    summary_path: Path | None = None
    trace_path: Path | None = None
    plot_path: Path | None = None
    quiet: bool = False
    extra: dict[str, str] = field(default_factory=dict)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.sim", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--inprocess", action="store_true", help="run the deterministic simulator in this process")
    p.add_argument("--scenario", default="lab", help="bundled scenario name or path to a TOML file (default: lab)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario field, e.g. --set controller.alpha_p=5 (repeatable)",
    )
    p.add_argument("--seed", type=int, default=None, help="random seed (noise, random obstacles)")
    add_duration_arg(p, DURATION_HELP)
    p.add_argument(
        "--random-obstacles",
        type=int,
        default=None,
        metavar="N",
        help="replace the obstacles by N random ones (seeded by --seed), always leaving a passage",
    )
    p.add_argument("--summary", type=Path, default=None, metavar="PATH", help="write the JSON summary here")
    p.add_argument("--trace", type=Path, default=None, metavar="PATH", help="write per-car arrays (npz) here")
    p.add_argument("--plot", type=Path, default=None, metavar="PATH", help="write a PNG figure here")
    p.add_argument("--quiet", action="store_true", help="print nothing but warnings and errors")
    add_log_level_arg(p)
    rt = p.add_argument_group("real-time run (without --inprocess)")
    rt.add_argument(
        "--cars",
        type=int,
        default=None,
        metavar="N",
        help=f"run N cars (1..{MAX_CARS_FLAG}) spread round the track: single file on the centreline when they "
        "fit, else a staggered two-abreast grid; fails (exit 2) when the track has no room for N starts clear "
        "of the obstacles (default: the scenario's cars)",
    )
    rt.add_argument(
        "--controllers",
        choices=["spawn", "external"],
        default="spawn",
        help="spawn one controller process per car (default) or wait for external ones",
    )
    rt.add_argument(
        "--predict",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="spawned controllers compensate delay (default on)",
    )
    rt.add_argument(
        "--wait-controllers-s",
        type=float,
        default=20.0,
        help="how long to wait for the next car's controller to appear (default 20 s; each one that appears "
        "restarts it)",
    )
    rt.add_argument("--log-dir", type=Path, default=None, help="write spawned processes' logs here")
    rt.add_argument(
        "--serve-scenario",
        action="store_true",
        help="lab mode: only serve the scenario on the bus (real cars: perception, controllers and BLE bridges "
        "do the rest) until Ctrl-C",
    )
    rt.add_argument(
        "--perception",
        choices=["off", "sim"],
        default="off",
        help="sim: publish true poses and close the loop through the synthetic camera "
        "(spawns python -m services.perception run --source sim)",
    )
    rt.add_argument(
        "--camera-args",
        default="",
        metavar="ARGS",
        help='with --perception sim: extra flags for the camera service, e.g. "--gain 0.7 --drop-prob 0.05"',
    )
    rt.add_argument(
        "--actuator",
        choices=["direct", "dry-run"],
        default="direct",
        help="dry-run: drive each car through the BLE bridge and the firmware core "
        "(spawns python -m services.actuator_ble --car ID --dry-run per car)",
    )
    add_bus_args(p)
    add_rerun_args(p)
    return p


def resolve(args: argparse.Namespace) -> InProcessConfig:
    """Turn parsed arguments into a validated configuration (raises UserError)."""
    overrides = list(args.overrides)
    if args.seed is not None:
        if args.seed < 0:
            raise UserError(f"--seed: expected a non-negative integer, got {args.seed}")
        overrides.append(f"sim.seed={args.seed}")
    scenario = load_scenario(args.scenario, overrides)
    if args.random_obstacles is not None:
        if args.random_obstacles < 0:
            raise UserError(f"--random-obstacles: expected N >= 0, got {args.random_obstacles}")
        from services.sim.core import with_random_obstacles

        try:
            scenario = with_random_obstacles(scenario, args.random_obstacles, scenario.sim.seed)
        except ValueError as exc:
            raise UserError(f"--random-obstacles {args.random_obstacles}: {exc}") from None
    if args.cars is not None:
        if not (1 <= args.cars <= MAX_CARS_FLAG):
            raise UserError(f"--cars: expected 1..{MAX_CARS_FLAG}, got {args.cars}")
        scenario = with_cars(scenario, args.cars)
    if args.duration is not None and not (0 < args.duration <= 3600):
        raise UserError(f"--duration: expected 0 < S <= 3600 seconds, got {args.duration}")
    for flag, path in (("--summary", args.summary), ("--trace", args.trace), ("--plot", args.plot)):
        if path is not None and path.parent and not path.parent.exists():
            raise UserError(f"{flag} {path}: directory {path.parent} does not exist")
    return InProcessConfig(scenario, args.duration, args.summary, args.trace, args.plot, args.quiet)


_COLOURS = ("red", "blue", "green", "yellow", "orange", "purple")


#: Room (m) a grid start keeps beyond the barrier radii: between two cars' bodies (beyond two bodies, the margin and
#: the lookahead inflation) and between a body and the lane edge (beyond the body, the margin and the inflation).
GRID_ROOM_M = 0.05


def with_cars(scenario: Scenario, n: int) -> Scenario:
    """``n`` cars spread round the track, apart from each other and clear of obstacles, with reference speeds
    from the scenario's first car's down to 3/4 of it (so faster cars catch up with slower ones and must
    follow or overtake).

    Single file on the centreline when it fits: car i at the free station nearest i L / n at least ``gap`` =
    2 body + margin + stopping distance + 0.1 m from the others. Otherwise a staggered two-abreast grid
    (:func:`grid_starts`). Raises UserError when neither has room for ``n`` starts."""
    from common.geometry import build_track, place_obstacles
    from common.models import car_dynamics, stopping_distance

    base = scenario.cars[0]
    track = build_track(scenario.track)
    L = track.length_m
    obstacle_s = [track.project(o.x_m, o.y_m).s_m for o in place_obstacles(track, scenario.obstacles)]
    veh = scenario.vehicle
    # Cars at least two bodies, the margin and a stopping distance apart, nose to tail.
    gap = (
        2 * veh.body_radius_m
        + scenario.controller.margin_m
        + stopping_distance(base.v_ref_mps, car_dynamics(veh, scenario.sim))
        + 0.1
    )

    def clear_of_obstacles(s: float) -> bool:
        return all(not (-0.25 <= (o - s + L / 2) % L - L / 2 <= 0.6) for o in obstacle_s)

    grid = np.arange(0.0, L, 0.01)
    free = np.array([clear_of_obstacles(s) for s in grid])
    starts: list[float] = []
    for i in range(n):
        target = i * L / n
        order = np.argsort(np.abs((grid - target + L / 2) % L - L / 2))
        for j in order:
            s = float(grid[j])
            if free[j] and all(abs((s - q + L / 2) % L - L / 2) >= gap for q in starts):
                starts.append(s)
                break
        else:
            break
    poses = [(s, 0.0) for s in starts]
    if len(starts) < n:
        slots = grid_starts(track, grid, free, gap, grid_spacing(scenario), grid_edge_room(scenario))
        if len(slots) < n:
            raise UserError(
                f"--cars {n}: no room on the {L:.2f} m track for {n} starts clear of the obstacles: single file "
                f"{gap:.2f} m apart placed {len(starts)}, a staggered two-abreast grid placed {len(slots)}"
            )
        poses = [slots[k * len(slots) // n] for k in range(n)]
    cars = []
    for i, (s, offset) in enumerate(poses):
        frac = i / (n - 1) if n > 1 else 0.0
        cars.append(
            {
                "id": f"car{i + 1}",
                "color": _COLOURS[i % len(_COLOURS)],
                "start_s_frac": s / L,
                "start_offset_m": offset,
                "v_ref_mps": round(base.v_ref_mps * (1.0 - 0.25 * frac), 4),
            }
        )
    return replace(scenario, cars=cars)


def _inflation_m(scenario: Scenario) -> float:
    """The lookahead inflation of the barrier radii (m): the lookahead for the lookahead barriers with
    ``lookahead_inflation``, else 0 (as the controller builds its radii)."""
    c = scenario.controller
    return c.lookahead_m if c.mode in ("lookahead", "clf_cbf") and c.lookahead_inflation else 0.0


def grid_spacing(scenario: Scenario) -> float:
    """Least centre-to-centre distance (m) between two grid starts: the car barrier's radius, 2 body + margin +
    lookahead inflation, plus GRID_ROOM_M."""
    return 2 * scenario.vehicle.body_radius_m + scenario.controller.margin_m + _inflation_m(scenario) + GRID_ROOM_M


def grid_edge_room(scenario: Scenario) -> float:
    """Least distance (m) from a grid start's centre to the lane edge: the boundary barrier's radius, body +
    margin + lookahead inflation, plus GRID_ROOM_M."""
    return scenario.vehicle.body_radius_m + scenario.controller.margin_m + _inflation_m(scenario) + GRID_ROOM_M


def grid_starts(
    track: Track, grid: np.ndarray, free: np.ndarray, gap_m: float, spacing_m: float, edge_m: float
) -> list[tuple[float, float]]:
    """Every start (station s m, lateral offset m, left +) of a staggered two-abreast grid, in track order.

    Walks the stations ``grid`` (free of obstacles where ``free``) once round from the first free station
    after an obstacle, alternating left and right of the centreline. Each side's offset is ``spacing_m`` / 2
    (two cars abreast are ``spacing_m`` apart), at most half-width - ``edge_m``; not further out, because a
    car at rest far off the centreline just past the obstacle window, before an obstacle it must cross the
    lane to pass, may not start (on ``lab``: at 0.15 m from 0.6 m before the obstacle, at 0.10 m from 0.42 m).
    A station takes the next car when it is at least ``gap_m`` / 2 past the previous car (the stagger), at
    least ``gap_m`` from every car on its side (nose to tail, along the centreline as single file) and at
    least ``spacing_m`` from every car (centre to centre in the plane). Empty when the lane is too narrow."""
    L = track.length_m
    m = len(grid)
    blocked = np.flatnonzero(~free)
    first = 0 if len(blocked) == 0 else (int(blocked[-1]) + 1) % m
    placed: list[tuple[float, float, int, float, float]] = []  # s, offset, side, x, y

    def ahead(a: float, b: float) -> float:
        return (b - a) % L

    side = 1
    for step in range(m):
        j = (first + step) % m
        if not free[j]:
            continue
        s = float(grid[j])
        i = int(s / L * track.n)
        half = min(track.half_widths(i + k)[0 if side > 0 else 1] for k in (-1, 0, 1))
        # Rounded towards the centreline to 0.1 mm, so the scenario reads well and keeps the edge room.
        offset = side * math.floor(min(spacing_m / 2, half - edge_m) * 1e4) / 1e4
        if offset * side <= 0:
            continue
        x, y, _ = track.station(s, offset)
        if placed and min(ahead(placed[-1][0], s), ahead(s, placed[0][0])) < gap_m / 2:
            continue
        if any(p[2] == side and min(ahead(p[0], s), ahead(s, p[0])) < gap_m for p in placed):
            continue
        if any(math.hypot(x - p[3], y - p[4]) < spacing_m for p in placed):
            continue
        placed.append((s, offset, side, x, y))
        side = -side
    return [(p[0], p[1]) for p in placed]


def format_summary(summary: dict) -> str:
    """A short human-readable table of the per-car results."""
    rows = [
        f"scenario {summary['scenario']}: {summary['steps']} steps, {summary['sim_time_s']:.2f} s simulated, "
        f"{'COLLISION' if summary['collided_any'] else 'no collision'}"
    ]
    hdr = (
        f"{'car':<10}{'lap':>6}{'lap s':>8}{'progress':>9}{'mean v':>8}{'|cte| cm':>9}{'clear obs':>10}"
        f"{'clear bnd':>10}{'clear car':>10}{'score':>8}{'QP med us':>10}{'p99 us':>8}"
    )
    rows.append(hdr)
    for cid, c in summary["cars"].items():

        def cm(v: float | None) -> str:
            return f"{100 * v:.1f}" if v is not None else "-"

        state = "yes" if c["completed"] else ("COLL" if c["collided"] else ("trap" if c["trapped"] else "no"))
        lap = f"{c['lap_time_s']:.2f}" if c["lap_time_s"] is not None else "-"
        rows.append(
            f"{cid:<10}{state:>6}{lap:>8}{c['progress']:>9.3f}{c['mean_speed_mps']:>8.3f}"
            f"{100 * c['mean_abs_cte_m']:>9.2f}{cm(c['min_clearance_obstacles_m']):>10}"
            f"{cm(c['min_clearance_boundaries_m']):>10}{cm(c['min_clearance_cars_m']):>10}"
            f"{c['score']:>8.1f}{c['qp_time_median_us']:>10.0f}{c['qp_time_p99_us']:>8.0f}"
        )
    rows.append("(clearances in cm between bodies; score is the thesis' S)")
    return "\n".join(rows)


def exit_status(summary: dict) -> int:
    """0 every car finished its laps, 1 a car collided, 3 otherwise (trapped, or the time ran out)."""
    if summary["collided_any"]:
        return EXIT_COLLISION
    return EXIT_OK if all(c["completed"] for c in summary["cars"].values()) else EXIT_LAPS_NOT_DONE


def run_inprocess(cfg: InProcessConfig) -> int:
    """Run, write outputs, print the summary; returns :func:`exit_status`."""
    from services.sim.core import simulate

    result = simulate(cfg.scenario, duration_s=cfg.duration_s)
    if cfg.summary_path:
        cfg.summary_path.write_text(json.dumps(result.summary, indent=2))
    if cfg.trace_path:
        arrays = {f"{car}/{k}": v for car, tr in result.traces.items() for k, v in tr.items()}
        np.savez_compressed(cfg.trace_path, **arrays)
    if cfg.plot_path:
        from services.sim.plot import plot_run

        plot_run(result, cfg.plot_path)
    if not cfg.quiet:
        print(format_summary(result.summary))
        for flag, path in (("summary", cfg.summary_path), ("trace", cfg.trace_path), ("plot", cfg.plot_path)):
            if path:
                print(f"{flag}: {path}")
    return exit_status(result.summary)


def log_start(cfg: InProcessConfig, args: argparse.Namespace) -> None:
    """The start-up line (INFO), once the flags and the scenario are known to be good."""
    sc = cfg.scenario
    if args.serve_scenario:
        how = "serving the scenario only (lab)"
    elif args.inprocess:
        how = "in process"
    else:
        how = f"real time, controllers {args.controllers}, perception {args.perception}, actuator {args.actuator}"
    log_startup(
        log,
        "sim",
        scenario=f"'{sc.name}'",
        cars=", ".join(c.id for c in sc.cars),
        mode=how,
        bus=None if args.inprocess else describe_bus(args),
        duration=f"at most {cfg.duration_s:g} s" if cfg.duration_s else None,
    )


def _run(args: argparse.Namespace) -> int:
    cfg = resolve(args)
    if not args.inprocess and not args.serve_scenario:
        from services.sim.realtime import run_realtime

        return run_realtime(cfg, args)  # logs the start once its own checks have passed
    log_start(cfg, args)
    if args.serve_scenario:
        from services.sim.realtime import serve_scenario

        return serve_scenario(cfg, args)
    return run_inprocess(cfg)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.quiet and args.log_level in ("DEBUG", "INFO"):
        args.log_level = "WARNING"  # --quiet: "nothing but warnings and errors", the log included
    setup_logging(args.log_level)
    return guarded(lambda: _run(args))


if __name__ == "__main__":
    sys.exit(main())
