"""The safety controller of one car: every controller of the thesis on one QP assembly (no I/O).

The car cannot stop at once (speed lag, braking limit, steering lag: common.models). Its backup is to brake
at the declared limit with neutral steering, and the controller keeps the car in the set from which that
backup avoids every obstacle, boundary and car: each barrier is a distance barrier on the *braking path*
of the mode's barrier point (services.controller.braking), h(X) = dist(o, P(X))^2 - r^2 with X = (x, y,
theta, v, delta). h(X) >= 0 says: braking now keeps the body at least the margin away from o.

Decision variable z = (u1, omega, s): u1 is the speed command v_cmd (cbf, lookahead, clf_cbf) or the
acceleration a (ihocbf, v_cmd = v + a dt / beta_v); omega is the mean yaw rate over the step; s >= 0 the
CLF slack. Over one control period dt the car's response is affine in the commands (exact lags):

    v+ - v = beta_v (v_cmd - v),  mean speed  v_bar = v + mu_v (v_cmd - v),
    beta = 1 - e^(-dt/tau),  mu = 1 - (tau/dt) beta          (tau = 0: beta = mu = 1),

so each barrier's change over the step, linearised, is one row of the QP (the discrete-time CBF condition
h(X+) >= h(X) - dt alpha(h), alpha(h) = p sign(h) |h|^q, clipped so that h(X+) >= 0 when h(X) >= 0):

    (dh/dc . e) v_bar + dh/dtheta omega + dh/dv (v+ - v) / dt + dh/ddelta (delta+ - delta) / dt >= -alpha(h).

For an ideal car (no lag, unlimited braking) the braking path is the point itself and the row is the
thesis' a_v v + a_w omega + alpha(h) >= 0 exactly. The CLF row V' <= -eps V + s (clf_cbf), input limits,
steering limits |omega| <= v_bar tan(delta_bar limits) / L and the acceleration limits complete the QP:

    minimise 1/2 (u - u_nom)^T W (u - u_nom) + p_slack s^2,   W = diag(W_v, W_omega).

A solution is accepted only when the solver says "solved", every row re-checks to ``check_tolerance``, and
the exact (nonlinear) barrier values after the step, h(X+), computed with the car model, are >= 0 (or no
worse than now where h < 0), at every state the car reaches while it holds the command: one step on, and up
to its command hold (CarDynamics.command_hold_s, its watchdog: no newer command comes; see
step_kernels.hold_times). Otherwise the command is moved towards the backup until that holds; the backup
itself (brake, neutral steering) is returned when nothing else is verified. Because an accepted command
leaves the car in a state from which braking is verified safe, the backup is safe from every state the QP
accepted (up to the margin, which covers noise and the model's sampling).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple, cast

import numpy as np

from common.config import CarConfig, ControllerParams, VehicleParams
from common.geometry import Circle, Track
from common.models import CarDynamics, car_dynamics
from common.track import _PAD as TRACK_PAD
from services.controller import barriers as B
from services.controller import kernels as K
from services.controller import step_kernels as SK
from services.controller.plan import LateralPlan, plan_offsets, speed_profile, straight_plan
from services.controller.qp import QPSolver, make_solver
from services.controller.step_kernels import (  # noqa: F401  (the QP's row layout, re-exported)
    KIND_BOUNDARY,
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
)

KIND_NAMES = ("obstacle", "boundary", "car")  # of the row kinds KIND_OBSTACLE, KIND_BOUNDARY, KIND_CAR
_STATUS_CODE = {name: i for i, name in enumerate(SK.STATUS)}


class Observation(NamedTuple):
    """What the controller knows of its own car: pose, measured speed, and (if measured) steering angle.
    (Immutable; a named tuple because one is made for every step.)"""

    x_m: float
    y_m: float
    theta_rad: float
    v_mps: float = 0.0
    delta_rad: float | None = None


class Neighbour(NamedTuple):
    """Another car: position and velocity (m, m/s); its steering angle if known (for its braking path).
    (Immutable; a named tuple because one is made per car for every step.)"""

    x_m: float
    y_m: float
    vx_mps: float = 0.0
    vy_mps: float = 0.0
    delta_rad: float = 0.0
    theta_rad: float | None = None

    @property
    def speed_mps(self) -> float:
        return math.hypot(self.vx_mps, self.vy_mps)

    @property
    def heading_rad(self) -> float:
        if self.theta_rad is not None:
            return self.theta_rad
        return math.atan2(self.vy_mps, self.vx_mps) if self.speed_mps > 1e-9 else 0.0


@dataclass(slots=True)
class ControlResult:
    """Outcome of one controller step."""

    v_mps: float  # speed command
    omega_radps: float  # mean yaw rate the command gives over the step
    delta_rad: float  # steering command
    v_nom_mps: float
    omega_nom_radps: float
    status: str  # "solved" | "infeasible" | "solver_failed" | "check_failed" | "braking"
    slack: float
    h: np.ndarray  # (M,) barrier values of the rows in the QP (m^2)
    kinds: np.ndarray  # (M,) KIND_* of each row
    active: np.ndarray  # (M,) bool: row holds with equality (within 1e-7)
    cbf_margin: np.ndarray  # (M,) row value - bound at the solution; inf for inert rows
    steering_active: bool  # a steering-limit row is active
    solve_time_us: float  # the whole step
    iterations: int
    s_m: float  # arc length of the car's projection
    lateral_m: float  # signed distance of the car centre from its reference line (left +)
    backed_off: float = 1.0  # fraction of the QP's command kept after the nonlinear check (1 = all of it)
    stopping_distance_m: float = 0.0

    @property
    def stopped(self) -> bool:
        return self.status != "solved"

    @property
    def h_min(self) -> float:
        """The smallest barrier value (inf with no rows; NaN when one is, as numpy's min)."""
        hl = self.h.tolist()  # (a list's min: no numpy reduction for a dozen values)
        if not hl:
            return math.inf
        if math.isnan(sum(hl)):  # a NaN (or inf - inf): numpy decides, as before
            return float(self.h.min())
        return min(hl)


@dataclass
class _Memory:
    """What the controller carries between steps."""

    hint: int | None = None
    v_prev: float = 0.0
    delta: float = 0.0  # the car's steering angle, as the declared lag makes it follow the commands
    steps: int = 0
    infeasible: int = 0
    backed_off: int = 0
    last_x: np.ndarray | None = field(default=None)


def lag_factors(tau_s: float, dt_s: float) -> tuple[float, float]:
    """(beta, mu) of a first-order lag over dt: x+ - x = beta (cmd - x), mean - x = mu (cmd - x)."""
    if tau_s <= 0.0 or dt_s <= 0.0:
        return 1.0, 1.0
    beta = -math.expm1(-dt_s / tau_s)
    return beta, 1.0 - tau_s / dt_s * beta


class SafetyController:
    """CLF-CBF-QP safety controller for one car (see module docstring).

    ``obstacles`` are static circles; neighbours are passed to :meth:`step`. ``max_neighbours`` fixes the
    number of car rows in the QP. ``dynamics`` is the car as declared (default: from ``vehicle`` alone).
    ``plans``: a memo shared by controllers on the same track, so that cars whose plan and speed profile
    depend on the same numbers compute them once (keyed by every number they depend on; read-only arrays).
    """

    def __init__(
        self,
        track: Track,
        car: CarConfig,
        vehicle: VehicleParams,
        params: ControllerParams,
        obstacles: list[Circle],
        max_neighbours: int = 0,
        dynamics: CarDynamics | None = None,
        plans: dict[tuple[Any, ...], Any] | None = None,
    ) -> None:
        self.track = track
        self.car = car
        self.vehicle = vehicle
        self.p = params
        c = params
        dyn = dynamics if dynamics is not None else car_dynamics(vehicle)
        self.car_dyn = dyn  # what the car does (used to track its steering angle)
        self.dyn = dyn.as_ideal() if c.model == "ideal" else dyn  # what the barriers assume
        self.l_m = 0.0 if c.mode in ("cbf", "ihocbf") else c.lookahead_m
        infl = self.l_m if c.lookahead_inflation else 0.0
        body = vehicle.body_radius_m
        self.obs_xy = np.array([[o.x_m, o.y_m] for o in obstacles], dtype=float).reshape(-1, 2)
        self.obs_r = np.array([o.radius_m + body + c.margin_m + infl for o in obstacles], dtype=float)
        self.obs_r_centre = np.array([o.radius_m + body + c.margin_m for o in obstacles], dtype=float)
        self.r_boundary = body + c.margin_m + infl
        self.r_car = 2 * body + c.margin_m + infl
        self.n_obs = len(obstacles)
        self.n_nb = max_neighbours
        self.n_bnd = c.max_boundary_rows
        self.ihocbf = c.mode == "ihocbf"
        # ihocbf keeps the thesis' integral HOCBF rows (centre point, eq. 4.3) for obstacles and boundaries and
        # adds their braking rows when the car cannot stop at once; cars always get the braking pair rows
        # (whose pairwise rule is sound, see _car_rows). The other modes have braking rows only.
        self.braking_static = not (self.ihocbf and self.dyn.ideal)
        self.n_static = (self.n_obs + self.n_bnd) if self.braking_static else 0
        self.n_hocbf = (self.n_obs + self.n_bnd) if self.ihocbf else 0
        self.m_barrier = self.n_static + self.n_nb + self.n_hocbf
        self.m = N_FIXED + self.m_barrier
        self.use_clf = c.mode == "clf_cbf" and c.path_following
        self._boundary_vertices(track)
        memo: dict[tuple[Any, ...], Any] = {} if plans is None else plans
        obs_key = tuple((o.x_m, o.y_m, o.radius_m) for o in obstacles)
        # (the track's identity: the memo's user keeps the track alive while the memo is)
        plan_key = ("plan", id(track), obs_key, car.path_offset_m, body, c.margin_m, infl, c.avoidance,
                    c.path_following)  # fmt: skip
        if plan_key not in memo:
            memo[plan_key] = self._make_plan(obstacles)
        self.plan = memo[plan_key]
        profile_key = ("profile", plan_key, self.dyn, self.r_boundary, self.l_m, vehicle.v_max_mps, c.alpha_p,
                       c.alpha_q, tuple(self.obs_r))  # fmt: skip
        if profile_key not in memo:
            memo[profile_key] = self._make_profile()
        self.v_profile = memo[profile_key]
        self.mem = _Memory()
        # The compiled step's constants and buffers (services.controller.step_kernels: layouts P_*, I_*, C_*,
        # S_*, PA_*, R_*). The QP's arrays are views of them, so qp_data() and the solver see what it built.
        self._init_step_buffers(track, c)

    def _init_step_buffers(self, track: Track, c: ControllerParams) -> None:
        veh, dyn = self.vehicle, self.dyn
        ns = K.N_SAMPLES
        mb = max(self.m_barrier, 1)
        self._P = np.diag([c.w_v, c.w_omega, 2.0 * c.p_slack if self.use_clf else 1.0])
        self._p_diag = np.ascontiguousarray(np.diagonal(self._P))
        self.solver: QPSolver = make_solver(c.solver, self._P, self.m, c)
        prm = np.zeros(SK.N_PRM)
        prm[: SK.P_L_DYN + 1] = (
            veh.v_min_mps,
            veh.v_max_mps,
            veh.delta_max_rad,
            dyn.steer_quantization_rad,
            dyn.speed_lag_s,
            dyn.steer_lag_s,
            dyn.accel_max_mps2,
            dyn.brake_max_mps2,
            dyn.wheelbase_m,
        )
        self._dynvec = prm[: SK.P_L_DYN + 1]  # the barrier model's car, as K.after_step takes it
        named = {
            SK.P_L: veh.wheelbase_m,
            SK.P_OMEGA_MAX: veh.omega_max_radps,
            SK.P_TAU_D_CAR: self.car_dyn.steer_lag_s,
            SK.P_L_M: self.l_m,
            SK.P_V_REF: self.car.v_ref_mps,
            SK.P_ALPHA_P: c.alpha_p,
            SK.P_ALPHA_Q: c.alpha_q,
            SK.P_W_V: c.w_v,
            SK.P_W_OMEGA: c.w_omega,
            SK.P_P_DIAG0: self._p_diag[0],
            SK.P_P_DIAG1: self._p_diag[1],
            SK.P_P_DIAG2: self._p_diag[2],
            SK.P_CHECK_TOL: c.check_tolerance,
            SK.P_SENSING: c.sensing_radius_m,
            SK.P_R_BOUNDARY: self.r_boundary,
            SK.P_R_CAR: self.r_car,
            SK.P_BV_SPACING: self._bv_spacing,
            SK.P_BV_DS: self._bv_ds,
            SK.P_Q_X: c.q_x,
            SK.P_Q_Y: c.q_y,
            SK.P_Q_TH: c.q_theta,
            SK.P_CLF_EPS: c.clf_eps,
            SK.P_FOLLOW_LA: c.follower_lookahead_m,
            SK.P_STANLEY: c.stanley_gain,
            SK.P_IHOCBF_GAIN: c.ihocbf_accel_gain,
            SK.P_BODY: veh.body_radius_m,
            SK.P_TRACK_LEN: track.length_m,
            SK.P_PLAN_DS: self.plan.ds_m,
            SK.P_PLAN_LEN: self.plan.length_m,
            SK.P_HOLD: dyn.command_hold_s,
        }
        for i, value in named.items():
            prm[i] = value
        ip = np.zeros(SK.N_IPRM, dtype=np.int64)
        modes = {"clf_cbf": SK.MODE_CLF_CBF, "cbf": SK.MODE_CBF, "lookahead": SK.MODE_LOOKAHEAD}
        for i, value in {
            SK.I_MODE: modes.get(c.mode, SK.MODE_IHOCBF),
            SK.I_STANLEY: c.follower == "stanley",
            SK.I_PATH_FOLLOWING: c.path_following,
            SK.I_OMEGA_REF: c.omega_nominal == "reference",
            SK.I_USE_CLF: self.use_clf,
            SK.I_BRAKING_STATIC: self.braking_static,
            SK.I_PROFILE: self.v_profile is not None,
            SK.I_CBF_CURV: c.mode == "cbf" and c.path_following and not dyn.ideal,
            SK.I_REL: c.car_barrier == "relative_velocity",
            SK.I_IDEAL: dyn.ideal,
            SK.I_N_BND: self.n_bnd,
            SK.I_N_NB: self.n_nb,
            SK.I_BV_STRIDE: self._bv_stride,
            SK.I_NBV: self._nbv,
            SK.I_SOLVER: c.solver == "active_set",  # solved inside the compiled step (never stage 1)
        }.items():
            ip[i] = int(value)
        cen = track._centre  # type: ignore[attr-defined]
        sl = slice(TRACK_PAD, TRACK_PAD + track.n)  # the centre polyline is padded for windowed searches
        pl = self.plan
        prof = self.v_profile if self.v_profile is not None else np.zeros(track.n)
        cols: tuple[np.ndarray, ...] = (cen.ax[sl], cen.ay[sl], cen.abx[sl], cen.aby[sl], cen.inv_l2[sl], track.s)
        cols += (pl.x_m, pl.y_m, pl.heading_rad, pl.curvature_1pm, pl.offset_m, prof)
        if any(a.shape != (track.n,) for a in cols):
            raise ValueError("the plan and its speed profile must have one value per centreline station")
        self._st = np.ascontiguousarray(np.stack(cols))
        self._bv = np.ascontiguousarray(np.stack((self._bv_left, self._bv_right)))
        self._obs = np.ascontiguousarray(self.obs_xy)
        self._obs_r = np.ascontiguousarray(self.obs_r)
        self._paths = np.zeros((SK.N_PATHS + 2 * self.n_nb, ns, 2))
        self._pc, self._pcv, self._pcd = (self._paths[i] for i in (SK.PA_PC, SK.PA_PCV, SK.PA_PCD))
        self._w, self._wth, self._wv, self._wd = (self._paths[i] for i in (SK.PA_W, SK.PA_WTH, SK.PA_WV, SK.PA_WD))
        m_circ = self.n_obs + 2 * (2 * self._nbv // 2 + 1) + 2
        self._work = np.zeros((5, m_circ))
        self._ibuf = np.zeros((2, m_circ), dtype=np.int64)
        self._A = np.zeros((self.m, 3))
        self._bnd = np.zeros((2, self.m))
        self._l, self._u = self._bnd[0], self._bnd[1]
        self._rows = np.zeros((SK.N_ROWS, mb))
        self._cx, self._cy = self._rows[SK.R_CX], self._rows[SK.R_CY]  # circle centres of the rows
        self._kind = np.zeros(mb, dtype=np.int8)
        self._act = np.zeros(mb, dtype=np.bool_)
        self._ctx = np.zeros(SK.C_CARS + SK.C_PER_CAR * max(self.n_nb, 1))
        self._q = self._ctx[SK.C_Q : SK.C_Q + 3]
        self._z_nom = self._ctx[SK.C_Z_NOM : SK.C_Z_NOM + 3]
        self._nbs = np.zeros((max(self.n_nb, 1), 6))  # (x, y, vx, vy, delta, theta or NaN) per neighbour
        self._nbs_flat = self._nbs.reshape(-1)
        self._prm, self._ip = prm, ip
        # The kernels' leading arguments (typed loosely: star-arguments of the compiled functions).
        self._args_fast: tuple[Any, ...] = (
            prm,
            ip,
            self._st,
            self._bv,
            self._obs,
            self._obs_r,
            self._paths,
            self._work,
            self._ibuf,
        )
        self._args_fast += (self._A, self._bnd, self._rows, self._kind, self._act, self._ctx)
        self._args_rest: tuple[Any, ...] = (
            prm,
            ip,
            self._bv,
            self._obs,
            self._obs_r,
            self._paths,
            self._work,
            self._A,
            self._bnd,
        )
        self._args_rest += (self._rows, self._kind, self._act, self._ctx)
        self._sensing = c.sensing_radius_m
        self._kdyn = (dyn.brake_max_mps2, dyn.speed_lag_s, dyn.steer_lag_s, dyn.wheelbase_m)
        # car_rows' reach beyond the two stopping distances (m), and the stopping distance it uses (in Python)
        self._car_reach_m = prm[SK.P_R_CAR] + prm[SK.P_SENSING] + prm[SK.P_L_M] + 0.05
        self._stop_args = (float(prm[SK.P_B_MAX]), float(prm[SK.P_TAU_V]))

    # ------------------------------------------------------------------------------------------- setup
    def _boundary_vertices(self, track: Track) -> None:
        """Boundary vertices as zero-radius circles, padded for windows that wrap round the start. A vertex
        circle of radius sqrt(r^2 + (l/2)^2), l the largest vertex spacing, keeps the whole boundary segment
        between two vertices at least r away (the worst point of the segment is its middle)."""
        k = max(track.boundary_stride, 1)
        left, right = track.left[::k], track.right[::k]
        self._nbv = len(left)
        spacing = max(
            float(np.max(np.hypot(*(np.roll(left, -1, axis=0) - left).T))),
            float(np.max(np.hypot(*(np.roll(right, -1, axis=0) - right).T))),
        )
        self._bv_stride = k
        self._bv_spacing = spacing
        pad = self._nbv
        idx = np.arange(-pad, 2 * pad) % self._nbv
        self._bv_left = left[idx]
        self._bv_right = right[idx]
        self._bv_ds = track.length_m / self._nbv

    def _make_plan(self, obstacles: list[Circle]) -> LateralPlan:
        c = self.p
        veh = self.vehicle
        infl = self.l_m if c.lookahead_inflation else 0.0
        # The reference keeps the barrier point's boundary radius plus 3 cm from either edge.
        keep = veh.body_radius_m + c.margin_m + infl + 0.03
        if c.avoidance == "plan" and c.path_following and obstacles:
            return plan_offsets(
                self.track, obstacles, self.car.path_offset_m, veh.body_radius_m + c.margin_m + infl, keep
            )
        return straight_plan(self.track, self.car.path_offset_m)

    def _make_profile(self) -> np.ndarray | None:
        """Per-station speed limit of the plan: braking straight ahead from the reference line stays clear
        (services.controller.plan.speed_profile). None when the barriers assume an ideal car."""
        c = self.p
        if c.avoidance != "plan" or not c.path_following or self.dyn.ideal:
            return None
        circles = [(float(x), float(y), float(r) + 0.005) for (x, y), r in zip(self.obs_xy, self.obs_r, strict=True)]
        return speed_profile(
            self.plan,
            self.track,
            circles,
            self.r_boundary,
            self.l_m,
            self.dyn,
            self.vehicle.v_max_mps,
            c.alpha_p,
            c.alpha_q,
        )

    def qp_data(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The last assembled QP as dense arrays (P, q, A, l, u): min 1/2 z'Pz + q'z s.t. l <= Az <= u.
        Infinite bounds are +-1e30. For tests and the solver baseline; not used in the step."""
        return self._P.copy(), self._q.copy(), self._A.copy(), self._l.copy(), self._u.copy()

    def car_rows_reach_m(self, v_mps: float) -> Callable[[float], float]:
        """How far (m) another car at speed v_j may be from this car at speed ``v_mps`` for :meth:`step` to
        give it a row: car_rows (services.controller.step_kernels) drops a car farther than
        D + D_j + r_car + sensing + l_m + 0.05 m, D and D_j the stopping distances of the two, so leaving such
        a car out of the neighbours passed changes nothing. Returns v_j -> that distance, with car_rows' own
        stopping distance (the braking path's length it uses is the same number up to rounding: + 1e-6 m)."""
        b, tau = self._stop_args
        stop = SK.stop_distance.py_func
        own_m = stop(v_mps, b, tau) + self._car_reach_m + 1e-6
        return lambda v_j: own_m + stop(abs(v_j), b, tau)

    def active_circles(self, res: ControlResult) -> tuple[tuple[float, float], ...]:
        """Centres (x, y) of the circles whose barrier rows are active in ``res`` (the last step)."""
        # (on lists: numpy scalars one by one cost several times as much, and this runs on most commands)
        act = res.active
        return tuple(zip(self._cx[: act.size][act].tolist(), self._cy[: act.size][act].tolist(), strict=True))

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
        sag, D = K.braking_path(v, delta, l_m, b, tau, tau_d, L, sens, K.GRID, self._pc, self._pcv, self._pcd)
        if not sens:
            self._pcv[:] = 0.0
            self._pcd[:] = 0.0
        K.to_world(self._pc, self._pcv, self._pcd, x, y, th, self._w, self._wth, self._wv, self._wd)
        return self._w, self._wth, self._wv, self._wd, sag, D

    def barrier_values(self, x: float, y: float, th: float, v: float, delta: float) -> np.ndarray:
        """Every obstacle's and nearby boundary vertex's barrier h (m^2) for the car at (x, y, th) with speed
        v and steering angle delta: all >= 0 means braking from there is safe by this controller's model."""
        pr = self.track.project(x, y)
        P, dth, dv, dd, sag, D = self._path(x, y, th, v, delta, self.l_m)
        left, right = self._window(pr.index, D + self._sensing + self.l_m + 0.1)
        K.static_rows(
            P, dth, dv, dd, 1.0, 0.0, self._obs, self.obs_r + sag, left, right, self._r_boundary(sag), 0.0, 0,
            self._work, self._ibuf[0], self._ibuf[1], np.empty((self._work.shape[1], 2)),
        )  # fmt: skip
        return self._work[0, : self.n_obs + left.shape[0] + right.shape[0]].copy()

    def _r_boundary(self, sag: float) -> float:
        """Radius of a boundary vertex circle: sqrt((r + sag)^2 + (l/2)^2), l the vertex spacing, keeps the
        whole boundary segment between two vertices at least r + sag away (its worst point is the middle)."""
        return math.sqrt((self.r_boundary + sag) ** 2 + (self._bv_spacing / 2) ** 2)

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
        """Compute the safe command for the current observation (services.controller.step_kernels computes it;
        see the module docstring for what and why). Never raises for numerical trouble: an infeasible or failed
        QP returns the backup (brake, neutral steering) with a status."""
        t0 = time.perf_counter_ns()
        mem = self.mem
        delta = obs.delta_rad if obs.delta_rad is not None else mem.delta
        flat: list[float] = []  # the neighbours' rows of self._nbs, written by one numpy call
        nbs = list(neighbours)[: self.n_nb]
        for nb in nbs:
            # (x, y, vx, vy, delta, theta): a Neighbour's fields in order, theta NaN when unknown
            flat += (*nb[:5], math.nan) if nb[5] is None else cast("tuple[float, ...]", nb)
        k = len(nbs)
        if k:
            self._nbs_flat[: 6 * k] = flat
        hint = -1 if mem.hint is None else mem.hint
        out = SK.step_fast(  # type: ignore[call-arg]
            *self._args_fast, self._nbs, k, hint, obs.x_m, obs.y_m, obs.theta_rad, obs.v_mps, delta, dt_s
        )
        if out[0] == 0:  # ihocbf: the thesis' rows, then the cost and the easy QPs
            self._add_hocbf_rows(obs.x_m, obs.y_m, obs.theta_rad, max(obs.v_mps, 0.0))
            out = SK.step_easy(*self._args_rest)
        if out[0] == 1:  # no closed-form optimum: the solver
            status, z, iters = self.solver.solve(
                self._P, self._q, self._A, self._l, self._u, self._z_nom, self.p.check_tolerance
            )
            out = SK.step_finish(*self._args_rest, _STATUS_CODE[status], z, iters)  # type: ignore[call-arg]
        _, code, v_cmd, w, d_cmd, backed_step, backed, slack, steer_act, iters = out
        ctx = self._ctx[: SK.C_Q].tolist()
        m = int(ctx[SK.C_M_ROWS])
        mem.hint = int(ctx[SK.C_HINT])
        mem.steps += 1
        mem.infeasible += code != SK.SOLVED
        mem.backed_off += backed_step
        # The car's steering angle follows the command through the car's own lag.
        tau = self.car_dyn.steer_lag_s
        dt = max(dt_s, 1e-4)
        mem.delta = d_cmd + (delta - d_cmd) * (math.exp(-dt / tau) if tau > 0 else 0.0)
        mem.v_prev = v_cmd
        rows = self._rows
        elapsed_us = (time.perf_counter_ns() - t0) / 1000.0
        return ControlResult(
            v_cmd,
            w,
            d_cmd,
            ctx[SK.C_V_NOM],
            ctx[SK.C_W_NOM],
            SK.STATUS[code],
            slack,
            rows[SK.R_H, :m].copy(),
            self._kind[:m].copy(),
            self._act[:m].copy(),
            rows[SK.R_MARGIN, :m].copy(),
            steer_act,
            elapsed_us,
            iters,
            ctx[SK.C_S_CAR],
            ctx[SK.C_LAT],
            backed,
            ctx[SK.C_D],
        )

    def _add_hocbf_rows(self, x: float, y: float, th: float, v: float) -> None:
        """The thesis' iHOCBF rows (eq. 4.3) after the braking rows step_fast built: psi_2 = a_a a + a_w omega +
        rest >= 0 with a = u1 (c0 = v, c1 = dt / beta_v keep v_cmd exact)."""
        ctx = self._ctx
        m_rows = int(ctx[SK.C_N_R])
        hh, aa, aw, rest, hx, hy = self._hocbf_rows(x, y, th, v, int(ctx[SK.C_HINT]), m_rows)
        n_h = min(hh.size, self.m_barrier - m_rows)
        i0 = N_FIXED + m_rows
        A, lo = self._A, self._l
        A[i0 : i0 + n_h, 0] = aa[:n_h]
        A[i0 : i0 + n_h, 1] = aw[:n_h]
        lo[i0 : i0 + n_h] = -rest[:n_h]
        sl = slice(m_rows, m_rows + n_h)
        self._kind[sl] = KIND_OBSTACLE
        self._cx[sl], self._cy[sl] = hx[:n_h], hy[:n_h]
        self._rows[SK.R_H, sl] = hh[:n_h]
        ctx[SK.C_M_ROWS] = m_rows + n_h
