"""Synthetic overhead camera: renders top-down BGR uint8 frames of the track and cars from true states.

Image formation, per frame (radiance model, values in 8-bit digital numbers, DN):

    I = clip((R_bg (1 - a) + C) G(u, v) + offset + n),  G(u, v) = gain (1 + gx (u/W - 1/2) + gy (v/H - 1/2))

R_bg is the static reflectance image (background, track surface, boundaries, obstacles) rendered once
and cached already lit; C and a are each car's premultiplied colour layer and coverage (anti-aliased),
both convolved with a line kernel of length ``speed * exposure`` along the car's motion (motion blur of a
moving object over a static background); n is Gaussian sensor noise from a seeded numpy Generator.
A frame is dropped (``render`` returns None) with probability ``drop_probability``.

Fast noise: by default a noise field slightly larger than the frame is drawn once and each frame uses a
random window of it (a saturating add of its positive part and subtract of its negative part is exactly
clip(I + n)). Set ``fresh_noise=True`` for independent noise per frame (slower at 4K).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from .camera import CameraModel

__all__ = [
    "CarMarker",
    "CarTruth",
    "Obstacle",
    "RenderConfig",
    "SyntheticCamera",
    "TrackGeometry",
    "hue_to_bgr",
    "stadium_point",
    "stadium_track",
]

BGR = tuple[int, int, int]
_SHIFT = 4  # fixed-point fraction bits for sub-pixel anti-aliased drawing
_ONE = 1 << _SHIFT
_NOISE_PAD_PX = 32


def hue_to_bgr(hue: int, saturation: int = 255, value: int = 230) -> BGR:
    """OpenCV HSV (H 0..179, S, V 0..255) -> BGR tuple."""
    px = np.array([[[hue % 180, saturation, value]]], dtype=np.uint8)
    b, g, r = cv2.cvtColor(px, cv2.COLOR_HSV2BGR)[0, 0]
    return int(b), int(g), int(r)


def _points(a: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 2 or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected a finite (N>=2, 2) array of metres, got shape {arr.shape}")
    arr = arr.copy()
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, eq=False)
class TrackGeometry:
    """Track boundaries as polylines (N,2) in metres; closed=True for a loop (surface = ring between)."""

    left_m: np.ndarray
    right_m: np.ndarray
    closed: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "left_m", _points(self.left_m, "track left boundary"))
        object.__setattr__(self, "right_m", _points(self.right_m, "track right boundary"))


@dataclass(frozen=True)
class Obstacle:
    """Static round obstacle: centre (x_m, y_m), radius_m."""

    x_m: float
    y_m: float
    radius_m: float


@dataclass(frozen=True)
class CarMarker:
    """Static appearance of a 1:43 car: body rectangle plus colour patch(es) seen from above.

    The pose (x, y) is the body centre. The front patch centre sits front_offset_m ahead of it along the
    heading (default 0.025 m with a rear patch, 0 without one); the optional rear patch at rear_offset_m.
    """

    car_id: int
    front_bgr: BGR
    rear_bgr: BGR | None = None
    length_m: float = 0.10
    width_m: float = 0.045
    patch_diameter_m: float = 0.025
    front_offset_m: float | None = None
    rear_offset_m: float = -0.025

    @property
    def front_offset(self) -> float:
        if self.front_offset_m is not None:
            return self.front_offset_m
        return 0.025 if self.rear_bgr is not None else 0.0

    @classmethod
    def from_hue(cls, car_id: int, hue: int, rear_hue: int | None = None, **kw: float) -> CarMarker:
        rear = None if rear_hue is None else hue_to_bgr(rear_hue)
        return cls(car_id, hue_to_bgr(hue), rear, **kw)  # type: ignore[arg-type]


@dataclass(frozen=True)
class CarTruth:
    """True state of one car at the frame time: position (m), heading (rad, CCW from +x), speed (m/s)."""

    car_id: int
    x_m: float
    y_m: float
    theta_rad: float
    speed_mps: float = 0.0


@dataclass(frozen=True)
class RenderConfig:
    """Synthetic camera settings. DN = 8-bit digital number. Defaults are the 'default noise' camera."""

    noise_sigma_dn: float = 3.0
    exposure_s: float = 0.004
    gain: float = 1.0
    offset_dn: float = 0.0
    gradient_x: float = 0.0  # relative gain change across the image width (0.3 -> +-15 %)
    gradient_y: float = 0.0  # relative gain change across the image height
    drop_probability: float = 0.0
    fresh_noise: bool = False
    boundary_width_m: float = 0.012
    background_bgr: BGR = (58, 66, 60)
    track_bgr: BGR = (118, 118, 118)
    boundary_bgr: BGR = (235, 235, 235)
    obstacle_bgr: BGR = (45, 45, 45)
    body_bgr: BGR = (35, 35, 35)

    def __post_init__(self) -> None:
        if not 0.0 <= self.drop_probability <= 1.0:
            raise ValueError(f"drop_probability must be in [0, 1], got {self.drop_probability}")
        if self.noise_sigma_dn < 0 or self.exposure_s < 0 or self.gain <= 0:
            raise ValueError("noise_sigma_dn and exposure_s must be >= 0 and gain > 0")


def stadium_track(
    straight_m: float = 1.6, radius_m: float = 0.7, width_m: float = 0.35, n: int = 240
) -> tuple[TrackGeometry, np.ndarray]:
    """A stadium-shaped loop centred on the world origin: (track, centreline (n, 2)).

    Default: 3.35 m x 1.75 m outside the boundaries, fitting a 3.6 m x 2.0 m camera view.
    """
    s = np.linspace(0.0, 1.0, n, endpoint=False)
    pts = np.array([stadium_point(float(si), straight_m, radius_m)[:2] for si in s])
    centre = np.asarray(pts)
    tang = np.roll(centre, -1, axis=0) - np.roll(centre, 1, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    normal = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
    track = TrackGeometry(centre + normal * width_m / 2, centre - normal * width_m / 2, closed=True)
    return track, centre


def stadium_point(s: float, straight_m: float = 1.6, radius_m: float = 0.7) -> tuple[float, float, float]:
    """Point on the stadium centreline at arc fraction s in [0, 1): (x_m, y_m, heading_rad), CCW."""
    total = 2 * straight_m + 2 * math.pi * radius_m
    d = (s % 1.0) * total
    half = straight_m / 2
    if d < straight_m:  # bottom straight, moving +x
        return -half + d, -radius_m, 0.0
    d -= straight_m
    if d < math.pi * radius_m:  # right arc
        a = -math.pi / 2 + d / radius_m
        return half + radius_m * math.cos(a), radius_m * math.sin(a), a + math.pi / 2
    d -= math.pi * radius_m
    if d < straight_m:  # top straight, moving -x
        return half - d, radius_m, math.pi
    d -= straight_m
    a = math.pi / 2 + d / radius_m
    return -half + radius_m * math.cos(a), radius_m * math.sin(a), a + math.pi / 2


def _fixed(px: np.ndarray) -> np.ndarray:
    return np.round(px * _ONE).astype(np.int32)


def _circle_world(cx: float, cy: float, r: float, n: int = 40) -> np.ndarray:
    a = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    return np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], axis=1)


def _line_kernel(dx: float, dy: float) -> np.ndarray:
    """Normalised box kernel along the segment -d/2..+d/2 (pixels), odd size and centred.

    Built by bilinearly splatting 4 samples per pixel of length, so its first moment is exactly 0
    (no centroid shift) and its variance along d is L^2/12 plus < 1/4 px^2 of splatting.
    """
    length = math.hypot(dx, dy)
    half = int(math.ceil(length / 2)) + 1
    size = 2 * half + 1
    n = max(2, int(math.ceil(4 * length)))
    t = (np.arange(n) + 0.5) / n - 0.5
    xs, ys = half + t * dx, half + t * dy
    x0, y0 = np.floor(xs).astype(int), np.floor(ys).astype(int)
    fx, fy = xs - x0, ys - y0
    k = np.zeros((size, size), np.float64)
    np.add.at(k, (y0, x0), (1 - fx) * (1 - fy))
    np.add.at(k, (y0, x0 + 1), fx * (1 - fy))
    np.add.at(k, (y0 + 1, x0), (1 - fx) * fy)
    np.add.at(k, (y0 + 1, x0 + 1), fx * fy)
    return (k / k.sum()).astype(np.float32)


@dataclass
class _NoiseBank:
    pos: np.ndarray
    neg: np.ndarray


@dataclass
class SyntheticCamera:
    """Renders frames; deterministic for a seed. Static background is rendered and lit once (cached)."""

    camera: CameraModel
    track: TrackGeometry | None
    obstacles: Sequence[Obstacle]
    markers: Sequence[CarMarker]
    config: RenderConfig = field(default_factory=RenderConfig)
    seed: int = 0

    def __post_init__(self) -> None:
        self._markers = {m.car_id: m for m in self.markers}
        if len(self._markers) != len(self.markers):
            raise ValueError("car markers must have unique car_id")
        ss = np.random.SeedSequence(self.seed)
        bank_ss, frame_ss = ss.spawn(2)
        self._rng = np.random.default_rng(frame_ss)
        self._bank_rng = np.random.default_rng(bank_ss)
        self._bank: _NoiseBank | None = None
        self._background = self._render_background()
        self._background.flags.writeable = False
        self.frames_rendered = 0
        self.frames_dropped = 0

    # --- static scene ---------------------------------------------------------------------------
    @property
    def background(self) -> np.ndarray:
        """Cached lit static background (H, W, 3) uint8, no noise, no cars (read-only)."""
        return self._background

    def _gain_field(self, x0: int, y0: int, w: int, h: int) -> np.ndarray:
        c = self.config
        u = (np.arange(x0, x0 + w, dtype=np.float32) / self.camera.width_px - 0.5) * c.gradient_x
        v = (np.arange(y0, y0 + h, dtype=np.float32) / self.camera.height_px - 0.5) * c.gradient_y
        return c.gain * (1.0 + v[:, None] + u[None, :])

    def _render_background(self) -> np.ndarray:
        cam, c = self.camera, self.config
        img = np.empty((cam.height_px, cam.width_px, 3), np.uint8)
        img[:] = c.background_bgr
        px_per_m = cam.px_per_m_at(0.0, 0.0)
        if self.track is not None:
            left = _fixed(cam.world_to_pixel(self.track.left_m))
            right = _fixed(cam.world_to_pixel(self.track.right_m))
            if self.track.closed:  # even-odd fill of both loops = the ring between them
                cv2.fillPoly(img, [left, right], c.track_bgr, cv2.LINE_AA, _SHIFT)
            else:
                cv2.fillPoly(img, [np.concatenate([left, right[::-1]])], c.track_bgr, cv2.LINE_AA, _SHIFT)
            thick = max(1, int(round(c.boundary_width_m * px_per_m)))
            for line in (left, right):
                cv2.polylines(img, [line], self.track.closed, c.boundary_bgr, thick, cv2.LINE_AA, _SHIFT)
        for ob in self.obstacles:
            poly = _fixed(cam.world_to_pixel(_circle_world(ob.x_m, ob.y_m, ob.radius_m, 64)))
            cv2.fillPoly(img, [poly], c.obstacle_bgr, cv2.LINE_AA, _SHIFT)
        if c.gain != 1.0 or c.gradient_x or c.gradient_y or c.offset_dn:
            g = self._gain_field(0, 0, cam.width_px, cam.height_px)
            lit = img.astype(np.float32) * g[:, :, None] + c.offset_dn
            img = np.clip(lit + 0.5, 0, 255).astype(np.uint8)
        return img

    def _noise_bank(self) -> _NoiseBank:
        if self._bank is None:
            shape = (self.camera.height_px + _NOISE_PAD_PX, self.camera.width_px + _NOISE_PAD_PX, 3)
            n = np.rint(self._bank_rng.standard_normal(shape, dtype=np.float32) * self.config.noise_sigma_dn)
            np.clip(n, -255, 255, out=n)
            self._bank = _NoiseBank(np.maximum(n, 0).astype(np.uint8), np.maximum(-n, 0).astype(np.uint8))
        return self._bank

    # --- per frame ------------------------------------------------------------------------------
    def render(self, cars: Sequence[CarTruth]) -> np.ndarray | None:
        """One frame (H, W, 3) uint8 BGR, or None when the frame is dropped."""
        c = self.config
        self.frames_rendered += 1
        if c.drop_probability > 0 and self._rng.random() < c.drop_probability:
            self.frames_dropped += 1
            return None
        frame = self._background.copy()
        for car in cars:
            self._draw_car(frame, car)
        if c.noise_sigma_dn > 0:
            self._add_noise(frame)
        return frame

    def render_clean(self, cars: Sequence[CarTruth]) -> np.ndarray:
        """Frame without noise and never dropped (does not consume random numbers)."""
        frame = self._background.copy()
        for car in cars:
            self._draw_car(frame, car)
        return frame

    def _add_noise(self, frame: np.ndarray) -> None:
        c, cam = self.config, self.camera
        if c.fresh_noise:
            n = self._rng.normal(0.0, c.noise_sigma_dn, frame.shape).astype(np.float32)
            frame[:] = np.clip(frame.astype(np.float32) + np.rint(n), 0, 255).astype(np.uint8)
            return
        bank = self._noise_bank()
        oy, ox = (int(v) for v in self._rng.integers(0, _NOISE_PAD_PX + 1, size=2))
        sl = (slice(oy, oy + cam.height_px), slice(ox, ox + cam.width_px))
        # n > 0 and n < 0 never coincide in one element, so add-then-subtract (both saturating) = clip(I + n)
        cv2.add(frame, bank.pos[sl], dst=frame)
        cv2.subtract(frame, bank.neg[sl], dst=frame)

    def _draw_car(self, frame: np.ndarray, car: CarTruth) -> None:
        try:
            m = self._markers[car.car_id]
        except KeyError:
            raise ValueError(f"no CarMarker for car_id {car.car_id}") from None
        cam, c = self.camera, self.config
        ct, st = math.cos(car.theta_rad), math.sin(car.theta_rad)
        hl, hw = m.length_m / 2, m.width_m / 2
        body_w = np.array(
            [
                [car.x_m + ct * dx - st * dy, car.y_m + st * dx + ct * dy]
                for dx, dy in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))
            ]
        )
        r = m.patch_diameter_m / 2
        patches = [(m.front_offset, m.front_bgr)]
        if m.rear_bgr is not None:
            patches.append((m.rear_offset_m, m.rear_bgr))
        body_px = cam.world_to_pixel(body_w)
        # motion over the exposure, in pixels (handles the y flip and perspective)
        d = car.speed_mps * c.exposure_s
        p0 = cam.world_to_pixel_xy(car.x_m - ct * d / 2, car.y_m - st * d / 2)
        p1 = cam.world_to_pixel_xy(car.x_m + ct * d / 2, car.y_m + st * d / 2)
        blur_dx, blur_dy = p1[0] - p0[0], p1[1] - p0[1]
        margin = abs(blur_dx) / 2 + abs(blur_dy) / 2 + 3
        x0 = max(int(math.floor(body_px[:, 0].min() - margin)), 0)
        y0 = max(int(math.floor(body_px[:, 1].min() - margin)), 0)
        x1 = min(int(math.ceil(body_px[:, 0].max() + margin)) + 1, cam.width_px)
        y1 = min(int(math.ceil(body_px[:, 1].max() + margin)) + 1, cam.height_px)
        if x1 <= x0 or y1 <= y0:
            return  # car entirely outside the image
        h, w = y1 - y0, x1 - x0
        off = np.array([x0, y0], np.float64)
        colour = np.zeros((h, w, 3), np.uint8)
        alpha = np.zeros((h, w), np.uint8)
        body = _fixed(body_px - off)
        cv2.fillPoly(colour, [body], c.body_bgr, cv2.LINE_AA, _SHIFT)
        cv2.fillPoly(alpha, [body], 255, cv2.LINE_AA, _SHIFT)
        for offset, bgr in patches:
            circ = _circle_world(car.x_m + ct * offset, car.y_m + st * offset, r)
            cv2.fillPoly(colour, [_fixed(cam.world_to_pixel(circ) - off)], bgr, cv2.LINE_AA, _SHIFT)
        col: np.ndarray = colour.astype(np.float32)
        a: np.ndarray = alpha.astype(np.float32) * (1.0 / 255.0)
        if math.hypot(blur_dx, blur_dy) >= 0.5:
            k = _line_kernel(blur_dx, blur_dy)
            col = cv2.filter2D(col, -1, k, borderType=cv2.BORDER_CONSTANT)
            a = cv2.filter2D(a, -1, k, borderType=cv2.BORDER_CONSTANT)
        g = self._gain_field(x0, y0, w, h)
        region = frame[y0:y1, x0:x1].astype(np.float32)
        # bg_lit (1 - a) + C G + offset a  ==  (R_bg (1 - a) + C) G + offset
        out = region * (1.0 - a)[:, :, None] + col * g[:, :, None] + (c.offset_dn * a)[:, :, None]
        frame[y0:y1, x0:x1] = np.clip(out + 0.5, 0, 255).astype(np.uint8)
