"""The controller step as it was before its fixed part was compiled into one kernel, with the check after
the step over the car's command hold: a frozen copy of the Python step (services.controller.core) of the
branch it replaced, the reference of tests/test_step_equivalence.py. The setup is SafetyController's own
(plan, profile, boundary vertices); the step is orchestrated in Python over the per-piece kernels of
services.controller.kernels (each tested against its numpy reference in tests/test_kernels.py), with frozen
copies of the kernels the compiled step changed (the braking path, the check after the step, the DAQP call).
Do not edit it to follow changes of the step: it is what they are compared with."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numba import njit

from common import kernel_cache
from common.models import speed_response, stopping_distance
from common.track import _PAD as TRACK_PAD
from services.controller import barriers as B
from services.controller import kernels as K
from services.controller.core import (
    KIND_CAR,
    KIND_OBSTACLE,
    N_FIXED,
    ROW_CLF,
    ROW_CURV,
    ROW_SLACK,
    ROW_STEER_NEG,
    ROW_STEER_POS,
    ROW_V,
    ROW_W,
    ControlResult,
    Neighbour,
    Observation,
    SafetyController,
    lag_factors,
)
from services.controller.nominal import pure_pursuit_plan, stanley_plan
from services.controller.qp import QPSolver, make_solver

kernel_cache.configure()  # before the decorators: this version's cache directory (common.kernel_cache)

_INF = 1e30  # "no bound" for the solvers
_V_FLOOR = 0.05  # m/s: speed below which steering is linearised as at this speed
_VERIFY_TOL = 1e-6  # m^2: round-off allowed in the nonlinear check of h(X+)
_LAMBDAS = (1.0, 0.5, 0.25, 0.1, 0.0)  # fractions of the QP command tried, towards the backup
_EPS_CLAIM = 2.0  # body radii: a car this far ahead along the track is a leader whose braking is credited
_EPS_PROMISE = 1.0  # body radii: a car this far behind is a follower this car promises not to close on
_MAX_HOLD_CHECKS = 8  # states checked along the car's command hold
_HOLD_SPACING_S = 0.025  # s: the closest those states are (beyond the first, one step on)


# The braking path kernels as they were (services.controller.kernels).
@njit(cache=True)
def _ref_rollout(v0: float, d0: float, l_m: float, b: float, tau: float, tau_d: float, L: float, T: float,
             grid: np.ndarray, px: np.ndarray, py: np.ndarray) -> float:  # fmt: skip
    """The barrier point's path under the backup at the instants grid * T into px, py (car frame); returns
    the centre's total distance (the lag's tail beyond T added as a straight end)."""
    n = grid.size
    s_prev = 0.0
    c = 1.0
    sn = 0.0
    cx = 0.0
    cy = 0.0
    k_prev = math.tan(d0) / L
    px[0] = l_m
    py[0] = 0.0
    s = 0.0
    v = 0.0
    for i in range(1, n):
        t = grid[i] * T
        v, s = K._speed_distance(v0, t, b, tau)
        if i == n - 1:
            s += v * tau
        if tau_d > 0.0:
            k = math.tan(d0 * math.exp(-t / tau_d)) / L
            dth = 0.5 * (s - s_prev) * (k_prev + k)
        else:
            k = 0.0
            dth = 0.0
        dx, dy, c, sn = K.arc_piece(c, sn, s - s_prev, dth)  # (the piece's geometry, as K._integrate_path)
        cx += dx
        cy += dy
        px[i] = cx + l_m * c
        py[i] = cy + l_m * sn
        s_prev = s
        k_prev = k
    return s


@njit(cache=True)
def _ref_braking_path(v0: float, d0: float, l_m: float, b: float, tau: float, tau_d: float, L: float, sens: bool,
                 grid: np.ndarray, P: np.ndarray, dPv: np.ndarray, dPd: np.ndarray) -> tuple[float, float]:  # fmt: skip
    """Vertices P (K.N_SAMPLES, 2) of the braking path in the car frame and, with ``sens``, their derivatives
    with respect to v0 and d0 (forward differences on the same time grid). Returns (sag bound, length)."""
    T = K.horizon_s(v0, b, tau, tau_d)
    fx = np.empty(grid.size)
    fy = np.empty(grid.size)
    length = _ref_rollout(v0, d0, l_m, b, tau, tau_d, L, T, grid, fx, fy)
    for j in range(K.N_SAMPLES):
        P[j, 0] = fx[j * K.FINE]
        P[j, 1] = fy[j * K.FINE]
    # Sag: the largest distance of an integration point from the chord of its piece, times 1.25.
    sag = 0.0
    for j in range(K.N_SAMPLES - 1):
        ax, ay = P[j, 0], P[j, 1]
        ux, uy = P[j + 1, 0] - ax, P[j + 1, 1] - ay
        seg = math.sqrt(ux * ux + uy * uy)
        if seg > 1e-12:
            for m in range(1, K.FINE):
                i = j * K.FINE + m
                c = abs((fx[i] - ax) * uy - (fy[i] - ay) * ux) / seg
                if c > sag:
                    sag = c
    sag *= 1.25
    if sens:
        gx = np.empty(grid.size)
        gy = np.empty(grid.size)
        _ref_rollout(v0 + K.H_V, d0, l_m, b, tau, tau_d, L, T, grid, gx, gy)
        for j in range(K.N_SAMPLES):
            dPv[j, 0] = (gx[j * K.FINE] - P[j, 0]) / K.H_V
            dPv[j, 1] = (gy[j * K.FINE] - P[j, 1]) / K.H_V
        _ref_rollout(v0, d0 + K.H_D, l_m, b, tau, tau_d, L, T, grid, gx, gy)
        for j in range(K.N_SAMPLES):
            dPd[j, 0] = (gx[j * K.FINE] - P[j, 0]) / K.H_D
            dPd[j, 1] = (gy[j * K.FINE] - P[j, 1]) / K.H_D
    return sag, length


@njit(cache=True)
def _ref_after_step(x: float, y: float, th: float, v: float, d: float, v_cmd: float, d_cmd: float, dt: float,
               dyn: np.ndarray, l_m: float, grid: np.ndarray, pc: np.ndarray, scratch: np.ndarray,
               W: np.ndarray) -> tuple[float, float, float, float, float, float]:  # fmt: skip
    """The car after holding the command for dt (the plant), and its braking path then, in world coordinates
    into W. ``dyn`` = (v_min, v_max, delta_max, quantization, tau_v, tau_delta, a_max, b_max, L). Returns the
    new state and the path's sag bound."""
    x1, y1, th1, v1, d1 = K.plant_step(
        x, y, th, v, d, v_cmd, d_cmd, dt, dyn[0], dyn[1], dyn[2], dyn[3], dyn[4], dyn[5], dyn[6], dyn[7], dyn[8]
    )
    sag, _ = _ref_braking_path(v1, d1, l_m, dyn[7], dyn[4], dyn[5], dyn[8], False, grid, pc, scratch, scratch)
    c, s = math.cos(th1), math.sin(th1)
    for j in range(pc.shape[0]):
        W[j, 0] = c * pc[j, 0] - s * pc[j, 1] + x1
        W[j, 1] = s * pc[j, 0] + c * pc[j, 1] + y1
    return x1, y1, th1, v1, d1, sag


