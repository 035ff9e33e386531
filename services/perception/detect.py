"""Colour-marker detection: HSV segmentation per car, plausible-blob centroid, ROI tracking.

Per car and frame (thesis 7.1.1, made faster and more robust):
  1. If a prior (predicted position) is given, crop a square region of interest around it, convert only
     the crop to HSV, threshold with ``cv2.inRange`` (two ranges when the hue wraps, e.g. red) and label
     blobs (external contours + pixel moments).
  2. Reject blobs of implausible area (bounds from the patch diameter and the local camera scale), extent
     (area / bounding-box area) or aspect ratio, and blobs whose pixels also match another car's
     thresholds (ambiguous colours).
  3. With two patches, pick the front/rear pair whose separation matches the marker layout; the vector
     rear -> front gives the heading, and the reference point follows from the patch offsets.
  4. When there is no prior or the ROI search fails, search the full frame (counted in
     ``Detection.full_frame``): one HSV conversion of a downsampled copy shared by all lost cars
     gives candidates that are then refined by the ROI search at full resolution.

Bad frames (None, wrong type/dtype/shape/size) give a failed Detection with a reason, never an exception.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import cv2
import msgspec
import numpy as np

from .camera import CameraModel

__all__ = [
    "CarCalibration",
    "Detection",
    "Detector",
    "DetectorConfig",
    "HsvRange",
    "Prior",
    "Reason",
    "validate_frame",
]

Reason = Literal["ok", "no_frame", "bad_frame", "no_marker", "implausible_blob", "ambiguous", "out_of_view"]


class HsvRange(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Inclusive OpenCV HSV box: H in 0..179, S and V in 0..255. lower[0] > upper[0] means the hue
    interval wraps through 0 (red): H >= lower[0] or H <= upper[0]."""

    lower: tuple[int, int, int]
    upper: tuple[int, int, int]

    def __post_init__(self) -> None:
        for name, t in (("lower", self.lower), ("upper", self.upper)):
            if not (0 <= t[0] <= 179 and 0 <= t[1] <= 255 and 0 <= t[2] <= 255):
                raise ValueError(f"HSV {name} {list(t)} outside H 0..179, S 0..255, V 0..255")
        if self.lower[1] > self.upper[1] or self.lower[2] > self.upper[2]:
            raise ValueError(f"HSV lower {list(self.lower)} above upper {list(self.upper)} in S or V")

    @property
    def wraps(self) -> bool:
        return self.lower[0] > self.upper[0]

    def hue_intervals(self) -> list[tuple[int, int]]:
        if self.wraps:
            return [(0, self.upper[0]), (self.lower[0], 179)]
        return [(self.lower[0], self.upper[0])]

    def overlaps(self, other: HsvRange) -> bool:
        """True when some HSV value lies in both boxes."""
        if self.upper[1] < other.lower[1] or other.upper[1] < self.lower[1]:
            return False
        if self.upper[2] < other.lower[2] or other.upper[2] < self.lower[2]:
            return False
        return any(
            a0 <= b1 and b0 <= a1 for a0, a1 in self.hue_intervals() for b0, b1 in other.hue_intervals()
        )

    def mask(self, hsv: np.ndarray) -> np.ndarray:
        """uint8 mask (255 inside) of an HSV image."""
        lo, hi = self.lower, self.upper
        if not self.wraps:
            return cv2.inRange(hsv, lo, hi)
        m = cv2.inRange(hsv, (0, lo[1], lo[2]), (hi[0], hi[1], hi[2]))
        return cv2.bitwise_or(m, cv2.inRange(hsv, (lo[0], lo[1], lo[2]), (179, hi[1], hi[2])), dst=m)


