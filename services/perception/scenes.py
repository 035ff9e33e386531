"""Synthetic lab scene shared by tests, the benchmark and a future ``--source sim``.

Lab scale: the camera sees 3.6 m x (3.6 * H/W) m (2.025 m at 16:9) of the floor, world origin at the
image centre; the stadium track is 3.35 m x 1.75 m; 1:43 cars are 0.10 m x 0.045 m with 0.025 m patches.
Up to 4 cars, each with a front and (optionally) a rear patch; the 8 hues are 22-23 OpenCV hue units
(45 deg) apart so that per-car thresholds do not overlap.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from .camera import CameraModel
from .detect import CarCalibration, HsvRange
from .render import (
    CarMarker,
    CarTruth,
    Obstacle,
    RenderConfig,
    SyntheticCamera,
    TrackGeometry,
    stadium_point,
    stadium_track,
)

__all__ = [
    "CAR_HUES",
    "LAB_VIEW_WIDTH_M",
    "LabScene",
    "calibration_for",
    "lab_camera",
    "lab_scene",
    "lab_truth",
]

LAB_VIEW_WIDTH_M = 3.6
# (front hue, rear hue) per car, OpenCV hue units 0..179
CAR_HUES: tuple[tuple[int, int], ...] = ((0, 112), (45, 157), (90, 22), (135, 67))
TRACK_LENGTH_M = 2 * 1.6 + 2 * math.pi * 0.7


@dataclass(frozen=True)
class LabScene:
    camera: CameraModel
    track: TrackGeometry
    markers: tuple[CarMarker, ...]
    calibrations: tuple[CarCalibration, ...]  # thresholds from the known colours (see calibration_for)


def calibration_for(marker: CarMarker, hue_tol: int = 8) -> CarCalibration:
    """Thresholds from a marker's known colours: hue +- hue_tol, S >= 80, V >= 60 (no image needed)."""

    def rng(bgr: tuple[int, int, int]) -> HsvRange:
        h = int(cv2.cvtColor(np.array([[bgr]], np.uint8), cv2.COLOR_BGR2HSV)[0, 0, 0])
        return HsvRange(((h - hue_tol) % 180, 80, 60), ((h + hue_tol) % 180, 255, 255))

    rear = None if marker.rear_bgr is None else rng(marker.rear_bgr)
    return CarCalibration(
        marker.car_id,
        rng(marker.front_bgr),
        rear,
        marker.patch_diameter_m,
        marker.front_offset_m,
        marker.rear_offset_m,
    )


def lab_scene(
    width_px: int = 1920, height_px: int = 1080, n_cars: int = 1, two_patches: bool = True
) -> LabScene:
    """Camera, track and car markers of the synthetic lab (car ids 1..n_cars)."""
    if not 1 <= n_cars <= len(CAR_HUES):
        raise ValueError(f"n_cars must be 1..{len(CAR_HUES)}, got {n_cars}")
    cam = CameraModel.from_scale(width_px, height_px, LAB_VIEW_WIDTH_M / width_px)
    track, _ = stadium_track()
    markers = tuple(
        CarMarker.from_hue(i + 1, f, rear_hue=r if two_patches else None)
        for i, (f, r) in enumerate(CAR_HUES[:n_cars])
    )
    return LabScene(cam, track, markers, tuple(calibration_for(m) for m in markers))


def lab_camera(
    scene: LabScene,
    config: RenderConfig | None = None,
    seed: int = 0,
    obstacles: Sequence[Obstacle] = (Obstacle(0.4, 0.0, 0.05), Obstacle(-0.6, 0.1, 0.04)),
) -> SyntheticCamera:
    return SyntheticCamera(
        scene.camera, scene.track, tuple(obstacles), scene.markers, config or RenderConfig(), seed
    )


def lab_truth(t_s: float, n_cars: int = 1, speed_mps: float = 1.2, start: float = 0.05) -> list[CarTruth]:
    """Cars driving CCW along the stadium centreline at speed_mps, evenly spaced (car ids 1..n_cars)."""
    out = []
    for i in range(n_cars):
        s = start + i / n_cars + speed_mps * t_s / TRACK_LENGTH_M
        x, y, th = stadium_point(s)
        out.append(CarTruth(i + 1, x, y, th, speed_mps))
    return out
