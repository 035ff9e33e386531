"""Calibration: HSV thresholds from a marker ROI, homography from point pairs, JSON calibration file.

Thresholds (``derive_hsv_range``): of the ROI pixels, keep the saturated and bright ones (marker
candidates), find the dominant hue on the circular hue histogram, keep the pixels within
``hue_window`` of it and take robust percentiles: hue from p to 100-p of the wrapped deviation from the
peak (+ margin; the interval wraps through 0 for red), S and V lower bounds a fraction of their p-th
percentile (headroom for dimmer light), upper bounds 255.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import msgspec
import numpy as np

from .camera import CameraModel, CameraSpec, fit_scale_factor
from .detect import CarCalibration, Detector, DetectorConfig, HsvRange

__all__ = [
    "CalibrateConfig",
    "CalibrationError",
    "CalibrationFile",
    "DeriveParams",
    "derive_hsv_range",
    "load_calibration",
    "load_image",
    "load_points_file",
    "mask_overlay",
    "parse_points",
    "parse_roi",
    "run_calibrate",
    "save_calibration",
]


class CalibrationError(Exception):
    """Bad calibration input; the message names the file/option and what was expected."""


class CalibrationFile(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """JSON calibration file: camera model and per-car marker calibrations."""

    version: int = 1
    camera: CameraSpec | None = None
    cars: tuple[CarCalibration, ...] = ()

    def camera_model(self) -> CameraModel | None:
        return None if self.camera is None else CameraModel.from_spec(self.camera)

    def car(self, car_id: int) -> CarCalibration | None:
        return next((c for c in self.cars if c.car_id == car_id), None)

    def with_car(self, cal: CarCalibration) -> CalibrationFile:
        others = tuple(c for c in self.cars if c.car_id != cal.car_id)
        return msgspec.structs.replace(self, cars=tuple(sorted(others + (cal,), key=lambda c: c.car_id)))


@dataclass(frozen=True)
class DeriveParams:
    min_saturation: int = 80  # marker candidate pixels: S >= this and V >= min_value
    min_value: int = 60
    hue_window: int = 20  # +- OpenCV hue units around the dominant hue
    percentile: float = 2.0
    hue_margin: int = 4
    saturation_factor: float = 0.6
    value_factor: float = 0.5
    floor_saturation: int = 60  # never accept S or V below these (grey track, dark car body)
    floor_value: int = 50
    min_pixels: int = 12


def derive_hsv_range(bgr: np.ndarray, params: DeriveParams | None = None) -> HsvRange:
    """HSV thresholds of the dominant saturated colour in a BGR crop (see module docstring)."""
    p = params or DeriveParams()
    hsv = cv2.cvtColor(np.ascontiguousarray(bgr), cv2.COLOR_BGR2HSV).reshape(-1, 3).astype(np.int32)
    cand = hsv[(hsv[:, 1] >= p.min_saturation) & (hsv[:, 2] >= p.min_value)]
    if cand.shape[0] < p.min_pixels:
        raise CalibrationError(
            f"only {cand.shape[0]} saturated pixels (S >= {p.min_saturation}, V >= {p.min_value}) "
            f"in the ROI, need >= {p.min_pixels}: put the ROI on the marker patch"
        )
    hist = np.bincount(cand[:, 0], minlength=180).astype(np.float64)
    smooth = sum(np.roll(hist, k) for k in range(-3, 4))  # circular smoothing
    peak = int(np.argmax(smooth))
    dev = (cand[:, 0] - peak + 90) % 180 - 90  # wrapped deviation in [-90, 90)
    sel = cand[np.abs(dev) <= p.hue_window]
    dev = dev[np.abs(dev) <= p.hue_window]
    lo_d = math.floor(np.percentile(dev, p.percentile)) - p.hue_margin
    hi_d = math.ceil(np.percentile(dev, 100 - p.percentile)) + p.hue_margin
    h_lo, h_hi = (peak + lo_d) % 180, (peak + hi_d) % 180
    s_lo = max(p.floor_saturation, int(p.saturation_factor * np.percentile(sel[:, 1], p.percentile)))
    v_lo = max(p.floor_value, int(p.value_factor * np.percentile(sel[:, 2], p.percentile)))
    return HsvRange((int(h_lo), s_lo, v_lo), (int(h_hi), 255, 255))


def mask_overlay(
    frame: np.ndarray, rng: HsvRange, roi: tuple[int, int, int, int] | None = None
) -> np.ndarray:
    """The frame with pixels inside rng tinted magenta (whole frame: shows false positives too), ROI boxed."""
    mask = rng.mask(cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)) > 0
    out = (frame.astype(np.float32) * 0.45).astype(np.uint8)
    out[mask] = (255, 0, 255)
    if roi is not None:
        x, y, w, h = roi
        cv2.rectangle(out, (x, y), (x + w - 1, y + h - 1), (0, 255, 255), 1)
    return out


# --- file and argument parsing ----------------------------------------------------------------------
def load_calibration(path: Path) -> CalibrationFile:
    """Read a calibration JSON file; CalibrationError names the file and the bad key path."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise CalibrationError(f"calibration file not found: {path}") from None
    except OSError as e:
        raise CalibrationError(f"cannot read calibration file {path}: {e.strerror}") from None
    try:
        cal = msgspec.json.decode(raw, type=CalibrationFile)
    except (msgspec.ValidationError, msgspec.DecodeError) as e:
        raise CalibrationError(f"calibration file {path}: {e}") from None
    if cal.version != 1:
        raise CalibrationError(f"calibration file {path}: unsupported version {cal.version}, expected 1")
    try:
        cal.camera_model()
    except ValueError as e:
        raise CalibrationError(f"calibration file {path}: camera: {e}") from None
    return cal


