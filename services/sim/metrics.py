"""Per-car run metrics shared by the in-process and the real-time simulator (pure; no I/O).

Collision means the car's body (a circle of ``body_radius_m`` about its reference point) touching an
obstacle, a track boundary or another car's body. Progress is the unwrapped arc length travelled along
the centreline; a car is *trapped* when it gains less than ``trapped_progress_m`` over
``trapped_window_s`` before finishing its laps.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numba import njit

from common import kernel_cache
from common.geometry import Circle, Track
from common.latency import StreamingQuantiles
from common.track import _PAD
from services.controller.kernels import project_walk

kernel_cache.configure()  # before the decorators: this version's cache directory (common.kernel_cache)


def thesis_score(
    progress: float, completed: bool, delta_v_abs: float, m_safety: float, mean_abs_cte: float, collided: bool
) -> float:
    """S = 70 r_prog + 100 I_completed - 3 dv_abs - 100 max(0, -m_safety)^2 - 200 |e_cte| - 80 I_collided
    (thesis sec. 5.2)."""
    return (
        70.0 * progress
        + 100.0 * float(completed)
        - 3.0 * delta_v_abs
        - 100.0 * max(0.0, -m_safety) ** 2
        - 200.0 * mean_abs_cte
        - 80.0 * float(collided)
    )


@njit(cache=True)
def _clearances(ax: np.ndarray, ay: np.ndarray, abx: np.ndarray, aby: np.ndarray, inv: np.ndarray, lo: int,
                hi: int, inside: bool, obs: np.ndarray, body: float, x: float,
                y: float) -> tuple[float, float, int]:  # fmt: skip
    """(signed distance to the nearer lane edge, smallest obstacle clearance, its obstacle) of the point (x, y):
    common.track.Track.boundary_clearance over both boundaries' (2, N) padded segments lo..hi-1 (sign from
    ``inside``), and min_j |(x, y) - o_j| - r_j - body over obs (n, 3) = (x, y, r) (inf, -1 for none)."""
    best = np.inf
    for r in range(2):
        for j in range(lo, hi):
            t = ((x - ax[r, j]) * abx[r, j] + (y - ay[r, j]) * aby[r, j]) * inv[r, j]
            t = max(t, 0.0)
            t = min(t, 1.0)
            dx = ax[r, j] + t * abx[r, j] - x
            dy = ay[r, j] + t * aby[r, j] - y
            d2 = dx * dx + dy * dy
            if d2 < best:
                best = d2
    d = math.sqrt(best)
    d_obs = np.inf
    j_obs = -1
    for j in range(obs.shape[0]):
        dj = math.hypot(obs[j, 0] - x, obs[j, 1] - y) - obs[j, 2] - body
        if dj < d_obs:
            d_obs, j_obs = dj, j
    return (d if inside else -d), d_obs, j_obs


@njit(cache=True)
def _observe_geometry(segs: np.ndarray, length: float, x: float, y: float, hint: int, bounds: np.ndarray,
                      stride: int, nb: int, w: int, halves: np.ndarray, obs: np.ndarray,
                      body: float) -> tuple[int, float, float, float, float, int]:  # fmt: skip
    """One observation's geometry in one call: the centreline projection walked from ``hint`` (project_walk
    over segs (6, n) = ax, ay, abx, aby, 1/|ab|^2, s) and, when the walk found it, _clearances over the
    boundary window about it (bounds (5, 2, N); halves (2, n) = half widths left, right). Returns (segment,
    s, lateral, boundary clearance, obstacle clearance, obstacle), segment -1 when the walk gave up (then
    only s and lateral are unset and the caller projects itself)."""
    i, s_m, lat = project_walk(segs[0], segs[1], segs[2], segs[3], segs[4], segs[5], length, x, y, hint, 40)
    if i < 0:
        return -1, 0.0, 0.0, 0.0, 0.0, -1
    clear, d_obs, j = _window_clearances(i, lat, bounds, stride, nb, w, halves, obs, body, x, y)
    return i, s_m, lat, clear, d_obs, j


@njit(cache=True)
def _window_clearances(i: int, lat: float, bounds: np.ndarray, stride: int, nb: int, w: int, halves: np.ndarray,
                       obs: np.ndarray, body: float, x: float, y: float) -> tuple[float, float, int]:  # fmt: skip
    """_clearances over the boundary window of centreline segment ``i`` (see CarMetrics.observe)."""
    ib = (i // stride) % nb + _PAD
    inside = -halves[1, i] <= lat <= halves[0, i]
    return _clearances(bounds[0], bounds[1], bounds[2], bounds[3], bounds[4], ib - w, ib + w + 1, inside, obs,
                       body, x, y)  # fmt: skip


@dataclass(frozen=True)
class MetricParams:
    body_radius_m: float
    goal_m: float  # laps * track length
    trapped_window_s: float
    trapped_progress_m: float
    path_offset_m: float = 0.0


@dataclass
class CarMetrics:
    """Running metrics of one car; feed it true states with :meth:`observe` and commands with
    :meth:`command`, read :meth:`summary`."""

    car_id: str
    track: Track
    obstacles: list[Circle]
    p: MetricParams
    hint: int | None = None
    s_prev: float | None = None
    progress_m: float = 0.0
    collided: bool = False
    collided_with: str = ""
    completed: bool = False
    lap_time_s: float | None = None
    trapped: bool = False
    min_clear_obs: float = math.inf
    min_clear_bnd: float = math.inf
    min_clear_car: float = math.inf
    sum_abs_cte: float = 0.0
    sum_speed: float = 0.0
    n_samples: int = 0
    delta_v_abs: float = 0.0
    v_cmd_prev: float | None = None
    infeasible_steps: int = 0
    qp_times_us: StreamingQuantiles = field(default_factory=StreamingQuantiles)  # bounded: an HDR histogram
    _hist: deque[tuple[float, float]] = field(default_factory=deque)

    def __post_init__(self) -> None:
        self._obs = np.array([[o.x_m, o.y_m, o.radius_m] for o in self.obstacles], dtype=float).reshape(-1, 3)
        tr = self.track
        c = tr._centre  # type: ignore[attr-defined]
        sl = slice(_PAD, _PAD + tr.n)
        self._segs = np.ascontiguousarray(np.stack([a[sl] for a in (c.ax, c.ay, c.abx, c.aby, c.inv_l2)] + [tr.s]))
        b = tr._bounds  # type: ignore[attr-defined]
        self._bounds = np.ascontiguousarray(np.stack((b.ax, b.ay, b.abx, b.aby, b.inv_l2)))
        # The window of boundary segments Track.boundary_clearance searches, half-width in segments.
        k = tr.boundary_stride
        self._stride, self._nb = k, tr.n // k
        self._w = min(int(math.ceil(tr._clear_window_m / (tr.ds_m * k))) + 1, _PAD)  # type: ignore[attr-defined]
        self._halves = np.ascontiguousarray(np.stack((tr.half_left_m, tr.half_right_m)))
        self._length, self._body = tr.length_m, self.p.body_radius_m
        # What observe passes to the compiled geometry after the point, and reads of the parameters, in one place.
        self._geo = (self._bounds, self._stride, self._nb, self._w, self._halves, self._obs, self._body)
        p = self.p
        self._offset, self._goal = p.path_offset_m, p.goal_m
        self._window, self._min_gain = p.trapped_window_s, p.trapped_progress_m

    @property
    def done(self) -> bool:
        """Nothing more to learn from this car: crashed, finished its laps, or stuck."""
        return self.collided or self.completed or self.trapped

    def observe(self, t_s: float, x_m: float, y_m: float, v_mps: float, others: list[tuple[str, float, float]]) -> None:
        """Update with the car's true position at time ``t_s`` and the other cars' (id, x, y) (an entry with the
        car's own id is skipped: a caller may pass every car's)."""
        length = self._length
        body = self._body
        # The centreline projection as Track.project_local walks it and the clearances about it (compiled),
        # or the windowed search.
        i = -1
        hint = self.hint
        if hint is not None:
            i, s_m, lat, clear, d_obs, j = _observe_geometry(self._segs, length, x_m, y_m, hint, *self._geo)
        if i < 0:
            tr = self.track
            pr = tr.project(x_m, y_m) if hint is None else tr.project(x_m, y_m, hint, window=_PAD)
            i, s_m, lat = pr.index, pr.s_m, pr.lateral_m
            clear, d_obs, j = _window_clearances(i, lat, *self._geo, x_m, y_m)
        self.hint = i
        s_prev = self.s_prev
        if s_prev is not None:
            self.progress_m += (s_m - s_prev + length / 2) % length - length / 2
        self.s_prev = s_m
        clear_b = clear - body
        # (a comparison, not min(): the same value, kept as min() keeps it, without the call)
        if clear_b < self.min_clear_bnd:
            self.min_clear_bnd = clear_b
        collided = self.collided
        if j >= 0:
            if d_obs < self.min_clear_obs:
                self.min_clear_obs = d_obs
            if d_obs < 0 and not collided:
                collided = self.collided = True
                self.collided_with = f"obstacle {j}"
        two_body = 2 * body
        own = self.car_id
        hypot = math.hypot
        for oid, ox, oy in others:
            if oid == own:
                continue
            dc = hypot(ox - x_m, oy - y_m) - two_body
            if dc < self.min_clear_car:
                self.min_clear_car = dc
            if dc < 0 and not collided:
                collided = self.collided = True
                self.collided_with = f"car {oid}"
        if clear_b < 0 and not collided:
            self.collided, self.collided_with = True, "boundary"
        self.sum_abs_cte += abs(lat - self._offset)
        self.sum_speed += v_mps
        self.n_samples += 1
        progress = self.progress_m
        completed = self.completed
        if not completed and progress >= self._goal:
            completed = self.completed = True
            self.lap_time_s = t_s
        # Trapped: less than trapped_progress_m gained over the last trapped_window_s.
        hist = self._hist
        hist.append((t_s, progress))
        t_old = t_s - self._window
        while hist[0][0] < t_old:  # (never empties: the entry just added is newer)
            old = hist.popleft()
            if not completed and progress - old[1] < self._min_gain:
                self.trapped = True

    def command(self, v_cmd_mps: float, solved: bool, qp_time_us: float | None = None) -> None:
        """Record a command the car received: |dv| accumulation, QP failures and solve times."""
        if self.v_cmd_prev is not None:
            self.delta_v_abs += abs(v_cmd_mps - self.v_cmd_prev)
        self.v_cmd_prev = v_cmd_mps
        if not solved:
            self.infeasible_steps += 1
        if qp_time_us is not None:
            self.qp_times_us.add(qp_time_us)

    def summary(self) -> dict[str, Any]:
        n = max(self.n_samples, 1)
        progress = min(max(self.progress_m / self.p.goal_m, 0.0), 1.0)
        mean_cte = self.sum_abs_cte / n
        m_safety = min(self.min_clear_obs, self.min_clear_bnd)
        qp_median_us, qp_p99_us = self.qp_times_us.quantiles([50.0, 99.0])  # NaN when no QP ran
        return {
            "collided": self.collided,
            "collided_with": self.collided_with,
            "completed": self.completed,
            "trapped": self.trapped,
            "progress": progress,
            "lap_time_s": self.lap_time_s,
            "min_clearance_obstacles_m": _finite(self.min_clear_obs),
            "min_clearance_boundaries_m": _finite(self.min_clear_bnd),
            "min_clearance_cars_m": _finite(self.min_clear_car),
            "mean_abs_cte_m": mean_cte,
            "mean_speed_mps": self.sum_speed / n,
            "delta_v_abs": self.delta_v_abs,
            "score": thesis_score(
                progress,
                self.completed,
                self.delta_v_abs,
                m_safety if math.isfinite(m_safety) else 0.0,
                mean_cte,
                self.collided,
            ),
            "qp_infeasible_steps": self.infeasible_steps,
            "qp_time_median_us": qp_median_us,
            "qp_time_p99_us": qp_p99_us,
        }


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None
