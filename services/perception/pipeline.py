"""Frame -> car states: detector + per-car estimators + counters. No I/O, clock injected (t_s argument).

The service (Zenoh wiring) calls ``PerceptionPipeline.process(frame, t_s)`` once per camera frame
(``frame=None`` for a dropped frame or a disconnected camera) and publishes the valid estimates.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .camera import CameraModel
from .detect import CarCalibration, Detection, Detector, DetectorConfig, Prior
from .estimate import (
    CarEstimate,
    EstimatorParams,
    EstimatorState,
    Measurement,
    estimate_at,
    predict,
    update,
)

__all__ = ["FrameResult", "PerceptionPipeline", "PerceptionStats"]


@dataclass
class PerceptionStats:
    """Counters since construction. Car-frames count one car in one frame."""

    frames: int = 0
    no_frame: int = 0  # None: dropped frame / camera disconnected
    bad_frames: int = 0  # wrong type, dtype, shape or size
    stale_timestamps: int = 0  # frames whose t_s was not newer than the previous frame's
    detections: int = 0  # car-frames with a detection
    full_frame_searches: int = 0  # car-frames that needed the full-frame search
    misses: dict[str, int] = field(default_factory=dict)  # reason -> car-frames without a detection


@dataclass(frozen=True)
class FrameResult:
    t_s: float
    estimates: tuple[CarEstimate, ...]
    detections: tuple[Detection, ...]
    frame_error: str | None  # why the frame was unusable, None if it was processed


class PerceptionPipeline:
    """Stateful shell around the pure detector and estimator functions (one instance per camera)."""

    def __init__(
        self,
        calibrations: Sequence[CarCalibration],
        camera: CameraModel,
        detector_cfg: DetectorConfig | None = None,
        params: EstimatorParams | None = None,
        force_full_frame: bool = False,
    ) -> None:
        self.detector = Detector(calibrations, camera, detector_cfg or DetectorConfig())
        self.params = params or EstimatorParams()
        self.force_full_frame = force_full_frame  # benchmark / debugging: never use the ROI prior
        self.states: dict[int, EstimatorState] = {c.car_id: EstimatorState() for c in calibrations}
        self.stats = PerceptionStats()
        self._last_t_s = -math.inf

    def priors(self, t_s: float) -> dict[int, Prior | None]:
        """Predicted positions at t_s for cars tracked within max_coast_s; None for lost cars."""
        out: dict[int, Prior | None] = {}
        base = self.detector.cfg.roi_half_size_m
        for cid, st in self.states.items():
            age = t_s - st.t_s if st.n_updates else math.inf
            if self.force_full_frame or not (0 <= age <= self.params.max_coast_s):
                out[cid] = None
                continue
            x, y, th = predict(st, t_s)
            speed = math.hypot(st.vx_mps, st.vy_mps)
            out[cid] = Prior(x, y, th if st.heading_valid else None, base + 0.5 * speed * age)
        return out

    def process(self, frame: np.ndarray | None, t_s: float) -> FrameResult:
        """Detect and estimate all cars in one frame captured at t_s (s, monotonic clock)."""
        s = self.stats
        s.frames += 1
        if not t_s > self._last_t_s:
            s.stale_timestamps += 1
            ests = tuple(estimate_at(st, cid, t_s, self.params) for cid, st in self.states.items())
            return FrameResult(t_s, ests, (), f"timestamp {t_s} not after previous {self._last_t_s}")
        self._last_t_s = t_s
        dets = self.detector.detect(frame, self.priors(t_s))
        frame_error: str | None = None
        if dets and dets[0].reason in ("no_frame", "bad_frame"):
            frame_error = dets[0].detail
            if dets[0].reason == "no_frame":
                s.no_frame += 1
            else:
                s.bad_frames += 1
        estimates = []
        for d in dets:
            s.full_frame_searches += d.full_frame
            st = self.states[d.car_id]
            if d.ok:
                s.detections += 1
                st = update(st, Measurement(t_s, d.x_m, d.y_m, d.heading_rad), self.params)
                self.states[d.car_id] = st
            else:
                s.misses[d.reason] = s.misses.get(d.reason, 0) + 1
            estimates.append(estimate_at(st, d.car_id, t_s, self.params))
        return FrameResult(t_s, tuple(estimates), tuple(dets), frame_error)