def save_calibration(path: Path, cal: CalibrationFile) -> None:
    """Write atomically (temp file + rename): an interrupted write never leaves a broken file."""
    data = msgspec.json.format(msgspec.json.encode(cal), indent=2) + b"\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_image(path: Path) -> np.ndarray:
    if not path.exists():
        raise CalibrationError(f"image file not found: {path}")
    if not path.is_file():
        raise CalibrationError(f"image path is not a file: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise CalibrationError(f"cannot decode image {path} (not an image file, or corrupt)")
    return img


def parse_roi(text: str) -> tuple[int, int, int, int]:
    """'x,y,w,h' (pixels, top-left corner and size) -> tuple."""
    parts = text.split(",")
    try:
        x, y, w, h = (int(v) for v in parts)
    except ValueError:
        raise CalibrationError(f"--roi {text!r}: expected four integers x,y,w,h (pixels)") from None
    if w <= 0 or h <= 0:
        raise CalibrationError(f"--roi {text!r}: width and height must be > 0")
    return x, y, w, h


def check_roi(roi: tuple[int, int, int, int], shape: tuple[int, ...]) -> None:
    x, y, w, h = roi
    H, W = shape[:2]
    if x < 0 or y < 0 or x + w > W or y + h > H:
        raise CalibrationError(f"--roi {x},{y},{w},{h} extends outside the {W}x{H} image")


def parse_points(text: str) -> tuple[np.ndarray, np.ndarray]:
    """'u,v=x,y;u,v=x,y;...' (pixels = metres) -> (pixel (N,2), world (N,2))."""
    px, world = [], []
    for i, item in enumerate(t for t in text.split(";") if t.strip()):
        try:
            lhs, rhs = item.split("=")
            u, v = (float(a) for a in lhs.split(","))
            x, y = (float(a) for a in rhs.split(","))
        except ValueError:
            raise CalibrationError(f"--points item {i + 1} {item.strip()!r}: expected u,v=x,y") from None
        px.append((u, v))
        world.append((x, y))
    return np.array(px, dtype=np.float64).reshape(-1, 2), np.array(world, dtype=np.float64).reshape(-1, 2)


class _PointPair(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    pixel: tuple[float, float]
    world_m: tuple[float, float]


def load_points_file(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """JSON list of {"pixel": [u, v], "world_m": [x, y]} -> (pixel (N,2), world (N,2))."""
    try:
        pairs = msgspec.json.decode(path.read_bytes(), type=list[_PointPair])
    except FileNotFoundError:
        raise CalibrationError(f"points file not found: {path}") from None
    except (msgspec.ValidationError, msgspec.DecodeError) as e:
        raise CalibrationError(
            f'points file {path}: {e} (expected [{{"pixel": [u, v], "world_m": [x, y]}}, ...])'
        ) from None
    px = np.array([p.pixel for p in pairs], dtype=np.float64).reshape(-1, 2)
    return px, np.array([p.world_m for p in pairs], dtype=np.float64).reshape(-1, 2)


# --- the calibrate command ------------------------------------------------------------------------
@dataclass(frozen=True)
class CalibrateConfig:
    calibration: Path
    image: Path | None = None
    car_id: int | None = None
    roi: tuple[int, int, int, int] | None = None
    patch: str = "front"  # "front" | "rear"
    mask_out: Path | None = None
    points: tuple[tuple[float, float, float, float], ...] = ()  # (u, v, x, y)
    scale_m_per_px: float | None = None
    origin_px: tuple[float, float] | None = None
    size_px: tuple[int, int] | None = None  # (width, height) when no image is given
    patch_diameter_m: float | None = None
    front_offset_m: float | None = None
    rear_offset_m: float | None = None


def _camera_size(cfg: CalibrateConfig, image: np.ndarray | None, old: CalibrationFile) -> tuple[int, int]:
    if image is not None:
        return image.shape[1], image.shape[0]
    if cfg.size_px is not None:
        return cfg.size_px
    if old.camera is not None:
        return old.camera.width_px, old.camera.height_px
    raise CalibrationError("camera size unknown: give --image or --size WxH")


def run_calibrate(cfg: CalibrateConfig) -> list[str]:
    """Update the calibration file as asked; returns human-readable summary lines."""
    if cfg.car_id is None and cfg.roi is None and not cfg.points and cfg.scale_m_per_px is None:
        raise CalibrationError(
            "nothing to calibrate: give --car and --roi, --points/--points-file, or --scale"
        )
    if (cfg.car_id is None) != (cfg.roi is None):
        raise CalibrationError("--car and --roi must be given together")
    if cfg.roi is not None and cfg.image is None:
        raise CalibrationError("--roi needs --image")
    if cfg.patch not in ("front", "rear"):
        raise CalibrationError(f"--patch {cfg.patch!r}: expected front or rear")
    old = load_calibration(cfg.calibration) if cfg.calibration.exists() else CalibrationFile()
    image = load_image(cfg.image) if cfg.image is not None else None
    cal = old
    lines: list[str] = []
    old_cam = old.camera_model()
    if cfg.points:
        pts = np.array(cfg.points, dtype=np.float64)
        w, h = _camera_size(cfg, image, old)
        k = None if old_cam is None else old_cam.camera_matrix
        d = None if old_cam is None else old_cam.dist_coeffs
        try:
            cam = CameraModel.from_point_pairs(w, h, pts[:, :2], pts[:, 2:], k, d)
        except ValueError as e:
            raise CalibrationError(f"--points: {e}") from None
        err = np.linalg.norm(cam.pixel_to_world(pts[:, :2]) - pts[:, 2:], axis=1)
        cal = msgspec.structs.replace(cal, camera=cam.to_spec())
        lines.append(
            f"homography from {len(pts)} point pairs: max pixel->world error {err.max() * 1e3:.3f} mm"
        )
        if len(pts) >= 2:
            s, _, _ = fit_scale_factor(pts[:, 2:], pts[:, :2])
            lines.append(f"  (equivalent single scale factor: {s * 1e3:.4f} mm/px)")
    elif cfg.scale_m_per_px is not None:
        w, h = _camera_size(cfg, image, old)
        try:
            cam = CameraModel.from_scale(w, h, cfg.scale_m_per_px, cfg.origin_px)
        except ValueError as e:
            raise CalibrationError(f"--scale: {e}") from None
        cal = msgspec.structs.replace(cal, camera=cam.to_spec())
        lines.append(
            f"scale camera {w}x{h}: {cfg.scale_m_per_px * 1e3:.4f} mm/px, origin {cam.world_to_px[:2, 2]}"
        )
    if cfg.car_id is not None and cfg.roi is not None and image is not None:
        check_roi(cfg.roi, image.shape)
        x, y, w, h = cfg.roi
        rng = derive_hsv_range(image[y : y + h, x : x + w])
        prev = cal.car(cfg.car_id)
        if prev is None and cfg.patch == "rear":
            raise CalibrationError(
                f"car {cfg.car_id} has no calibration yet: calibrate its front patch first"
            )
        layout: dict[str, object] = {}
        for key in ("patch_diameter_m", "front_offset_m", "rear_offset_m"):
            if getattr(cfg, key) is not None:
                layout[key] = getattr(cfg, key)
        try:
            if prev is None:
                car = CarCalibration(cfg.car_id, rng, **layout)  # type: ignore[arg-type]
            else:
                car = msgspec.structs.replace(prev, **{cfg.patch: rng}, **layout)
                car.__post_init__()
        except ValueError as e:
            raise CalibrationError(f"car {cfg.car_id}: {e}") from None
        cal = cal.with_car(car)
        wrap = " (wraps through 0)" if rng.wraps else ""
        lines.append(
            f"car {cfg.car_id} {cfg.patch}: H {rng.lower[0]}..{rng.upper[0]}{wrap}, "
            f"S {rng.lower[1]}..{rng.upper[1]}, V {rng.lower[2]}..{rng.upper[2]}"
        )
        mask_path = cfg.mask_out or cfg.calibration.with_name(
            f"{cfg.calibration.stem}.car{cfg.car_id}.{cfg.patch}.mask.png"
        )
        mask_path.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(mask_path), mask_overlay(image, rng, cfg.roi)):
            raise CalibrationError(f"cannot write mask image {mask_path}")
        lines.append(f"mask overlay written to {mask_path}")
        check_cam = cal.camera_model()
        if check_cam is not None and (check_cam.width_px, check_cam.height_px) == (
            image.shape[1],
            image.shape[0],
        ):
            det = Detector([car], check_cam, DetectorConfig()).detect(image)[0]
            if det.ok:
                head = "" if det.heading_rad is None else f", heading {math.degrees(det.heading_rad):.1f} deg"
                lines.append(f"check: car {car.car_id} detected at ({det.x_m:.4f}, {det.y_m:.4f}) m{head}")
            else:
                lines.append(
                    f"check: car {car.car_id} NOT detected in the image: {det.reason} ({det.detail})"
                )
    save_calibration(cfg.calibration, cal)
    lines.append(f"calibration written to {cfg.calibration}")
    return lines