# The check after the step over the command hold, as it is (services.controller.kernels).
@njit(cache=True)
def _ref_static_clear(W: np.ndarray, obs: np.ndarray, obs_r: np.ndarray, left: np.ndarray, right: np.ndarray,
                      r_b: float, dr: float, h_now: np.ndarray, tol: float) -> bool:  # fmt: skip
    """The check after the step: every circle's barrier on the new braking path W (radii grown by ``dr``, the
    change of the sag bound) is >= min(h now, 0) - tol, circles in static_rows' order. A circle whose centre is
    farther than rho + r from the centre c of W's bounding box (rho: the largest distance of a point of W from
    c) passes without the segment search: every point of W is then at least |o - c| - rho > r from it."""
    n_obs = obs.shape[0]
    n_l = left.shape[0]
    n = W.shape[0]
    x0, x1, y0, y1 = W[0, 0], W[0, 0], W[0, 1], W[0, 1]
    for j in range(1, n):
        x0, x1 = min(x0, W[j, 0]), max(x1, W[j, 0])
        y0, y1 = min(y0, W[j, 1]), max(y1, W[j, 1])
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    rho2 = 0.0
    for j in range(n):
        rho2 = max(rho2, (W[j, 0] - cx) ** 2 + (W[j, 1] - cy) ** 2)
    rho = math.sqrt(rho2)
    for k in range(n_obs + n_l + right.shape[0]):
        if k < n_obs:
            ox, oy, r = obs[k, 0], obs[k, 1], obs_r[k] + dr
        elif k < n_obs + n_l:
            ox, oy, r = left[k - n_obs, 0], left[k - n_obs, 1], r_b + dr
        else:
            ox, oy, r = right[k - n_obs - n_l, 0], right[k - n_obs - n_l, 1], r_b + dr
        far = math.sqrt((ox - cx) ** 2 + (oy - cy) ** 2) - rho
        if far > r and far * far - r * r >= min(h_now[k], 0.0) - tol:
            continue
        if K._nearest(W, ox, oy)[0] - r * r < min(h_now[k], 0.0) - tol:
            return False
    return True


@njit(cache=True)
def _ref_held_clear(x: float, y: float, th: float, v: float, d: float, v_cmd: float, d_cmd: float, taus: np.ndarray,
                    dyn: np.ndarray, l_m: float, grid: np.ndarray, pc: np.ndarray, scratch: np.ndarray, W: np.ndarray,
                    sag0: float, check_static: bool, obs: np.ndarray, obs_r: np.ndarray, left: np.ndarray,
                    right: np.ndarray, r_b: float, h_now: np.ndarray, Qs: np.ndarray, q_r: np.ndarray, q_h: np.ndarray,
                    n_q: int, tol: float, Ps: np.ndarray, p_t: np.ndarray, tail: np.ndarray) -> bool:  # fmt: skip
    """The check after the step over the car's hold: the car holds the command from X and, whenever the next
    command does not come, brakes. For each hold time tau_k of ``taus`` (increasing, s) the car is moved under
    the command to X(tau_k) and its braking path from there must keep every circle (static_clear) and every
    car row (braking polylines Qs[:n_q], radii q_r grown by the sag change) at h >= min(h now, 0) - tol.
    A car row with ``tail`` (a leader ahead) uses, beyond the first hold time, the part of the leader's braking
    path from now (Ps[i], vertices at the times p_t[i]) from the vertex at or before tau on: the leader does
    at least brake at its limit meanwhile, and braking from where braking took it is the rest of that path."""
    t = 0.0
    for k in range(taus.shape[0]):
        x, y, th, v, d = K.plant_step(
            x, y, th, v, d, v_cmd, d_cmd, taus[k] - t, dyn[0], dyn[1], dyn[2], dyn[3], dyn[4], dyn[5], dyn[6],
            dyn[7], dyn[8],
        )  # fmt: skip
        t = taus[k]
        sag, _ = _ref_braking_path(v, d, l_m, dyn[7], dyn[4], dyn[5], dyn[8], False, grid, pc, scratch, scratch)
        c, s = math.cos(th), math.sin(th)
        for j in range(pc.shape[0]):
            W[j, 0] = c * pc[j, 0] - s * pc[j, 1] + x
            W[j, 1] = s * pc[j, 0] + c * pc[j, 1] + y
        dr = sag - sag0
        if check_static and not _ref_static_clear(W, obs, obs_r, left, right, r_b, dr, h_now, tol):
            return False
        for i in range(n_q):
            r = q_r[i] + dr
            if k > 0 and tail[i]:
                j0 = 0
                while j0 + 2 < p_t.shape[1] and p_t[i, j0 + 1] <= t:
                    j0 += 1
                gap = K.polyline_gap(W, Ps[i, j0:])[0]
            else:
                gap = K.polyline_gap(W, Qs[i])[0]
            if gap - r * r < min(q_h[i], 0.0) - tol:
                return False
    return True


