"""Overhead-camera perception (issue 4): synthetic camera, colour-marker detection, state estimation.

Pure core, no bus imports. The service (``service.py``, the only module that talks to the bus) calls
``PerceptionPipeline(cars, camera).process(frame, t_s)`` per frame and publishes the cars detected in it;
``python -m services.perception`` is the CLI (``calibrate``, and ``run`` for the service).
"""

from .calibrate import CalibrationError, CalibrationFile, derive_hsv_range, load_calibration, save_calibration
from .camera import CameraModel, CameraSpec, fit_homography, fit_scale_factor
from .detect import CarCalibration, Detection, Detector, DetectorConfig, HsvRange, Prior, validate_frame
from .estimate import CarEstimate, EstimatorParams, EstimatorState, Measurement, estimate_at, predict, update
from .pipeline import FrameResult, PerceptionPipeline, PerceptionStats
from .render import (
    CarMarker,
    CarTruth,
    Obstacle,
    RenderConfig,
    SyntheticCamera,
    TrackGeometry,
    hue_to_bgr,
    stadium_point,
    stadium_track,
)

__all__ = [
    "CalibrationError",
    "CalibrationFile",
    "CameraModel",
    "CameraSpec",
    "CarCalibration",
    "CarEstimate",
    "CarMarker",
    "CarTruth",
    "Detection",
    "Detector",
    "DetectorConfig",
    "EstimatorParams",
    "EstimatorState",
    "FrameResult",
    "HsvRange",
    "Measurement",
    "Obstacle",
    "PerceptionPipeline",
    "PerceptionStats",
    "Prior",
    "RenderConfig",
    "SyntheticCamera",
    "TrackGeometry",
    "derive_hsv_range",
    "estimate_at",
    "fit_homography",
    "fit_scale_factor",
    "hue_to_bgr",
    "load_calibration",
    "predict",
    "save_calibration",
    "stadium_point",
    "stadium_track",
    "update",
    "validate_frame",
]
