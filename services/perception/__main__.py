"""Command line: ``python -m services.perception {calibrate,run} ...`` (see --help)."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from common.cli import add_bus_args, add_rerun_args, guarded
from common.errors import UserError

from .calibrate import (
    CalibrateConfig,
    CalibrationError,
    load_points_file,
    parse_points,
    parse_roi,
    run_calibrate,
)
from .render import RenderConfig
from .service import BusFlags, PerceptionServiceConfig, RunConfig, parse_source

DEFAULT_CALIBRATION = Path("perception_calibration.json")

RUN_DESCRIPTION = """\
Publish every car's state (CarState, source "camera") on up2speed/car/<id>/state from an overhead camera.

--source sim: the simulator publishes each car's true pose on up2speed/car/<id>/truth and the scenario on
up2speed/world/scenario; at --rate-hz a synthetic overhead frame of the scenario (track, obstacles, cars
with two colour patches in hues from their colour) is rendered from the newest truths and processed.
--source 0 | video.avi | rtsp://...: an OpenCV camera, file or stream with the calibration file
(homography and thresholds from 'calibrate'); a live source is reopened with backoff when it fails.

Only cars detected in a frame get a state (a lost car's controller then stops on stale state).
Stamps: t_acquired = capture, t_frame_ready = frame in memory, t_processed = just before publishing.
A status line goes to stderr every --status-period-s (log level INFO). Ctrl-C / SIGTERM: clean exit 0.
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.perception",
        description="Overhead-camera perception: colour-marker detection and state estimation of the cars.",
    )
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser(
        "calibrate",
        help="derive HSV thresholds from a marker ROI and/or fit the camera homography (headless)",
        description="Derive a car's HSV marker thresholds from a ROI of a frame and/or fit the world->pixel "
        "homography from point pairs; results are merged into the calibration JSON file.",
    )
    c.add_argument("--image", type=Path, help="frame (PNG/JPEG) to calibrate from")
    c.add_argument("--car", type=int, dest="car_id", help="car id whose marker is in --roi")
    c.add_argument("--roi", help="x,y,w,h pixel rectangle on the car's marker patch")
    c.add_argument("--patch", choices=("front", "rear"), default="front", help="which patch the ROI covers")
    c.add_argument("--calibration", type=Path, default=DEFAULT_CALIBRATION, help="calibration JSON (updated)")
    c.add_argument("--mask-out", type=Path, help="mask overlay PNG (default: next to the calibration file)")
    c.add_argument("--points", help='point pairs "u,v=x,y;..." (pixels = metres), >= 4, fits the homography')
    c.add_argument("--points-file", type=Path, help='JSON [{"pixel": [u, v], "world_m": [x, y]}, ...]')
    c.add_argument("--scale", type=float, dest="scale_m_per_px", help="single scale factor (m per pixel)")
    c.add_argument("--origin", help="u0,v0 pixel of world (0, 0) for --scale (default: image centre)")
    c.add_argument("--size", help="WxH camera size when no --image is given")
    c.add_argument("--patch-diameter-m", type=float, help="marker patch diameter (m)")
    c.add_argument(
        "--front-offset-m", type=float, help="front patch centre ahead of the car reference point (m)"
    )
    c.add_argument("--rear-offset-m", type=float, help="rear patch centre along the heading (m, negative)")
    r = sub.add_parser(
        "run",
        help="perception service over Zenoh: simulator truth or a camera -> car states",
        description=RUN_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    r.add_argument("--source", default="sim", help="'sim' (default), a camera index, a video file or a stream URL")
    r.add_argument(
        "--calibration",
        type=Path,
        default=None,
        help=f"calibration JSON of a camera source (default {DEFAULT_CALIBRATION}; not used with sim)",
    )
    r.add_argument("--rate-hz", type=float, default=30.0, help="frames per second (default 30, a camera's rate)")
    r.add_argument("--resolution", default="1280x720", metavar="WxH",
                   help="sim: rendered frame size (default 1280x720)")
    d = RenderConfig()
    r.add_argument("--noise-dn", type=float, default=d.noise_sigma_dn,
                   help=f"sim: pixel noise sigma in 8-bit units (default {d.noise_sigma_dn})")
    r.add_argument("--exposure-ms", type=float, default=d.exposure_s * 1e3,
                   help=f"sim: exposure time, sets the motion blur (default {d.exposure_s * 1e3:g} ms)")
    r.add_argument("--gain", type=float, default=d.gain,
                   help=f"sim: lighting, a global brightness gain (default {d.gain:g})")
    r.add_argument("--gradient", type=float, default=d.gradient_x,
                   help="sim: lighting, relative gain change across the image width (0.3 -> +-15 %%; default 0)")
    r.add_argument("--drop-prob", type=float, default=d.drop_probability,
                   help="sim: probability that a frame is dropped (default 0)")
    r.add_argument("--seed", type=int, default=0, help="sim: noise seed (default 0)")
    r.add_argument("--max-truth-age-ms", type=float, default=100.0,
                   help="sim: a car whose newest truth is older than this is not drawn (default 100)")
    r.add_argument("--car-id", action="append", default=[], metavar="N=ID",
                   help="camera: publish calibration car N as car id ID (default car<N>); repeatable")
    r.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds (default: run)")
    r.add_argument("--status-period-s", type=float, default=5.0, help="status line period (default 5 s)")
    r.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    add_bus_args(r)
    add_rerun_args(r)
    return p


def _pair(text: str, name: str, kind: type) -> tuple:
    sep = "x" if name == "--size" else ","
    try:
        a, b = (kind(v) for v in text.split(sep))
    except ValueError:
        form = "WxH" if name == "--size" else "a,b"
        raise CalibrationError(f"{name} {text!r}: expected {form}") from None
    return a, b


def _run_config(ns: argparse.Namespace) -> RunConfig:
    """Validate the ``run`` flags (UserError naming the flag)."""
    source = parse_source(ns.source)
    try:
        w_text, h_text = ns.resolution.lower().split("x")
        width, height = int(w_text), int(h_text)
    except ValueError:
        raise UserError(f"--resolution {ns.resolution!r}: expected WxH, e.g. 1280x720") from None
    if not (16 <= width <= 8192 and 16 <= height <= 8192):
        raise UserError(f"--resolution {ns.resolution}: expected 16..8192 pixels per side")
    if not (0.1 <= ns.rate_hz <= 1000):
        raise UserError(f"--rate-hz: expected 0.1..1000, got {ns.rate_hz}")
    if not (0 <= ns.noise_dn <= 100):
        raise UserError(f"--noise-dn: expected 0..100, got {ns.noise_dn}")
    if not (0 <= ns.exposure_ms <= 100):
        raise UserError(f"--exposure-ms: expected 0..100, got {ns.exposure_ms}")
    if not (0.1 <= ns.gain <= 10):
        raise UserError(f"--gain: expected 0.1..10, got {ns.gain}")
    if not (-1 <= ns.gradient <= 1):
        raise UserError(f"--gradient: expected -1..1, got {ns.gradient}")
    if not (0 <= ns.drop_prob < 1):
        raise UserError(f"--drop-prob: expected 0 <= p < 1, got {ns.drop_prob}")
    if ns.seed < 0:
        raise UserError(f"--seed: expected >= 0, got {ns.seed}")
    if not (0 < ns.max_truth_age_ms <= 10000):
        raise UserError(f"--max-truth-age-ms: expected 0 < ms <= 10000, got {ns.max_truth_age_ms}")
    if ns.duration is not None and not (0 < ns.duration <= 86400):
        raise UserError(f"--duration: expected 0 < S <= 86400, got {ns.duration}")
    if not (0.1 <= ns.status_period_s <= 3600):
        raise UserError(f"--status-period-s: expected 0.1..3600, got {ns.status_period_s}")
    names: list[tuple[int, str]] = []
    for item in ns.car_id:
        n, sep, name = item.partition("=")
        if not sep or not n.strip().isdigit() or not name.strip():
            raise UserError(f"--car-id {item!r}: expected N=ID, e.g. 1=car1")
        names.append((int(n), name.strip()))
    if source.kind == "sim" and (ns.calibration is not None or names):
        raise UserError("--calibration and --car-id are for camera sources; --source sim takes the cars "
                        "and their colours from the scenario")
    calibration = None if source.kind == "sim" else (ns.calibration or DEFAULT_CALIBRATION)
    svc = PerceptionServiceConfig(
        source=source,
        rate_hz=ns.rate_hz,
        width_px=width,
        height_px=height,
        render=RenderConfig(noise_sigma_dn=ns.noise_dn, exposure_s=ns.exposure_ms / 1e3, gain=ns.gain,
                            gradient_x=ns.gradient, drop_probability=ns.drop_prob),
        seed=ns.seed,
        max_truth_age_ms=ns.max_truth_age_ms,
        car_names=tuple(names),
        status_period_s=ns.status_period_s,
    )
    bus = BusFlags(ns.zenoh_mode, tuple(ns.connect), tuple(ns.listen), ns.zenoh_config)
    return RunConfig(svc, calibration, bus, ns.rerun, ns.duration)


def config_from_args(ns: argparse.Namespace) -> CalibrateConfig | RunConfig:
    if ns.command == "run":
        return _run_config(ns)
    points: list[tuple[float, float, float, float]] = []
    if ns.points and ns.points_file:
        raise CalibrationError("give either --points or --points-file, not both")
    if ns.points or ns.points_file:
        px, world = parse_points(ns.points) if ns.points else load_points_file(ns.points_file)
        points = [(float(a), float(b), float(c), float(d)) for (a, b), (c, d) in zip(px, world, strict=True)]
        if len(points) < 4:
            raise CalibrationError(f"homography needs >= 4 point pairs, got {len(points)}")
    return CalibrateConfig(
        calibration=ns.calibration,
        image=ns.image,
        car_id=ns.car_id,
        roi=parse_roi(ns.roi) if ns.roi else None,
        patch=ns.patch,
        mask_out=ns.mask_out,
        points=tuple(points),
        scale_m_per_px=ns.scale_m_per_px,
        origin_px=_pair(ns.origin, "--origin", float) if ns.origin else None,
        size_px=_pair(ns.size, "--size", int) if ns.size else None,
        patch_diameter_m=ns.patch_diameter_m,
        front_offset_m=ns.front_offset_m,
        rear_offset_m=ns.rear_offset_m,
    )


def main(cfg: CalibrateConfig | RunConfig) -> int:
    """Run one command; returns the process exit code. Errors: message on stderr, exit 2."""
    if isinstance(cfg, RunConfig):
        from .service import main as run_service

        return guarded(lambda: run_service(cfg))
    try:
        for line in run_calibrate(cfg):
            print(line)
    except CalibrationError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def cli(argv: Sequence[str] | None = None) -> int:
    ns = build_parser().parse_args(argv)
    if ns.command == "run":
        logging.basicConfig(level=ns.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        cfg = config_from_args(ns)
    except (CalibrationError, UserError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        return main(cfg)
    except KeyboardInterrupt:  # the calibration file is written atomically: nothing half-written
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(cli())