def _feasible(A: np.ndarray, lo: np.ndarray, up: np.ndarray, z: np.ndarray, tol: float) -> bool:
    Az = A @ z
    return bool(np.all(Az >= lo - tol) and np.all(Az <= up + tol))


class _ReferenceDaqp:
    """services.controller.qp.DaqpSolver as it was (numpy checks, keyword call)."""

    def __init__(self, iter_limit: int = 1000) -> None:
        import daqp

        self._daqp = daqp
        self.iter_limit = iter_limit

    def solve(self, P, q, A, lo, up, z_nom, tol):  # type: ignore[no-untyped-def]
        if _feasible(A, lo, up, z_nom, 0.0):
            return "solved", z_nom, 0
        sense = np.where(lo == up, 5, 0).astype(np.intc)
        x, _, exitflag, info = self._daqp.solve(P, q, A, up.copy(), lo.copy(), sense, iter_limit=self.iter_limit)
        iters = int(info.get("iterations", 0)) if isinstance(info, dict) else 0
        z = np.asarray(x, dtype=float)
        if exitflag == -1:
            return "infeasible", z, iters
        if exitflag < 1 or not np.all(np.isfinite(z)):
            return "solver_failed", z, iters
        if not _feasible(A, lo, up, z, tol):
            return "check_failed", z, iters
        return "solved", z, iters


@dataclass(frozen=True)
class _CarRow:
    """A pair barrier row (see SafetyController._car_rows)."""

    h: float
    g: np.ndarray  # (g_e, g_th, g_v, g_d): gradient along the heading, heading, speed, steering
    share: float  # the alpha clip h / (share dt): 2 when both cars hold the row
    shift: float  # change of h from the neighbour's predicted motion over the step (m^2)
    promise: bool  # leader's row: g_l >= bound (its own braking's rate)
    bound: float
    centre: tuple[float, float]
    Q: np.ndarray  # the neighbour's braking polyline as predicted, for the check
    r_m: float
    # A leader's braking polyline from now and its vertices' times (s): over a long hold the check uses the
    # rest of it (see _ref_held_clear); None for other rows.
    tail: tuple[np.ndarray, np.ndarray] | None = None


