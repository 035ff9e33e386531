"""Overhead camera model: planar homography world (m) <-> pixel, optional lens distortion.

World frame: metres, x right, y up (the track plane z = 0). Image frame: pixels, u right, v *down*,
pixel centres at integer coordinates (OpenCV convention). The y flip lives inside the homography,
so a pure scale model is ``u = u0 + x / s``, ``v = v0 - y / s`` (the thesis' single calibration factor s).

With a camera matrix K and distortion coefficients (k1, k2, p1, p2[, k3]) the homography maps world
points to *ideal* (undistorted) pixels; ``world_to_pixel`` then applies the OpenCV distortion model
and ``pixel_to_world`` undoes it with ``cv2.undistortPoints``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import msgspec
import numpy as np

__all__ = [
    "CameraModel",
    "CameraSpec",
    "fit_homography",
    "fit_scale_factor",
]


PointsLike = np.ndarray | Sequence[Sequence[float]] | Sequence[float]


def _as_points(points: PointsLike, name: str) -> np.ndarray:
    """Return points as a float64 (N, 2) array; a single (2,) point becomes (1, 2)."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == 2:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name}: expected shape (N, 2), got {arr.shape}")
    return arr


def _apply_h(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 3x3 homography to (N, 2) points: p' ~ H [p; 1]."""
    q = pts @ h[:, :2].T + h[:, 2]
    return q[:, :2] / q[:, 2:3]


def _normaliser(pts: np.ndarray) -> np.ndarray:
    """Hartley normalisation: similarity moving the centroid to 0 and the mean distance to sqrt(2)."""
    c = pts.mean(axis=0)
    d = float(np.mean(np.linalg.norm(pts - c, axis=1)))
    s = math.sqrt(2.0) / d if d > 0 else 1.0
    return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])


def fit_homography(world_xy: PointsLike, pixel_uv: PointsLike) -> np.ndarray:
    """Fit H (3x3, H[2,2] = 1) with ``[u v 1]^T ~ H [x y 1]^T`` by normalised DLT from >= 4 point pairs.

    Exact data is reproduced to machine precision. Raises ValueError for fewer than 4 pairs, mismatched
    lengths, non-finite values or a degenerate configuration (e.g. 3 collinear points of 4).
    """
    w = _as_points(world_xy, "world points")
    p = _as_points(pixel_uv, "pixel points")
    if w.shape[0] != p.shape[0]:
        raise ValueError(f"homography fit: {w.shape[0]} world points but {p.shape[0]} pixel points")
    if w.shape[0] < 4:
        raise ValueError(f"homography fit needs at least 4 point pairs, got {w.shape[0]}")
    if not (np.all(np.isfinite(w)) and np.all(np.isfinite(p))):
        raise ValueError("homography fit: point coordinates must be finite")
    tw, tp = _normaliser(w), _normaliser(p)
    wn, pn = _apply_h(tw, w), _apply_h(tp, p)
    n = w.shape[0]
    a = np.zeros((2 * n, 9))
    x, y, u, v = wn[:, 0], wn[:, 1], pn[:, 0], pn[:, 1]
    a[0::2, 0], a[0::2, 1], a[0::2, 2] = -x, -y, -1.0
    a[0::2, 6], a[0::2, 7], a[0::2, 8] = u * x, u * y, u
    a[1::2, 3], a[1::2, 4], a[1::2, 5] = -x, -y, -1.0
    a[1::2, 6], a[1::2, 7], a[1::2, 8] = v * x, v * y, v
    _, sv, vt = np.linalg.svd(a)
    # A has a 1-D null space for a proper configuration: the 8th singular value must be clearly > 0.
    if sv[7] < 1e-9 * sv[0]:
        raise ValueError("homography fit: point configuration is degenerate (collinear or repeated points)")
    hn = vt[-1].reshape(3, 3)
    h = np.linalg.inv(tp) @ hn @ tw
    if abs(h[2, 2]) < 1e-15:
        raise ValueError("homography fit: world origin maps to infinity; choose another world origin")
    return h / h[2, 2]


def fit_scale_factor(world_xy: PointsLike, pixel_uv: PointsLike) -> tuple[float, float, float]:
    """Least-squares fit of the thesis' scale model ``u = u0 + x/s, v = v0 - y/s`` from >= 2 pairs.

    Returns (metres_per_px s, u0, v0).
    """
    w = _as_points(world_xy, "world points")
    p = _as_points(pixel_uv, "pixel points")
    if w.shape[0] != p.shape[0] or w.shape[0] < 2:
        raise ValueError("scale fit needs >= 2 matching world/pixel point pairs")
    n = w.shape[0]
    # unknowns [k = 1/s, u0, v0]; rows: u_i = u0 + k x_i ; v_i = v0 - k y_i
    a = np.zeros((2 * n, 3))
    a[0::2, 0], a[0::2, 1] = w[:, 0], 1.0
    a[1::2, 0], a[1::2, 2] = -w[:, 1], 1.0
    b = np.empty(2 * n)
    b[0::2], b[1::2] = p[:, 0], p[:, 1]
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    k = float(sol[0])
    if not k > 0:
        raise ValueError("scale fit: points do not determine a positive scale (all world points equal?)")
    return 1.0 / k, float(sol[1]), float(sol[2])


