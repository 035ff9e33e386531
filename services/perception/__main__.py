"""Command line: ``python -m services.perception {calibrate,run} ...`` (see --help)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from .calibrate import (
    CalibrateConfig,
    CalibrationError,
    load_points_file,
    parse_points,
    parse_roi,
    run_calibrate,
)

DEFAULT_CALIBRATION = Path("perception_calibration.json")


@dataclass(frozen=True)
class RunConfig:
    source: str
    calibration: Path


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
    r = sub.add_parser("run", help="live perception service over Zenoh (not wired yet)")
    r.add_argument("--source", default="sim", help="camera index, video file, stream URL or 'sim'")
    r.add_argument("--calibration", type=Path, default=DEFAULT_CALIBRATION)
    return p


def _pair(text: str, name: str, kind: type) -> tuple:
    sep = "x" if name == "--size" else ","
    try:
        a, b = (kind(v) for v in text.split(sep))
    except ValueError:
        form = "WxH" if name == "--size" else "a,b"
        raise CalibrationError(f"{name} {text!r}: expected {form}") from None
    return a, b


def config_from_args(ns: argparse.Namespace) -> CalibrateConfig | RunConfig:
    if ns.command == "run":
        return RunConfig(ns.source, ns.calibration)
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
        # TODO(issue 4): wire PerceptionPipeline to a frame source and the Zenoh bus (lead).
        print("error: run: not wired yet (the Zenoh service is pending; use 'calibrate')", file=sys.stderr)
        return 2
    try:
        for line in run_calibrate(cfg):
            print(line)
    except CalibrationError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def cli(argv: Sequence[str] | None = None) -> int:
    ns = build_parser().parse_args(argv)
    try:
        cfg = config_from_args(ns)
    except CalibrationError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        return main(cfg)
    except KeyboardInterrupt:  # the calibration file is written atomically: nothing half-written
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(cli())