class ReferenceController(SafetyController):
    """SafetyController with the step of before (see module docstring) on its own buffers and solver."""

    def __init__(self, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        super().__init__(*args, **kwargs)
        c = self.p
        vehicle = self.vehicle
        track = self.track
        self._A = np.zeros((self.m, 3))
        self._l = np.full(self.m, -_INF)
        self._u = np.full(self.m, _INF)
        self._q = np.zeros(3)
        self._P = np.diag([c.w_v, c.w_omega, 2.0 * c.p_slack if self.use_clf else 1.0])
        self._kind = np.zeros(self.m_barrier, dtype=np.int8)
        self._cx = np.zeros(self.m_barrier)  # circle centres of the rows (for active_circles)
        self._cy = np.zeros(self.m_barrier)
        self.solver: QPSolver = _ReferenceDaqp() if c.solver == "daqp" else make_solver(c.solver, self._P, self.m, c)
        self._p_diag = np.ascontiguousarray(np.diagonal(self._P))
        mb = max(self.m_barrier, 1)
        self._share, self._shift, self._pbound = np.empty(mb), np.empty(mb), np.empty(mb)
        self._promise = np.empty(mb, dtype=np.bool_)
        self._zbuf = np.empty(3)
        # Buffers of the compiled kernels (car-frame path and its derivatives, world frame, rows).
        ns = K.N_SAMPLES
        self._pc, self._pcv, self._pcd = np.empty((ns, 2)), np.empty((ns, 2)), np.empty((ns, 2))
        self._w, self._wth, self._wv, self._wd = (np.empty((ns, 2)) for _ in range(4))
        self._w1 = np.empty((ns, 2))
        self._pc1 = np.empty((ns, 2))
        self._taus = np.empty(_MAX_HOLD_CHECKS)
        nq = max(self.n_nb, 1)
        self._qs, self._q_r, self._q_h = np.zeros((nq, ns, 2)), np.zeros(nq), np.zeros(nq)
        self._ps, self._p_t, self._q_tail = np.zeros((nq, ns, 2)), np.zeros((nq, ns)), np.zeros(nq, np.bool_)
        self._obs = np.ascontiguousarray(self.obs_xy)
        cen = track._centre  # type: ignore[attr-defined]
        sl = slice(TRACK_PAD, TRACK_PAD + track.n)  # the centre polyline is padded for windowed searches
        self._segs = tuple(np.ascontiguousarray(a[sl]) for a in (cen.ax, cen.ay, cen.abx, cen.aby, cen.inv_l2)) + (
            np.ascontiguousarray(track.s),
        )
        m_circ = self.n_obs + 2 * (2 * self._nbv // 2 + 1) + 2
        self._work = np.empty((5, m_circ))
        self._sel = np.empty(m_circ, dtype=np.int64)
        self._selkind = np.empty(m_circ, dtype=np.int8)
        self._cxy = np.empty((m_circ, 2))
        dyn_ = self.dyn
        self._kdyn = (dyn_.brake_max_mps2, dyn_.speed_lag_s, dyn_.steer_lag_s, dyn_.wheelbase_m)
        self._dynvec = np.array(
            [
                vehicle.v_min_mps,
                vehicle.v_max_mps,
                vehicle.delta_max_rad,
                dyn_.steer_quantization_rad,
                dyn_.speed_lag_s,
                dyn_.steer_lag_s,
                dyn_.accel_max_mps2,
                dyn_.brake_max_mps2,
                dyn_.wheelbase_m,
            ]
        )
        # Obstacles beyond this distance from the braking path (plus radius) give inert rows.
        self._sensing = c.sensing_radius_m

    def _profile_ahead(self, s_m: float, v: float) -> float:
        """The lowest speed the plan's profile asks for over the next 2 tau_v v of track (at least one
        station): a lagging car commanded a lower speed gets there only after about two time constants, so
        the command has to lead the profile by that distance."""
        prof = self.v_profile
        assert prof is not None
        n = prof.size
        i = self.plan.index(s_m)
        w = 1 + int(2.0 * self.dyn.speed_lag_s * v / self.plan.ds_m)
        return K.window_min(prof, i, w) if w > 1 else float(prof[i % n])

    # ------------------------------------------------------------------------------------------- pieces
    def _window(self, index: int, reach_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Left and right boundary vertices within ``reach_m`` of arc length of centreline station ``index``."""
        ib = index // self._bv_stride
        w = min(int(math.ceil(reach_m / self._bv_ds)) + 1, self._nbv // 2)
        sl = slice(self._nbv + ib - w, self._nbv + ib + w + 1)
        return self._bv_left[sl], self._bv_right[sl]

    def _path(
        self, x: float, y: float, th: float, v: float, delta: float, l_m: float, sens: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, float]:
        """The braking path of the point ``l_m`` ahead of (x, y) in world coordinates: (P, dP/dtheta, dP/dv,
        dP/ddelta, sag, stopping distance). The arrays are the controller's buffers (valid until the next
        call); services.controller.braking is the numpy reference of these kernels."""
        b, tau, tau_d, L = self._kdyn
        sag, D = _ref_braking_path(v, delta, l_m, b, tau, tau_d, L, sens, K.GRID, self._pc, self._pcv, self._pcd)
        if not sens:
            self._pcv[:] = 0.0
            self._pcd[:] = 0.0
        K.to_world(self._pc, self._pcv, self._pcd, x, y, th, self._w, self._wth, self._wv, self._wd)
        return self._w, self._wth, self._wv, self._wd, sag, D

    def _path_point(
        self, x: float, y: float, th: float, v: float, delta: float, l_m: float
    ) -> tuple[np.ndarray, float]:
        """The braking path only (no derivatives), in a fresh array: (P, sag)."""
        b, tau, tau_d, L = self._kdyn
        pc = np.empty((K.N_SAMPLES, 2))
        sag, _ = _ref_braking_path(v, delta, l_m, b, tau, tau_d, L, False, K.GRID, pc, self._pcv, self._pcd)
        c, s_ = math.cos(th), math.sin(th)
        W = np.empty_like(pc)
        W[:, 0] = c * pc[:, 0] - s_ * pc[:, 1] + x
        W[:, 1] = s_ * pc[:, 0] + c * pc[:, 1] + y
        return W, sag

    def _project(self, x: float, y: float, hint: int | None) -> tuple[int, float, float]:
        """(segment, arc length, lateral offset) of the nearest centreline point: a compiled walk from the
        hint (common.track.Track.project_local), the windowed search when there is no hint or it walked far."""
        if hint is not None:
            i, s_m, lat = K.project_walk(*self._segs, self.track.length_m, x, y, hint, 96)
            if i >= 0:
                return i, s_m, lat
        pr = self.track.project(x, y) if hint is None else self.track.project(x, y, hint, window=96)
        return pr.index, pr.s_m, pr.lateral_m

    def _r_boundary(self, sag: float) -> float:
        """Radius of a boundary vertex circle: sqrt((r + sag)^2 + (l/2)^2), l the vertex spacing, keeps the
        whole boundary segment between two vertices at least r + sag away (its worst point is the middle)."""
        return math.sqrt((self.r_boundary + sag) ** 2 + (self._bv_spacing / 2) ** 2)

    # --------------------------------------------------------------------------------------- car pairs
    def _neighbour_state(self, nb: Neighbour) -> tuple[float, float, float, float, float]:
        return nb.x_m, nb.y_m, nb.heading_rad, nb.speed_mps, nb.delta_rad

    def _car_rows(
        self,
        X: tuple[float, float, float, float, float],
        P: np.ndarray,
        grads: tuple[np.ndarray, np.ndarray, np.ndarray],
        sag: float,
        D: float,
        s_me: float,
        index: int,
        nbs: list[Neighbour],
        dt: float,
    ) -> list[_CarRow]:
        """Barrier rows for the other cars on the braking paths of both: h = dist(P_i, P_j)^2 - r_car^2.

        Pairwise rule, the same in every mode. Along the track, j more than 2 body radii ahead of i makes
        i the follower; more than 1 body radius behind, the leader; in between the pair is abreast. With
        g_i, g_j each car's own contribution to h' (h' = g_i + g_j):

        * ``static`` barrier, or abreast: each car keeps g_i >= -min(alpha(h), h / (2 dt)); both do, so
          h' >= -2 alpha(h) and h(t+dt) >= 0 to first order: a class-K condition, sound for any pair.
        * ``relative_velocity``, follower: the leader is predicted braking over the step (its worst
          admissible motion for the follower: see the leader's row), g_f + g_l(brake) >= -alpha(h).
        * ``relative_velocity``, leader: g_l >= g_l(brake), i.e. the leader never closes on the follower
          faster than its own braking would (braking only shrinks its braking path, so g_l(brake) >= 0 and
          the row is inert for a car straight behind). Then h' = g_f + g_l >= -alpha(h).

        Roles need only agree up to the 1-radius band between the two thresholds: whoever claims credit
        is matched by a promise, and a pair in the band is treated as abreast by at least one of them
        (which only adds conservatism). A car that stops (its backup) keeps its promise, since braking is
        exactly g_l(brake)."""
        out: list[_CarRow] = []
        if not nbs:
            return out
        c = self.p
        x, y, th, v, delta = X
        dth, dv, dd = grads
        rel = c.car_barrier == "relative_velocity"
        body = self.vehicle.body_radius_m
        ce, se = math.cos(th), math.sin(th)
        L = self.track.length_m
        dyn = self._dynvec
        for nb in nbs:
            xj, yj, thj, vj, dj = self._neighbour_state(nb)
            Dj = self._stop_distance(vj)
            if math.hypot(xj - x, yj - y) > D + Dj + self.r_car + self._sensing + self.l_m + 0.05:
                continue
            Pj = np.empty((K.N_SAMPLES, 2))
            sag_j = _ref_after_step(xj, yj, thj, vj, dj, vj, dj, 0.0, dyn, 0.0, K.GRID, self._pc1, self._pcv, Pj)[5]
            r = self.r_car + sag + sag_j
            sj = self._project(xj, yj, index)[1]
            ds = (sj - s_me + L / 2) % L - L / 2
            if rel and ds > _EPS_CLAIM * body:
                role = "follower"
            elif rel and ds < -_EPS_PROMISE * body:
                role = "leader"
            else:
                role = "abreast"
            g = np.empty(4)
            d2, ox_, oy_ = K.pair_row(P, dth, dv, dd, Pj, ce, se, g)
            h = d2 - r * r
            shift, share, promise, bound = 0.0, 2.0, False, 0.0
            Q = Pj
            if role == "follower":
                # The leader as it moves over the step: braking at its declared limit (the least it can
                # travel), or, for an ideal car that could stop dead, at constant velocity as in the thesis
                # (sec. 6.2; then the credit holds only while the leader keeps its speed over one step).
                keep = self.dyn.ideal
                Q = np.empty((K.N_SAMPLES, 2))
                _ref_after_step(
                    xj, yj, thj, vj, dj, vj if keep else 0.0, dj if keep else 0.0, dt, dyn, 0.0, K.GRID, self._pc1,
                    self._pcv, Q,
                )  # fmt: skip
                d2p, ox_, oy_ = K.pair_row(P, dth, dv, dd, Q, ce, se, g)
                shift, share = (d2p - r * r) - h, 1.0
            tail = None
            if role == "follower" and not keep:
                b, tau, tau_d, _ = self._kdyn
                tail = (Pj, K.GRID[:: K.FINE] * K.horizon_s(vj, b, tau, tau_d))
            if role == "leader":
                promise = True
                bound = float(g @ self._brake_change(v, delta, dt)) / dt
            out.append(_CarRow(h, g, share, shift, promise, bound, (ox_, oy_), Q, r, tail))
            if len(out) >= self.n_nb:
                break
        return out

    def _stop_distance(self, v: float) -> float:
        return stopping_distance(v, self.dyn)

    def _brake_change(self, v: float, delta: float, dt: float) -> np.ndarray:
        """(change of position along the heading, of heading, of speed, of steering) over dt under the backup."""
        dyn = self.dyn
        v1, dist = speed_response(v, 0.0, dt, dyn.speed_lag_s, dyn.accel_max_mps2, dyn.brake_max_mps2)
        d1 = delta * math.exp(-dt / dyn.steer_lag_s) if dyn.steer_lag_s > 0 else 0.0
        dmean = 0.5 * (delta + d1)
        return np.array([dist, dist * math.tan(dmean) / self.vehicle.wheelbase_m, v1 - v, d1 - delta])

    # ------------------------------------------------------------------------------------- iHOCBF rows
    def _hocbf_rows(
        self, x: float, y: float, th: float, v: float, index: int, k0: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The thesis' iHOCBF rows (eq. 4.3) on the car centre for obstacles and the nearest boundary points:
        psi_2 = A_a a + A_w omega + rest >= 0. Returns (h, a_a, a_w, rest, cx, cy) of the rows kept."""
        c = self.p
        ox, oy = self.obs_xy[:, 0], self.obs_xy[:, 1]
        rr = self.obs_r_centre
        bx, by, d2 = self.track.boundary_nearest(index, c.sensing_radius_m, x, y)
        keep = np.flatnonzero(d2 < c.sensing_radius_m**2)
        if keep.size > self.n_bnd:
            keep = keep[np.argpartition(d2[keep], self.n_bnd - 1)[: self.n_bnd]]
        r_b = self.vehicle.body_radius_m + c.margin_m
        cx = np.concatenate([ox, bx[keep]])
        cy = np.concatenate([oy, by[keep]])
        cr = np.concatenate([rr, np.full(keep.size, r_b)])
        rows = B.ihocbf_rows(x, y, th, v, cx, cy, cr, c.ihocbf_alpha1, c.ihocbf_alpha2)
        far = rows.h > (c.sensing_radius_m + cr) ** 2 - cr**2
        sel = np.flatnonzero(~far)
        return rows.h[sel], rows.a_a[sel], rows.a_w[sel], rows.rest[sel], cx[sel], cy[sel]

    # ----------------------------------------------------------------------------------------------- step
    def step(self, obs: Observation, neighbours: list[Neighbour] = (), dt_s: float = 0.01) -> ControlResult:  # type: ignore[assignment]
        """Compute the safe command for the current observation. Never raises for numerical trouble: an
        infeasible or failed QP returns the backup (brake, neutral steering) with a status."""
        t0 = time.perf_counter_ns()
        c = self.p
        dyn = self.dyn
        veh = self.vehicle
        L = veh.wheelbase_m
        dt = max(dt_s, 1e-4)
        x, y, th = obs.x_m, obs.y_m, obs.theta_rad
        v = max(obs.v_mps, 0.0)
        delta = obs.delta_rad if obs.delta_rad is not None else self.mem.delta
        car = self.car
        l_m = self.l_m
        px, py = x + l_m * math.cos(th), y + l_m * math.sin(th)
        i_car, s_car, lat_car = self._project(x, y, self.mem.hint)
        self.mem.hint = i_car
        s_ref = self._project(px, py, i_car)[1] if l_m > 0 else s_car
        plan = self.plan
        v_ref = car.v_ref_mps
        v_go = v_ref
        if self.v_profile is not None:
            v_go = min(v_ref, self._profile_ahead(s_car, v))

        # ---- nominal input
        if not c.path_following:
            v_nom, w_nom = v_ref, 0.0
        elif c.mode == "clf_cbf":
            v_nom, w_nom = v_go, (v_go * plan.curvature_at(s_ref) if c.omega_nominal == "reference" else 0.0)
        elif c.follower == "stanley":
            v_nom = v_go
            w_nom = stanley_plan(plan, x, y, th, s_car, lat_car, v_go, c.stanley_gain, L)
        else:
            v_nom = v_go
            w_nom = pure_pursuit_plan(plan, x, y, th, s_car, v_go, c.follower_lookahead_m)
        w_max = veh.omega_max_radps
        w_nom = min(max(w_nom, -w_max), w_max)

        # ---- the car's response over the step
        beta_v, mu_v = lag_factors(dyn.speed_lag_s, dt)
        beta_d, mu_d = lag_factors(dyn.steer_lag_s, dt)
        ihocbf = self.ihocbf
        c0, c1 = (v, dt / beta_v) if ihocbf else (0.0, 1.0)  # v_cmd = c0 + c1 u1
        # delta_bar = atan(L omega / v_bar), linearised at the current yaw rate and speed.
        vb0 = max(v, _V_FLOOR)
        w_now = v * math.tan(delta) / L
        r0 = L * w_now / vb0
        db0 = math.atan(r0)
        slope = (L / vb0) / (1.0 + r0 * r0)
        kd = beta_d / mu_d  # delta+ - delta = kd (delta_bar - delta)

        A, lo, up = self._A, self._l, self._u
        A[:] = 0.0
        lo[:] = -_INF
        up[:] = _INF
        # Speed command box: the acceleration it asks for stays within the limits (the linear regime).
        w_reg = max(dyn.speed_lag_s, dt)
        vc_lo, vc_hi = veh.v_min_mps, veh.v_max_mps
        if math.isfinite(dyn.brake_max_mps2):
            vc_lo = max(vc_lo, v - dyn.brake_max_mps2 * w_reg)
        if math.isfinite(dyn.accel_max_mps2):
            vc_hi = min(vc_hi, v + dyn.accel_max_mps2 * w_reg)
        vc_lo = min(vc_lo, vc_hi)
        A[ROW_V, 0] = 1.0
        lo[ROW_V], up[ROW_V] = (vc_lo - c0) / c1, (vc_hi - c0) / c1
        A[ROW_W, 1] = 1.0
        lo[ROW_W], up[ROW_W] = -w_max, w_max
        # Steering: |delta_cmd| <= delta_max bounds the mean angle, so omega lies in v_bar tan(...) / L.
        dmax = veh.delta_max_rad
        k_hi = math.tan(delta + mu_d * (dmax - delta)) / L
        k_lo = math.tan(delta + mu_d * (-dmax - delta)) / L
        vb_const = (1.0 - mu_v) * v + mu_v * c0  # v_bar = vb_const + mu_v c1 u1
        A[ROW_STEER_POS] = (-k_hi * mu_v * c1, 1.0, 0.0)
        up[ROW_STEER_POS] = k_hi * vb_const
        A[ROW_STEER_NEG] = (-k_lo * mu_v * c1, 1.0, 0.0)
        lo[ROW_STEER_NEG] = k_lo * vb_const
        A[ROW_SLACK, 2] = 1.0
        lo[ROW_SLACK] = 0.0
        up[ROW_SLACK] = _INF if self.use_clf else 0.0
        if c.mode == "cbf" and c.path_following and not dyn.ideal:
            # The centre barrier only slows the car. Its braking path turns with the heading, so the steering
            # would otherwise act on it: the path follower's curvature is kept instead, omega = kappa v_bar.
            # (For an ideal car the barrier is the centre point, which no steering moves: omega stays free.)
            # (clipped to the curvature the lagging steering can give over this step, so that setting off
            # with the steering still to turn is possible; the steering then turns towards it)
            kap = min(max(w_nom / max(v_nom, 1e-6), k_lo), k_hi)
            A[ROW_CURV] = (-kap * mu_v * c1, 1.0, 0.0)
            lo[ROW_CURV] = up[ROW_CURV] = kap * vb_const

        # ---- CLF row (unicycle in (v_cmd, omega), slack-relaxed)
        if self.use_clf:
            xr, yr, hr = K.plan_point(plan.x_m, plan.y_m, plan.heading_rad, plan.ds_m, plan.length_m, s_ref)
            g_v, g_w, bound = K.clf_row(
                x, y, th, l_m, xr, yr, hr, v_go, v_go * plan.curvature_at(s_ref), c.q_x, c.q_y, c.q_theta, c.clf_eps
            )
            # The CLF is a soft pull towards the path, so it sees the response the commands settle to: v_cmd,
            # and the yaw rate once the steering lag has followed, omega_ss = w_now + (omega - w_now) / mu_d.
            # (The barriers, hard, use the exact one-step response instead.) Seen over one step only, a lagging
            # servo makes every turn towards the path look useless and a standing car would never set off.
            A[ROW_CLF, 0] = g_v * c1
            A[ROW_CLF, 1] = g_w / mu_d
            A[ROW_CLF, 2] = -1.0
            up[ROW_CLF] = bound - g_v * c0 - g_w * w_now * (1.0 - 1.0 / mu_d)

        # ---- barrier rows on the braking path
        X = (x, y, th, v, delta)
        P, dth, dv, dd, sag, D = self._path(x, y, th, v, delta, l_m)
        reach = D + self._sensing + l_m + 0.1 + self.vehicle.v_max_mps * self.dyn.command_hold_s
        left, right = self._window(i_car, reach)
        r_b = self._r_boundary(sag)
        ce, se = math.cos(th), math.sin(th)
        nbs = list(neighbours)[: self.n_nb]
        cars = self._car_rows(X, P, (dth, dv, dd), sag, D, s_car, i_car, nbs, dt)
        work, sel_buf = self._work, self._sel
        obs_r = self.obs_r + sag
        kind, cx, cy = self._kind, self._cx, self._cy
        n_s = 0
        if self.braking_static:
            n_s = K.static_rows(
                P, dth, dv, dd, ce, se, self._obs, obs_r, left, right, r_b, self._sensing, self.n_bnd, work,
                sel_buf, self._selkind, self._cxy,
            )  # fmt: skip
        sel = sel_buf[:n_s]
        n_c = len(cars)
        n_r = n_s + n_c
        if n_c:
            h = np.empty(n_r)
            g = np.empty((4, n_r))
            h[:n_s] = work[0, sel]
            g[:, :n_s] = work[1:5, sel]
        else:
            h = work[0, sel]
            g = work[1:5, sel]
        share, shift, promise, pbound = self._share[:n_r], self._shift[:n_r], self._promise[:n_r], self._pbound[:n_r]
        share[:] = 1.0
        shift[:] = 0.0
        promise[:] = False
        pbound[:] = 0.0
        kind[:n_s] = self._selkind[:n_s]
        cx[:n_s] = self._cxy[:n_s, 0]
        cy[:n_s] = self._cxy[:n_s, 1]
        for j, row in enumerate(cars):
            i = n_s + j
            h[i], g[:, i], share[i], shift[i], promise[i], pbound[i] = (
                row.h,
                row.g,
                row.share,
                row.shift,
                row.promise,
                row.bound,
            )
            kind[i] = KIND_CAR
            cx[i], cy[i] = row.centre
        s0 = N_FIXED
        K.assemble(
            h,
            g,
            share,
            shift,
            promise,
            pbound,
            n_r,
            v,
            delta,
            dt,
            mu_v,
            beta_v,
            kd,
            slope,
            db0,
            w_now,
            c0,
            c1,
            c.alpha_p,
            c.alpha_q,
            A,
            lo,
            s0,
        )
        m_rows = n_r
        h_all = h
        if self.ihocbf:
            hh, aa, aw, rest, hx, hy = self._hocbf_rows(x, y, th, v, i_car, m_rows)
            n_h = min(hh.size, self.m_barrier - m_rows)
            i0 = s0 + m_rows
            # psi_2 = a_a a + a_w omega + rest >= 0 with a = u1 (c0 = v, c1 = dt / beta_v keep v_cmd exact).
            A[i0 : i0 + n_h, 0] = aa[:n_h]
            A[i0 : i0 + n_h, 1] = aw[:n_h]
            lo[i0 : i0 + n_h] = -rest[:n_h]
            self._kind[m_rows : m_rows + n_h] = KIND_OBSTACLE
            self._cx[m_rows : m_rows + n_h], self._cy[m_rows : m_rows + n_h] = hx[:n_h], hy[:n_h]
            m_rows += n_h
            h_all = np.concatenate([h, hh[:n_h]])

        # ---- cost and solve
        u1_nom = c.ihocbf_accel_gain * (v_nom - v) if ihocbf else v_nom
        qvec = np.array([-c.w_v * u1_nom, -c.w_omega * w_nom, 0.0])
        self._q = qvec
        z_nom = np.array([u1_nom, w_nom, 0.0])
        # The easy QPs (nominal feasible, or one violated row) have a closed-form optimum; the solver gets the rest.
        easy = K.easy_qp(A, lo, up, self._p_diag, z_nom, 0.1 * c.check_tolerance, self._zbuf)
        if easy >= 0:
            status, zsol, iters = "solved", self._zbuf, 0
        else:
            status, zsol, iters = self.solver.solve(self._P, qvec, A, lo, up, z_nom, c.check_tolerance)
        self.mem.steps += 1

        backed = 1.0
        active = np.zeros(m_rows, dtype=np.bool_)
        margin = np.empty(m_rows)
        steer_act = False
        slack = 0.0
        v_cmd, d_cmd, w = 0.0, 0.0, 0.0
        if status == "solved":
            u1, w, slack = float(zsol[0]), float(zsol[1]), max(float(zsol[2]), 0.0)
            v_cmd = min(max(c0 + c1 * u1, veh.v_min_mps), veh.v_max_mps)
            vbar = (1.0 - mu_v) * v + mu_v * v_cmd
            if vbar > 1e-6:
                d_bar = math.atan(L * w / vbar)
            else:  # standing: no yaw rate to ask for, but the servo can already turn to the nominal steering
                d_bar = delta + mu_d * (math.atan(L * w_nom / max(v_nom, 1e-6)) - delta)
            d_cmd = min(max(delta + (d_bar - delta) / mu_d, -dmax), dmax)
            steer_act = K.row_margins(A, lo, up, zsol, s0, m_rows, margin, active, ROW_STEER_POS, ROW_STEER_NEG)
            # ---- the exact check after the step; back off towards the backup until it holds
            h_now = work[0, : self.n_obs + left.shape[0] + right.shape[0]].copy()
            lam = self._verify(X, v_cmd, d_cmd, dt, left, right, obs_r, r_b, h_now, cars, sag)
            if lam is None:
                status = "braking"
                v_cmd, d_cmd, w = 0.0, 0.0, 0.0
            elif lam < 1.0:
                backed = lam
                self.mem.backed_off += 1
                v_cmd, d_cmd = lam * v_cmd, lam * d_cmd
                vbar = (1.0 - mu_v) * v + mu_v * v_cmd
                w = vbar * math.tan(delta + mu_d * (d_cmd - delta)) / L
        if status != "solved":
            self.mem.infeasible += 1
            v_cmd, d_cmd, w, slack = 0.0, 0.0, 0.0, 0.0
            margin[:] = np.nan
            active[:] = False
        # The car's steering angle follows the command through the car's own lag.
        tau = self.car_dyn.steer_lag_s
        self.mem.delta = d_cmd + (delta - d_cmd) * (math.exp(-dt / tau) if tau > 0 else 0.0)
        self.mem.v_prev = v_cmd
        elapsed_us = (time.perf_counter_ns() - t0) / 1000.0
        return ControlResult(
            v_mps=v_cmd,
            omega_radps=w,
            delta_rad=d_cmd,
            v_nom_mps=v_nom,
            omega_nom_radps=w_nom,
            status=status,
            slack=slack,
            h=h_all,
            kinds=self._kind[:m_rows].copy(),
            active=active,
            cbf_margin=margin,
            steering_active=steer_act,
            solve_time_us=elapsed_us,
            iterations=iters,
            s_m=s_car,
            lateral_m=lat_car - plan.offset_at(s_car),
            backed_off=backed,
            stopping_distance_m=D,
        )

    # ---------------------------------------------------------------------------------------- the check
    def _verify(
        self,
        X: tuple[float, float, float, float, float],
        v_cmd: float,
        d_cmd: float,
        dt: float,
        left: np.ndarray,
        right: np.ndarray,
        obs_r: np.ndarray,
        r_b: float,
        h_now: np.ndarray,
        cars: list[_CarRow],
        sag: float,
    ) -> float | None:
        """The largest fraction lambda of the command (of _LAMBDAS) after which, with the car model, every
        circle and car barrier satisfies h(X(tau)) >= min(h(X), 0) - tol for every time tau the car may hold
        the command before its next one or its watchdog brake: braking from any of those states is then safe
        wherever braking from X was. None when not even the backup passes (the state was already unsafe).

        The hold times run from dt (the next command comes on time) to the car's hold T = command_hold_s (no
        newer command: the watchdog brakes after T; see _hold_times): a controller process starved of CPU, or
        a lost link, leaves the car on this command for up to T, and the check covers it at states at most
        27 ms apart (between two, the car moves at most v_max x 27 ms: the resolution of this check)."""
        if not self.braking_static and not cars:
            return 1.0
        x, y, th, v, delta = X
        taus = self._hold_times(dt)
        n_q = 0
        for row in cars:
            if row.promise:
                continue  # the leader's promise is a rate bound; the follower holds the distance
            self._qs[n_q] = row.Q
            self._q_r[n_q] = row.r_m
            self._q_h[n_q] = row.h
            self._q_tail[n_q] = row.tail is not None
            if row.tail is not None:
                self._ps[n_q], self._p_t[n_q] = row.tail
            n_q += 1
        for lam in _LAMBDAS:
            if _ref_held_clear(
                x, y, th, v, delta, lam * v_cmd, lam * d_cmd, taus, self._dynvec, self.l_m, K.GRID, self._pc1,
                self._pcv, self._w1, sag, self.braking_static, self._obs, obs_r, left, right, r_b, h_now, self._qs,
                self._q_r, self._q_h, n_q, _VERIFY_TOL, self._ps, self._p_t, self._q_tail,
            ):  # fmt: skip
                return lam
        return None

    def _hold_times(self, dt: float) -> np.ndarray:
        """dt, then evenly spaced times up to the car's command hold T (s): at least a step or _HOLD_SPACING_S
        apart, at most _MAX_HOLD_CHECKS in all (a 200 ms hold at 100 Hz: every 27 ms)."""
        T = self.dyn.command_hold_s
        if T <= dt * (1.0 + 1e-9):
            self._taus[0] = dt
            return self._taus[:1]
        n = min(int(math.ceil((T - dt) / max(dt, _HOLD_SPACING_S) - 1e-9)), _MAX_HOLD_CHECKS - 1)
        for k in range(n + 1):
            self._taus[k] = dt + (T - dt) * k / n
        return self._taus[: n + 1]