class CameraSpec(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """JSON form of a CameraModel (rows of the 3x3 matrices as lists)."""

    width_px: int
    height_px: int
    world_to_px: tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
    camera_matrix: (
        tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]] | None
    ) = None
    dist_coeffs: tuple[float, ...] | None = None


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64, copy=True)
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class CameraModel:
    """Planar camera: ``world_to_px`` is H (3x3) with ``[u v 1]^T ~ H [x y 1]^T`` (ideal pixels).

    width_px, height_px: image size. camera_matrix K (3x3) and dist_coeffs (4, 5, 8, ... OpenCV
    coefficients) are optional; when given, raw pixels are distorted by the lens.
    """

    width_px: int
    height_px: int
    world_to_px: np.ndarray
    camera_matrix: np.ndarray | None = None
    dist_coeffs: np.ndarray | None = None
    px_to_world: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if int(self.width_px) <= 0 or int(self.height_px) <= 0:
            raise ValueError(f"camera size must be positive, got {self.width_px}x{self.height_px}")
        h = np.asarray(self.world_to_px, dtype=np.float64)
        if h.shape != (3, 3) or not np.all(np.isfinite(h)):
            raise ValueError(f"world_to_px must be a finite 3x3 matrix, got shape {h.shape}")
        if abs(np.linalg.det(h)) < 1e-300 or np.linalg.cond(h) > 1e15:
            raise ValueError("world_to_px homography is singular")
        object.__setattr__(self, "world_to_px", _readonly(h / h[2, 2]))
        object.__setattr__(self, "px_to_world", _readonly(np.linalg.inv(self.world_to_px)))
        if (self.camera_matrix is None) != (self.dist_coeffs is None):
            raise ValueError("camera_matrix and dist_coeffs must be given together")
        if self.camera_matrix is not None:
            k = np.asarray(self.camera_matrix, dtype=np.float64)
            if k.shape != (3, 3):
                raise ValueError(f"camera_matrix must be 3x3, got {k.shape}")
            d = np.asarray(self.dist_coeffs, dtype=np.float64).ravel()
            if d.size not in (4, 5, 8, 12, 14):
                raise ValueError(f"dist_coeffs must have 4, 5, 8, 12 or 14 entries, got {d.size}")
            object.__setattr__(self, "camera_matrix", _readonly(k))
            object.__setattr__(self, "dist_coeffs", _readonly(d))

    # --- construction ---------------------------------------------------------------------------
    @classmethod
    def from_scale(
        cls,
        width_px: int,
        height_px: int,
        metres_per_px: float,
        origin_px: tuple[float, float] | None = None,
    ) -> CameraModel:
        """Thesis model: one scale factor. origin_px is the pixel of world (0, 0) (default: image centre)."""
        if not metres_per_px > 0:
            raise ValueError(f"metres_per_px must be > 0, got {metres_per_px}")
        if origin_px is None:
            origin_px = ((width_px - 1) / 2.0, (height_px - 1) / 2.0)
        k = 1.0 / metres_per_px
        h = np.array([[k, 0.0, origin_px[0]], [0.0, -k, origin_px[1]], [0.0, 0.0, 1.0]])
        return cls(width_px, height_px, h)

    @classmethod
    def from_point_pairs(
        cls,
        width_px: int,
        height_px: int,
        pixel_uv: PointsLike,
        world_xy: PointsLike,
        camera_matrix: np.ndarray | None = None,
        dist_coeffs: np.ndarray | None = None,
    ) -> CameraModel:
        """Fit the homography from >= 4 (raw pixel, world) pairs; raw pixels are undistorted first."""
        base = cls(width_px, height_px, np.eye(3), camera_matrix, dist_coeffs)
        ideal = base.undistort_pixels(pixel_uv)
        return cls(width_px, height_px, fit_homography(world_xy, ideal), camera_matrix, dist_coeffs)

    def to_spec(self) -> CameraSpec:
        h = tuple(tuple(float(v) for v in row) for row in self.world_to_px)
        k = (
            None
            if self.camera_matrix is None
            else tuple(tuple(float(v) for v in r) for r in self.camera_matrix)
        )
        d = None if self.dist_coeffs is None else tuple(float(v) for v in self.dist_coeffs)
        return CameraSpec(int(self.width_px), int(self.height_px), h, k, d)  # type: ignore[arg-type]

    @classmethod
    def from_spec(cls, spec: CameraSpec) -> CameraModel:
        k = None if spec.camera_matrix is None else np.array(spec.camera_matrix)
        d = None if spec.dist_coeffs is None else np.array(spec.dist_coeffs)
        return cls(spec.width_px, spec.height_px, np.array(spec.world_to_px), k, d)

    # --- mapping --------------------------------------------------------------------------------
    @property
    def has_distortion(self) -> bool:
        return self.camera_matrix is not None

    def undistort_pixels(self, uv: PointsLike) -> np.ndarray:
        """Raw (distorted) pixels (N,2) -> ideal pixels (N,2); identity without a lens model."""
        pts = _as_points(uv, "pixels")
        if self.camera_matrix is None:
            return pts.copy()
        out = cv2.undistortPoints(
            pts.reshape(-1, 1, 2),
            self.camera_matrix,
            self.dist_coeffs,
            P=self.camera_matrix,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12),
        )
        return out.reshape(-1, 2).astype(np.float64)

    def distort_pixels(self, uv_ideal: PointsLike) -> np.ndarray:
        """Ideal pixels (N,2) -> raw pixels with the OpenCV radial/tangential model (k1,k2,p1,p2,k3)."""
        pts = _as_points(uv_ideal, "pixels")
        if self.camera_matrix is None:
            return pts.copy()
        k, d = self.camera_matrix, self.dist_coeffs
        assert d is not None
        obj = np.zeros((pts.shape[0], 3))
        obj[:, 0] = (pts[:, 0] - k[0, 2]) / k[0, 0]
        obj[:, 1] = (pts[:, 1] - k[1, 2]) / k[1, 1]
        obj[:, 2] = 1.0
        img, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), k, d)
        return img.reshape(-1, 2).astype(np.float64)

    def world_to_pixel(self, xy: PointsLike) -> np.ndarray:
        """World points (N,2) in m -> raw pixel coordinates (N,2)."""
        ideal = _apply_h(self.world_to_px, _as_points(xy, "world points"))
        return self.distort_pixels(ideal) if self.camera_matrix is not None else ideal

    def pixel_to_world(self, uv: PointsLike) -> np.ndarray:
        """Raw pixel coordinates (N,2) -> world points (N,2) in m on the track plane."""
        pts = _as_points(uv, "pixels")
        if self.camera_matrix is not None:
            pts = self.undistort_pixels(pts)
        return _apply_h(self.px_to_world, pts)

    def pixel_to_world_xy(self, u: float, v: float) -> tuple[float, float]:
        """Scalar fast path of pixel_to_world (used per blob in the detection hot loop)."""
        if self.camera_matrix is not None:
            x, y = self.pixel_to_world((u, v))[0]
            return float(x), float(y)
        g = self.px_to_world
        w = g[2, 0] * u + g[2, 1] * v + g[2, 2]
        return (
            float((g[0, 0] * u + g[0, 1] * v + g[0, 2]) / w),
            float((g[1, 0] * u + g[1, 1] * v + g[1, 2]) / w),
        )

    def world_to_pixel_xy(self, x: float, y: float) -> tuple[float, float]:
        """Scalar fast path of world_to_pixel."""
        if self.camera_matrix is not None:
            u, v = self.world_to_pixel((x, y))[0]
            return float(u), float(v)
        h = self.world_to_px
        w = h[2, 0] * x + h[2, 1] * y + h[2, 2]
        return (
            float((h[0, 0] * x + h[0, 1] * y + h[0, 2]) / w),
            float((h[1, 0] * x + h[1, 1] * y + h[1, 2]) / w),
        )

    def px_per_m_at(self, x: float, y: float) -> float:
        """Local linear scale sqrt|det J| (px per m) of the homography at world point (x, y).

        J = d(u, v)/d(x, y); for u = h0/h2, v = h1/h2: du/dx = (H00 h2 - H20 h0) / h2^2, etc.
        Lens distortion is ignored (it changes the scale by well under 10 % for usable lenses).
        """
        h = self.world_to_px
        h0 = h[0, 0] * x + h[0, 1] * y + h[0, 2]
        h1 = h[1, 0] * x + h[1, 1] * y + h[1, 2]
        h2 = h[2, 0] * x + h[2, 1] * y + h[2, 2]
        j00 = (h[0, 0] * h2 - h[2, 0] * h0) / (h2 * h2)
        j01 = (h[0, 1] * h2 - h[2, 1] * h0) / (h2 * h2)
        j10 = (h[1, 0] * h2 - h[2, 0] * h1) / (h2 * h2)
        j11 = (h[1, 1] * h2 - h[2, 1] * h1) / (h2 * h2)
        return math.sqrt(abs(j00 * j11 - j01 * j10))

    def px_per_m_at_pixel(self, u: float, v: float) -> float:
        x, y = self.pixel_to_world_xy(u, v)
        return self.px_per_m_at(x, y)
