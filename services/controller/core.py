"""The safety controller of one car: every controller of the thesis on one QP assembly (no I/O).

Decision variable z = (u1, omega, s): u1 is the speed v (cbf, lookahead, clf_cbf) or the acceleration a
of the auxiliary dynamics v' = a (ihocbf); s >= 0 is the CLF slack (fixed to 0 without a CLF).

    minimise   1/2 (u - u_nom)^T W (u - u_nom) + p_slack s^2,     W = diag(W_v, W_omega)
    subject to v_min <= v <= v_max,  |omega| <= omega_max,  |omega| <= v tan(delta_max) / L  (steering),
               a_v_i v + a_w_i omega + drift_i + alpha(h_i) >= 0     for every barrier row i,
               V' <= -eps V + s                                      (clf_cbf only).

One OSQP workspace per controller keeps a fixed sparsity pattern (unused barrier rows are inert: zero
coefficients, infinite bounds), so each step is a numeric ``update`` plus a warm-started solve. Only the
"solved" status is accepted, and the solution is re-checked against every row; anything else returns the
stop fallback u = (0, 0), for which the body does not move and every static barrier keeps its value.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.sparse as sp

from common.config import CarConfig, ControllerParams, VehicleParams
from common.geometry import Circle, Track
from common.models import steering_from_omega, steering_slope
from services.controller import barriers as B
from services.controller.nominal import pure_pursuit, stanley

# Row kinds, stored per barrier row in results.
KIND_OBSTACLE = 0
KIND_BOUNDARY = 1
KIND_CAR = 2
KIND_NAMES = ("obstacle", "boundary", "car")

# Fixed rows before the barrier rows.
ROW_V, ROW_W, ROW_STEER_POS, ROW_STEER_NEG, ROW_SLACK, ROW_CLF = range(6)
N_FIXED = 6

_INF = 1e30  # OSQP's infinity
_OSQP_SOLVED = osqp.SolverStatus.OSQP_SOLVED
_OSQP_INFEASIBLE = (osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE, osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE)


class _NullWriter:
    """A sys.stdout stand-in that drops text."""

    def write(self, text: str) -> int:
        return len(text)

    def flush(self) -> None:
        pass


_NULL_WRITER = _NullWriter()


def _quiet_solve(ws: object) -> None:
    """Run the OSQP workspace's solve without its console output: OSQP 1.x prints "Polishing not needed"
    through Python's sys.stdout even with verbose off, which would flood a service's output."""
    saved = sys.stdout
    sys.stdout = _NULL_WRITER  # type: ignore[assignment]
    try:
        ws.solve()  # type: ignore[attr-defined]
    finally:
        sys.stdout = saved


@dataclass(frozen=True)
class Observation:
    """What the controller knows of its own car: pose and measured speed."""

    x_m: float
    y_m: float
    theta_rad: float
    v_mps: float = 0.0


@dataclass(frozen=True)
class Neighbour:
    """Another car: position and velocity (m, m/s)."""

    x_m: float
    y_m: float
    vx_mps: float = 0.0
    vy_mps: float = 0.0


@dataclass(frozen=True)
class ControlResult:
    """Outcome of one controller step."""

    v_mps: float
    omega_radps: float
    delta_rad: float
    v_nom_mps: float
    omega_nom_radps: float
    status: str  # "solved" | "infeasible" | "solver_failed" | "check_failed"
    slack: float
    h: np.ndarray  # (M,) barrier values of the rows in the QP (m^2)
    kinds: np.ndarray  # (M,) KIND_* of each row
    active: np.ndarray  # (M,) bool: row holds with equality (within 1e-7)
    cbf_margin: np.ndarray  # (M,) h' + alpha(h) (psi_2 for ihocbf) at the solution; inf for inert rows
    steering_active: bool  # a steering-limit row is active
    solve_time_us: float  # assembly + solve
    iterations: int
    s_m: float  # arc length of the car's projection
    lateral_m: float  # signed distance of the car centre from its reference line (left +)

    @property
    def stopped(self) -> bool:
        return self.status != "solved"

    @property
    def h_min(self) -> float:
        return float(self.h.min()) if self.h.size else math.inf


@dataclass
class _Memory:
    """What the controller carries between steps."""

    hint: int | None = None
    v_prev: float = 0.0
    steps: int = 0
    infeasible: int = 0
    last_x: np.ndarray | None = field(default=None)


class SafetyController:
    """CLF-CBF-QP safety controller for one car (see module docstring).

    ``obstacles`` are static circles; neighbours are passed to :meth:`step`. ``max_neighbours`` fixes the
    number of car rows in the QP.
    """

    def __init__(
        self,
        track: Track,
        car: CarConfig,
        vehicle: VehicleParams,
        params: ControllerParams,
        obstacles: list[Circle],
        max_neighbours: int = 0,
    ) -> None:
        self.track = track
        self.car = car
        self.vehicle = vehicle
        self.p = params
        c = params
        self.l_m = 0.0 if c.mode in ("cbf", "ihocbf") else c.lookahead_m
        infl = self.l_m if c.lookahead_inflation else 0.0
        body = vehicle.body_radius_m
        self.obs_xy = np.array([[o.x_m, o.y_m] for o in obstacles], dtype=float).reshape(-1, 2)
        self.obs_r = np.array([o.radius_m + body + c.margin_m + infl for o in obstacles], dtype=float)
        self.r_boundary = body + c.margin_m + infl
        self.r_car = 2 * body + c.margin_m + infl
        self.n_obs = len(obstacles)
        self.n_nb = max_neighbours
        self.n_bnd = c.max_boundary_rows
        self.m_barrier = self.n_obs + self.n_nb + self.n_bnd
        self.m = N_FIXED + self.m_barrier
        self.k_steer = steering_slope(vehicle)
        self.use_clf = c.mode == "clf_cbf" and c.path_following
        # Boundary stations within the sensing radius of the projection (index window, both directions).
        self._bnd_window = int(math.ceil((c.sensing_radius_m + self.l_m) / (track.length_m / track.n))) + 2
        self.mem = _Memory()
        self._q = np.zeros(3)
        # Circle slots for the barrier rows: obstacles first (constant), then neighbours, then boundaries.
        mb = self.m_barrier
        self._ox = np.zeros(mb)
        self._oy = np.zeros(mb)
        self._rr = np.zeros(mb)
        self._ovx = np.zeros(mb)
        self._ovy = np.zeros(mb)
        self._kind = np.zeros(mb, dtype=np.int8)
        self._behind = np.zeros(max(max_neighbours, 1), dtype=bool)
        no, nn = self.n_obs, self.n_nb
        self._ox[:no], self._oy[:no], self._rr[:no] = self.obs_xy[:, 0], self.obs_xy[:, 1], self.obs_r
        self._rr[no : no + nn] = self.r_car
        self._rr[no + nn :] = self.r_boundary
        self._kind[:no], self._kind[no : no + nn], self._kind[no + nn :] = KIND_OBSTACLE, KIND_CAR, KIND_BOUNDARY
        # h above this means the circle is beyond the sensing radius: |p - o| > r + sensing radius.
        self._far_h = (params.sensing_radius_m + self.obs_r) ** 2 - self.obs_r**2
        self._setup_qp()

    # ------------------------------------------------------------------------------------------- QP setup
    def _setup_qp(self) -> None:
        c = self.p
        slack_w = 2.0 * c.p_slack if self.use_clf else 1.0
        self._P_dense = np.diag([c.w_v, c.w_omega, slack_w])
        self._P = sp.csc_matrix(self._P_dense)
        # OSQP runs at a moderate tolerance; polishing (see _solve) then brings the rows to round-off.
        self._eps_coarse = max(c.solver_eps, 1e-6)
        m = self.m
        # Dense structure: every (row, column) entry is structurally present so values can change freely.
        indptr = np.arange(0, 3 * m + 1, m)
        indices = np.tile(np.arange(m), 3)
        # Column-major, so the CSC value array (column by column) is a view of it: no copy per update.
        self._A = np.zeros((m, 3), order="F")
        self._A_flat = self._A.ravel(order="F")
        assert np.shares_memory(self._A, self._A_flat)
        self._l = np.full(m, -_INF)
        self._u = np.full(m, _INF)
        self._fill_fixed(v_now=0.0, dt=0.01)
        A = sp.csc_matrix((self._A_flat.copy(), indices, indptr), shape=(m, 3))
        self._solver = osqp.OSQP()
        self._solver.setup(
            self._P,
            np.zeros(3),
            A,
            self._l,
            self._u,
            verbose=False,
            eps_abs=self._eps_coarse,
            eps_rel=self._eps_coarse,
            eps_prim_inf=1e-7,
            eps_dual_inf=1e-7,
            max_iter=c.solver_max_iter,
            polishing=True,
            warm_starting=True,
            adaptive_rho=True,
        )
        self._ws = self._solver._solver  # the C workspace

    def _fill_fixed(self, v_now: float, dt: float) -> None:
        """Input-limit, steering and slack rows. For ihocbf the first variable is a, and v_next = v + a dt."""
        A, lo, up = self._A, self._l, self._u
        veh = self.vehicle
        A[:N_FIXED] = 0.0
        if self.p.mode == "ihocbf":
            # v_min <= v + a dt <= v_max and |a| <= a_max; steering on v_next: |omega| <= k (v + a dt).
            A[ROW_V, 0] = 1.0
            lo[ROW_V] = max((veh.v_min_mps - v_now) / dt, -veh.accel_max_mps2 * 4)
            up[ROW_V] = min((veh.v_max_mps - v_now) / dt, veh.accel_max_mps2 * 4)
            A[ROW_STEER_POS] = (-self.k_steer * dt, 1.0, 0.0)
            A[ROW_STEER_NEG] = (self.k_steer * dt, 1.0, 0.0)
            steer_off = self.k_steer * v_now
        else:
            A[ROW_V, 0] = 1.0
            lo[ROW_V], up[ROW_V] = veh.v_min_mps, veh.v_max_mps
            A[ROW_STEER_POS] = (-self.k_steer, 1.0, 0.0)
            A[ROW_STEER_NEG] = (self.k_steer, 1.0, 0.0)
            steer_off = 0.0
        A[ROW_W, 1] = 1.0
        lo[ROW_W], up[ROW_W] = -veh.omega_max_radps, veh.omega_max_radps
        # omega - k v <= 0 and omega + k v >= 0 (for reversing, v < 0, the cone flips; v_min >= 0 by default).
        lo[ROW_STEER_POS], up[ROW_STEER_POS] = -_INF, steer_off
        lo[ROW_STEER_NEG], up[ROW_STEER_NEG] = -steer_off, _INF
        A[ROW_SLACK, 2] = 1.0
        lo[ROW_SLACK] = 0.0
        up[ROW_SLACK] = _INF if self.use_clf else 0.0
        lo[ROW_CLF], up[ROW_CLF] = -_INF, _INF

    def qp_data(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The last assembled QP as dense arrays (P, q, A, l, u): min 1/2 z'Pz + q'z s.t. l <= Az <= u.
        Infinite bounds are +-1e30. For tests and the solver baseline; not used in the step."""
        return self._P_dense.copy(), self._q.copy(), self._A.copy(), self._l.copy(), self._u.copy()

    def active_circles(self, res: ControlResult) -> tuple[tuple[float, float], ...]:
        """Centres (x, y) of the circles whose barrier rows are active in ``res`` (the last step)."""
        idx = np.flatnonzero(res.active)
        return tuple((float(self._ox[i]), float(self._oy[i])) for i in idx)

    def _solve(self, qvec: np.ndarray, z_nom: np.ndarray) -> tuple[str, np.ndarray, int]:
        """Solve the assembled QP. Returns (status, z, OSQP iterations).

        1. If the unconstrained minimiser z_nom satisfies every row exactly it is the optimum: no solve.
        2. Otherwise OSQP (warm-started, moderate tolerance) with polishing: the KKT system of the active
           set is solved directly, which makes the rows hold to round-off.
        3. If polishing fails, OSQP again at the tight tolerance ``solver_eps``. The result is re-checked
           against every row; anything but "solved" within ``check_tolerance`` is reported as failure.
        """
        A, lo, up = self._A, self._l, self._u
        Az = A @ z_nom
        if (Az >= lo).all() and (Az <= up).all():
            return "solved", z_nom, 0
        ws = self._ws
        # The low-level workspace calls skip the wrapper's per-call copies (derivative cache, dict of info).
        ws.update_data_vec(q=qvec, l=lo, u=up)
        ws.update_data_mat(P_x=None, P_i=None, A_x=self._A_flat, A_i=None)
        _quiet_solve(ws)
        iters = int(ws.info.iter)
        status_val = ws.info.status_val
        if status_val == _OSQP_SOLVED and ws.info.status_polish == -1:
            # Polishing failed: finish with ADMM at the tight tolerance.
            self._solver.update_settings(eps_abs=self.p.solver_eps, eps_rel=self.p.solver_eps)
            _quiet_solve(ws)
            self._solver.update_settings(eps_abs=self._eps_coarse, eps_rel=self._eps_coarse)
            iters += int(ws.info.iter)
            status_val = ws.info.status_val
        if status_val != _OSQP_SOLVED:
            # A warm start from a very different active set can mislead OSQP's infeasibility test on these
            # thin feasible sets (near h = 0): retry once from a cold start at the tight tolerance.
            ws.warm_start(x=np.zeros(3), y=np.zeros(self.m))
            self._solver.update_settings(eps_abs=self.p.solver_eps, eps_rel=self.p.solver_eps)
            _quiet_solve(ws)
            self._solver.update_settings(eps_abs=self._eps_coarse, eps_rel=self._eps_coarse)
            iters += int(ws.info.iter)
            status_val = ws.info.status_val
        z = np.array(ws.solution.x)
        if status_val != _OSQP_SOLVED or not np.isfinite(z).all():
            return ("infeasible" if status_val in _OSQP_INFEASIBLE else "solver_failed"), z, iters
        Az = A @ z
        if np.maximum(lo - Az, Az - up).max() > self.p.check_tolerance:
            return "check_failed", z, iters
        return "solved", z, iters

    # ----------------------------------------------------------------------------------------------- step
    def step(self, obs: Observation, neighbours: list[Neighbour] = (), dt_s: float = 0.01) -> ControlResult:  # type: ignore[assignment]
        """Compute the safe input for the current observation. Never raises for numerical trouble: an
        infeasible or failed QP returns the stop fallback with a status."""
        t0 = time.perf_counter_ns()
        c = self.p
        x, y, th = obs.x_m, obs.y_m, obs.theta_rad
        car = self.car
        l_m = self.l_m
        px, py = B.lookahead_point(x, y, th, l_m)
        tk = self.track
        pr_car = tk.project(x, y) if self.mem.hint is None else tk.project_local(x, y, self.mem.hint)
        self.mem.hint = pr_car.index
        pr_ref = tk.project_local(px, py, pr_car.index) if l_m > 0 else pr_car
        v_ref = car.v_ref_mps
        kappa = pr_ref.curvature_1pm
        omega_ref = v_ref * kappa / max(1.0 - kappa * car.path_offset_m, 0.2)

        # ---- nominal input
        if not c.path_following:
            v_nom, w_nom = v_ref, 0.0
        elif c.mode == "clf_cbf":
            v_nom, w_nom = v_ref, (omega_ref if c.omega_nominal == "reference" else 0.0)
        elif c.follower == "stanley":
            v_nom = v_ref
            w_nom = stanley(
                self.track,
                x,
                y,
                th,
                pr_car.s_m,
                pr_car.lateral_m,
                v_ref,
                c.stanley_gain,
                self.vehicle.wheelbase_m,
                car.path_offset_m,
            )
        else:
            v_nom = v_ref
            w_nom = pure_pursuit(self.track, x, y, th, pr_car.s_m, v_ref, c.follower_lookahead_m, car.path_offset_m)
        w_max = self.vehicle.omega_max_radps
        w_nom = min(max(w_nom, -w_max), w_max)

        A, lo, up = self._A, self._l, self._u
        ihocbf = c.mode == "ihocbf"
        v_now = self.mem.v_prev if self.mem.steps > 0 else obs.v_mps
        if ihocbf:
            self._fill_fixed(v_now, dt_s)  # the speed rows depend on the integrated speed

        # ---- CLF row
        if self.use_clf:
            # Reference point: projection of the lookahead point on the car's reference line.
            hr = pr_ref.heading_rad
            xr = pr_ref.x_m - car.path_offset_m * math.sin(hr)
            yr = pr_ref.y_m + car.path_offset_m * math.cos(hr)
            err = B.tracking_errors(x, y, th, l_m, xr, yr, hr)
            row = B.clf_row(err, l_m, v_ref, omega_ref, c.q_x, c.q_y, c.q_theta, c.clf_eps)
            A[ROW_CLF] = (row.g_v, row.g_w, -1.0)
            up[ROW_CLF] = row.bound

        # ---- barrier rows: obstacles (fixed), neighbours, boundary points, in preallocated slots
        ox, oy, rr, ovx, ovy, kind = self._ox, self._oy, self._rr, self._ovx, self._ovy, self._kind
        n0 = self.n_obs
        nb = list(neighbours)[: self.n_nb]
        rel = c.car_barrier == "relative_velocity" and not ihocbf
        behind = self._behind
        behind[:] = False
        cth, sth = math.cos(th), math.sin(th)
        for j, nbj in enumerate(nb):
            ox[n0 + j], oy[n0 + j] = nbj.x_m, nbj.y_m
            ahead = (nbj.x_m - x) * cth + (nbj.y_m - y) * sth > 0.0
            # The relative-velocity term only for a car ahead: a car closing in from behind would otherwise
            # oblige this one to speed away (and make the QP infeasible when it cannot); the car behind
            # is responsible for that gap through its own row.
            if rel and ahead:
                ovx[n0 + j], ovy[n0 + j] = nbj.vx_mps, nbj.vy_mps
            else:
                ovx[n0 + j], ovy[n0 + j] = 0.0, 0.0
            behind[j] = not ahead
        k = n0 + len(nb)
        n_b = 0
        if self.n_bnd:
            # Each boundary segment's nearest point to the barrier point is a zero-radius obstacle.
            qx_, qy_ = (px, py) if not ihocbf else (x, y)
            bx, by, d2 = self.track.boundary_nearest(pr_car.index, c.sensing_radius_m + l_m, qx_, qy_)
            keep = np.flatnonzero(d2 < c.sensing_radius_m**2)
            if keep.size > self.n_bnd:
                keep = keep[np.argpartition(d2[keep], self.n_bnd - 1)[: self.n_bnd]]
            n_b = keep.size
            ox[k : k + n_b] = bx[keep]
            oy[k : k + n_b] = by[keep]
        kk = k + n_b
        s0 = N_FIXED
        if ihocbf:
            hr_rows = B.ihocbf_rows(x, y, th, v_now, ox[:kk], oy[:kk], rr[:kk], c.ihocbf_alpha1, c.ihocbf_alpha2)
            h = hr_rows.h
            A[s0 : s0 + kk, 0] = hr_rows.a_a
            A[s0 : s0 + kk, 1] = hr_rows.a_w
            lo[s0 : s0 + kk] = -hr_rows.rest
        else:
            br = B.point_barriers(x, y, th, l_m, ox[:kk], oy[:kk], rr[:kk], ovx[:kk], ovy[:kk])
            h = br.h
            A[s0 : s0 + kk, 0] = br.a_v
            A[s0 : s0 + kk, 1] = br.a_w
            lo[s0 : s0 + kk] = -(br.drift + B.class_k(br.h, c.alpha_p, c.alpha_q))
        # Unused slots and circles beyond the sensing radius stay inert (zero row, no lower bound).
        A[s0 + kk :] = 0.0
        lo[s0 + kk :] = -_INF
        if self.vehicle.v_min_mps >= 0.0 and behind[: len(nb)].any():
            # Driving forwards only, the centre moves along the heading, so |c - o| grows for any car
            # whose centre is behind: this car cannot close that gap, and the row is dropped.
            idx = s0 + n0 + np.flatnonzero(behind[: len(nb)])
            A[idx] = 0.0
            lo[idx] = -_INF
        if n0:
            far = h[:n0] > self._far_h
            if far.any():
                idx = s0 + np.flatnonzero(far)
                A[idx] = 0.0
                lo[idx] = -_INF
        kind = kind[:kk]
        k = kk

        # ---- cost
        if ihocbf:
            a_nom = c.ihocbf_accel_gain * (v_nom - v_now)
            qvec = np.array([-c.w_v * a_nom, -c.w_omega * w_nom, 0.0])
        else:
            qvec = np.array([-c.w_v * v_nom, -c.w_omega * w_nom, 0.0])
        self._q = qvec  # kept for inspection (tests, the cvxpy baseline of the benchmark)
        z_nom = np.array([qvec[0] / -c.w_v, w_nom, 0.0])
        status, zsol, iters = self._solve(qvec, z_nom)
        self.mem.steps += 1
        if status == "solved":
            u1, w, slack = float(zsol[0]), float(zsol[1]), max(float(zsol[2]), 0.0)
            v = v_now + u1 * dt_s if ihocbf else u1
            v = min(max(v, self.vehicle.v_min_mps), self.vehicle.v_max_mps)
            Az = A @ zsol
            live = lo[s0 : s0 + k] > -_INF
            margin = np.where(live, Az[s0 : s0 + k] - lo[s0 : s0 + k], np.inf)
            active = margin < 1e-7
            steer_act = abs(w) > 1e-9 and (
                up[ROW_STEER_POS] - Az[ROW_STEER_POS] < 1e-7 or Az[ROW_STEER_NEG] - lo[ROW_STEER_NEG] < 1e-7
            )
        else:
            self.mem.infeasible += 1
            v, w, slack = 0.0, 0.0, 0.0
            active = np.zeros(k, dtype=bool)
            margin = np.full(k, np.nan)
            steer_act = False
        self.mem.v_prev = v
        delta = steering_from_omega(v, w, self.vehicle.wheelbase_m, self.vehicle.delta_max_rad)
        elapsed_us = (time.perf_counter_ns() - t0) / 1000.0
        return ControlResult(
            v_mps=v,
            omega_radps=w,
            delta_rad=delta,
            v_nom_mps=v_nom,
            omega_nom_radps=w_nom,
            status=status,
            slack=slack,
            h=h,
            kinds=kind,
            active=active,
            cbf_margin=margin,
            steering_active=steer_act,
            solve_time_us=elapsed_us,
            iterations=iters,
            s_m=pr_car.s_m,
            lateral_m=pr_car.lateral_m - car.path_offset_m,
        )