class CarCalibration(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """What perception knows about one car's marker: thresholds and layout (metres, along the heading
    from the car's reference point). front_offset_m None -> 0.025 with a rear patch, else 0."""

    car_id: int
    front: HsvRange
    rear: HsvRange | None = None
    patch_diameter_m: float = 0.025
    front_offset_m: float | None = None
    rear_offset_m: float = -0.025

    def __post_init__(self) -> None:
        if not 0.002 <= self.patch_diameter_m <= 0.5:
            raise ValueError(f"patch_diameter_m {self.patch_diameter_m} outside 0.002..0.5 m")
        if self.rear is not None and abs(self.front_offset - self.rear_offset_m) < self.patch_diameter_m:
            raise ValueError("front and rear patches overlap: |front_offset_m - rear_offset_m| < diameter")

    @property
    def front_offset(self) -> float:
        if self.front_offset_m is not None:
            return self.front_offset_m
        return 0.025 if self.rear is not None else 0.0


@dataclass(frozen=True)
class DetectorConfig:
    """Detection tuning. Areas are relative to the expected patch area pi (d/2)^2 in px^2."""

    roi_half_size_m: float = 0.12  # half side of the square search window around the prediction
    area_min_frac: float = 0.3
    area_max_frac: float = 4.0  # motion blur elongates blobs
    min_extent: float = 0.3  # blob area / bounding-box area (disc: pi/4)
    max_aspect: float = 4.0  # bounding-box long / short side
    ambiguous_frac: float = 0.3  # blob rejected if this fraction of it matches another car's thresholds
    pair_tolerance_frac: float = 0.35  # allowed relative error of the front-rear separation
    coarse_patch_px: float = 6.0  # full-frame search downsamples so a patch stays >= this many px wide
    max_coarse_candidates: int = 4
    max_mask_components: int = 12  # more blobs in a search window = clutter (noise, bad thresholds): reject
    require_pair_to_acquire: bool = True  # full-frame search: a two-patch car needs both patches


@dataclass(frozen=True)
class Prior:
    """Predicted car reference point (m) and heading (rad, None if unknown); search half size (m)."""

    x_m: float
    y_m: float
    theta_rad: float | None = None
    half_size_m: float | None = None


@dataclass(frozen=True)
class Detection:
    """Result for one car in one frame. Pixel coordinates are raw image pixels (u right, v down)."""

    car_id: int
    reason: Reason
    detail: str = ""
    x_m: float = math.nan
    y_m: float = math.nan
    heading_rad: float | None = None  # from the rear -> front patch vector, when both were found
    front_px: tuple[float, float] | None = None
    rear_px: tuple[float, float] | None = None
    front_area_px: int = 0
    full_frame: bool = False  # the full-frame search ran for this car in this frame

    @property
    def ok(self) -> bool:
        return self.reason == "ok"


@dataclass(frozen=True)
class _Blob:
    u: float
    v: float
    area: int


def validate_frame(frame: object, camera: CameraModel | None = None) -> str | None:
    """None if frame is a usable (H, W, 3) uint8 BGR image (of the camera's size), else why not."""
    if frame is None:
        return "no frame (dropped frame or camera disconnected)"
    if not isinstance(frame, np.ndarray):
        return f"frame is {type(frame).__name__}, expected numpy.ndarray"
    if frame.dtype != np.uint8:
        return f"frame dtype {frame.dtype}, expected uint8"
    if frame.ndim != 3 or frame.shape[2] != 3:
        return f"frame shape {frame.shape}, expected (H, W, 3) BGR"
    if frame.size == 0:
        return "frame is empty"
    if camera is not None and (frame.shape[0] != camera.height_px or frame.shape[1] != camera.width_px):
        return f"frame size {frame.shape[1]}x{frame.shape[0]}, camera is {camera.width_px}x{camera.height_px}"
    return None


class Detector:
    """Immutable detector for a fixed camera and set of car calibrations; ``detect`` is pure."""

    def __init__(self, calibrations: Sequence[CarCalibration], camera: CameraModel, cfg: DetectorConfig):
        ids = [c.car_id for c in calibrations]
        if len(set(ids)) != len(ids):
            raise ValueError(f"duplicate car_id in calibrations: {ids}")
        self.calibrations = tuple(calibrations)
        self.camera = camera
        self.cfg = cfg
        ranges = [(c.car_id, r) for c in calibrations for r in (c.front, c.rear) if r is not None]
        # other cars' ranges that overlap each range: only these need the ambiguity test
        self._rivals: dict[tuple[int, int], list[HsvRange]] = {}
        for cal in calibrations:
            for idx, r in enumerate((cal.front, cal.rear)):
                if r is not None:
                    self._rivals[(cal.car_id, idx)] = [
                        o for cid, o in ranges if cid != cal.car_id and r.overlaps(o)
                    ]
        w, h = camera.width_px, camera.height_px
        centre_scale = camera.px_per_m_at_pixel((w - 1) / 2, (h - 1) / 2)
        smallest = min((c.patch_diameter_m for c in calibrations), default=0.025) * centre_scale
        self.coarse_factor = max(1, int(smallest // cfg.coarse_patch_px))

    # --- public ---------------------------------------------------------------------------------
    def detect(self, frame: object, priors: Mapping[int, Prior | None] | None = None) -> list[Detection]:
        """Detect all calibrated cars; priors maps car_id -> predicted position (missing/None: lost)."""
        bad = validate_frame(frame, self.camera)
        if bad is not None:
            reason: Reason = "no_frame" if frame is None else "bad_frame"
            return [Detection(c.car_id, reason, bad) for c in self.calibrations]
        assert isinstance(frame, np.ndarray)
        priors = priors or {}
        out: dict[int, Detection] = {}
        lost: list[CarCalibration] = []
        for cal in self.calibrations:
            prior = priors.get(cal.car_id)
            if prior is not None:
                det = self._detect_near_world(frame, cal, prior)
                if det.ok:
                    out[cal.car_id] = det
                    continue
            lost.append(cal)
        if lost:
            hsv_small = self._coarse_hsv(frame)
            for cal in lost:
                out[cal.car_id] = self._full_frame(frame, hsv_small, cal)
        return [out[c.car_id] for c in self.calibrations]

    # --- internals ------------------------------------------------------------------------------
    def _coarse_hsv(self, frame: np.ndarray) -> np.ndarray:
        k = self.coarse_factor
        if k > 1:
            # INTER_LINEAR: 2x2 average around each coarse pixel centre k i + (k-1)/2; ~7x faster than
            # INTER_AREA at 4K and enough to find candidates, which are refined at full resolution
            size = (frame.shape[1] // k, frame.shape[0] // k)
            small = cv2.resize(frame, size, interpolation=cv2.INTER_LINEAR)
        else:
            small = frame
        return cv2.cvtColor(small, cv2.COLOR_BGR2HSV)

    def _expected_area(self, cal: CarCalibration, px_per_m: float) -> float:
        return math.pi * (cal.patch_diameter_m * px_per_m / 2) ** 2

    def _full_frame(self, frame: np.ndarray, hsv_small: np.ndarray, cal: CarCalibration) -> Detection:
        k = self.coarse_factor
        scale = self.camera.px_per_m_at_pixel((frame.shape[1] - 1) / 2, (frame.shape[0] - 1) / 2)
        expected = self._expected_area(cal, scale) / (k * k)
        # looser bounds on the coarse image: the decimation blurs edges and the scale varies over the frame
        lo, hi = 0.5 * self.cfg.area_min_frac * expected, 1.5 * self.cfg.area_max_frac * expected
        n, comps = _components(cal.front.mask(hsv_small), lo)
        if n == 0:
            return Detection(
                cal.car_id, "no_marker", "no pixel matches the front thresholds", full_frame=True
            )
        comps = [c for c in comps if c.area <= hi]
        if not comps:
            return Detection(
                cal.car_id, "implausible_blob", f"{n} blob(s), none of plausible size", full_frame=True
            )
        comps.sort(key=lambda c: abs(math.log(c.area / expected)))
        last: Detection | None = None
        for c in comps[: self.cfg.max_coarse_candidates]:
            u, v = c.cx * k + (k - 1) / 2, c.cy * k + (k - 1) / 2
            s = self.camera.px_per_m_at_pixel(u, v)
            det = self._detect_in_window(
                frame, cal, u, v, self.cfg.roi_half_size_m * s, s, None, acquiring=True
            )
            if det.ok:
                return _with_full_frame(det)
            last = det
        assert last is not None
        return _with_full_frame(last)

    def _detect_near_world(self, frame: np.ndarray, cal: CarCalibration, prior: Prior) -> Detection:
        u, v = self.camera.world_to_pixel_xy(prior.x_m, prior.y_m)
        if not (math.isfinite(u) and math.isfinite(v)):
            return Detection(cal.car_id, "out_of_view", "prediction maps outside the image")
        s = self.camera.px_per_m_at(prior.x_m, prior.y_m)
        half_m = prior.half_size_m if prior.half_size_m is not None else self.cfg.roi_half_size_m
        return self._detect_in_window(frame, cal, u, v, half_m * s, s, prior.theta_rad, acquiring=False)

    def _detect_in_window(
        self,
        frame: np.ndarray,
        cal: CarCalibration,
        u: float,
        v: float,
        half_px: float,
        px_per_m: float,
        theta: float | None,
        acquiring: bool,
    ) -> Detection:
        """Search a square window centred on pixel (u, v): the predicted reference point when tracking,
        a candidate front-patch blob when acquiring (full-frame search). World coordinates in the result."""
        hgt, wid = frame.shape[:2]
        hp = int(math.ceil(half_px))
        x0, y0 = max(int(round(u)) - hp, 0), max(int(round(v)) - hp, 0)
        x1, y1 = min(int(round(u)) + hp + 1, wid), min(int(round(v)) + hp + 1, hgt)
        if x1 - x0 < 2 or y1 - y0 < 2:
            return Detection(
                cal.car_id, "out_of_view", f"search window at ({u:.0f}, {v:.0f}) px is off the image"
            )
        hsv = cv2.cvtColor(frame[y0:y1, x0:x1], cv2.COLOR_BGR2HSV)
        expected = self._expected_area(cal, px_per_m)
        fronts, why = self._blobs(hsv, cal, 0, expected, x0, y0)
        if not fronts:
            return Detection(cal.car_id, why[0], why[1])
        rears: list[_Blob] = []
        if cal.rear is not None:
            rears, _ = self._blobs(hsv, cal, 1, expected, x0, y0)
        a, b = cal.front_offset, cal.rear_offset_m
        # predicted front-patch pixel: used to choose among several candidate blobs
        if acquiring or theta is None or a == 0.0:
            pu, pv = u, v
        else:
            du, dv = self._world_dir_px(u, v, theta)
            pu, pv = u + du * a * px_per_m, v + dv * a * px_per_m
        best_pair: tuple[float, _Blob, _Blob] | None = None
        if rears:
            sep = abs(a - b) * px_per_m
            for f in fronts:
                for r in rears:
                    err = abs(math.hypot(f.u - r.u, f.v - r.v) - sep) / sep
                    if err <= self.cfg.pair_tolerance_frac:
                        score = err + math.hypot(f.u - pu, f.v - pv) / (sep + 1.0)
                        if best_pair is None or score < best_pair[0]:
                            best_pair = (score, f, r)
        cam = self.camera
        if best_pair is not None:
            _, f, r = best_pair
            fx, fy = cam.pixel_to_world_xy(f.u, f.v)
            rx, ry = cam.pixel_to_world_xy(r.u, r.v)
            heading = math.atan2(fy - ry, fx - rx)
            # f = p + a e, r = p + b e (e unit heading) -> p = (b f - a r) / (b - a)
            px_, py_ = (b * fx - a * rx) / (b - a), (b * fy - a * ry) / (b - a)
            return Detection(cal.car_id, "ok", "", px_, py_, heading, (f.u, f.v), (r.u, r.v), f.area, False)
        if cal.rear is not None and acquiring and self.cfg.require_pair_to_acquire:
            return Detection(cal.car_id, "no_marker", "front patch without a matching rear patch")
        f = min(fronts, key=lambda bl: math.hypot(bl.u - pu, bl.v - pv))
        fx, fy = cam.pixel_to_world_xy(f.u, f.v)
        if a != 0.0 and theta is not None:
            fx, fy = fx - a * math.cos(theta), fy - a * math.sin(theta)
        detail = "rear patch not found" if cal.rear is not None else ""
        if a != 0.0 and theta is None:
            detail = "heading unknown: position is the front patch centre"
        return Detection(cal.car_id, "ok", detail, fx, fy, None, (f.u, f.v), None, f.area, False)

    def _world_dir_px(self, u: float, v: float, theta: float) -> tuple[float, float]:
        """Unit pixel direction of world heading theta at pixel (u, v)."""
        x, y = self.camera.pixel_to_world_xy(u, v)
        eps = 0.01
        u2, v2 = self.camera.world_to_pixel_xy(x + eps * math.cos(theta), y + eps * math.sin(theta))
        n = math.hypot(u2 - u, v2 - v) or 1.0
        return (u2 - u) / n, (v2 - v) / n

    def _blobs(
        self, hsv: np.ndarray, cal: CarCalibration, which: int, expected: float, x0: int, y0: int
    ) -> tuple[list[_Blob], tuple[Reason, str]]:
        """Plausible, unambiguous blobs of one patch colour in an HSV crop at (x0, y0)."""
        rng = cal.front if which == 0 else cal.rear
        assert rng is not None
        name = "front" if which == 0 else "rear"
        cfg = self.cfg
        n, comps = _components(rng.mask(hsv), cfg.area_min_frac * expected)
        if n == 0:
            return [], ("no_marker", f"no pixel matches the {name} thresholds")
        if n > cfg.max_mask_components:
            return [], ("implausible_blob", f"cluttered {name} mask: {n} blobs in the search window")
        if not comps:
            return [], ("no_marker", f"only specks below {cfg.area_min_frac * expected:.0f} px match {name}")
        found: list[_Blob] = []
        n_shape = n_amb = 0
        rivals = self._rivals[(cal.car_id, which)]
        for c in comps:
            w, h, area = c.w, c.h, c.area
            if (
                area > cfg.area_max_frac * expected
                or area < cfg.min_extent * w * h
                or max(w, h) > cfg.max_aspect * min(w, h)
            ):
                n_shape += 1
                continue
            if rivals:
                sub_hsv = hsv[c.y : c.y + h, c.x : c.x + w]
                worst = max(cv2.countNonZero(cv2.bitwise_and(c.own, o.mask(sub_hsv))) for o in rivals)
                if worst > cfg.ambiguous_frac * area:
                    n_amb += 1
                    continue
            found.append(_Blob(c.cx + x0, c.cy + y0, area))
        if found:
            return found, ("ok", "")
        if n_amb:
            return [], ("ambiguous", f"{n_amb} {name} blob(s) also match another car's thresholds")
        return [], ("implausible_blob", f"{n_shape} {name} blob(s) of implausible area or shape")


@dataclass(frozen=True, eq=False)
class _Component:
    x: int  # bounding box in the mask
    y: int
    w: int
    h: int
    area: int  # pixel count
    cx: float  # pixel centroid (pixel centres at integer coordinates)
    cy: float
    own: np.ndarray  # (h, w) uint8 mask of this component's pixels in its bounding box


def _components(mask: np.ndarray, min_area: float) -> tuple[int, list[_Component]]:
    """8-connected blobs of a binary mask via external contours (much faster than
    connectedComponentsWithStats in this OpenCV build). Returns (number of blobs, blobs with >= min_area
    pixels); a blob's pixels are its filled contour AND the mask (holes excluded)."""
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    out = []
    for c in contours:
        x, y, w, h = cv2.boundingRect(c)
        if w * h < min_area:
            continue
        own = np.zeros((h, w), np.uint8)
        cv2.drawContours(own, [c], -1, 255, cv2.FILLED, offset=(-x, -y))
        cv2.bitwise_and(own, mask[y : y + h, x : x + w], dst=own)
        m = cv2.moments(own, binaryImage=True)
        area = m["m00"]
        if area < max(min_area, 1.0):
            continue
        out.append(_Component(x, y, w, h, int(area), m["m10"] / area + x, m["m01"] / area + y, own))
    return len(contours), out


def _with_full_frame(d: Detection) -> Detection:
    return Detection(
        d.car_id,
        d.reason,
        d.detail,
        d.x_m,
        d.y_m,
        d.heading_rad,
        d.front_px,
        d.rear_px,
        d.front_area_px,
        True,
    )
