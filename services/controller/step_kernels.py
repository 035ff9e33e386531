"""The controller step compiled: from the observation to the command in one call (numba, cached on disk).

services.controller.core says what the step computes and why the command is safe; this module is that
computation without the interpreter between its pieces. :func:`step_fast` computes the nominal input, the
fixed rows (speed box, steering limits, CLF, curvature), the barrier rows on the braking path (obstacles,
boundary vertices, other cars), the closed-form QPs, the row margins and the check after the step on
buffers allocated once per controller (:class:`services.controller.core.SafetyController`). The QPs without
a closed-form optimum are solved here too with ``controller.solver = "active_set"`` (the compiled dual
active-set method of services.controller.qp_kernel); with DAQP or OSQP they go to the Python solver and
:func:`step_finish` completes the step from its solution. The thesis' iHOCBF rows of the ihocbf mode stay in
Python (added between :func:`step_fast` and :func:`step_easy`). The pieces are the kernels of
services.controller.kernels, each tested against its numpy reference (tests/test_kernels.py); the Python
orchestration this replaced is kept as the reference of tests/test_step_equivalence.py, and the two agree
to 1e-9 on closed-loop and random states.

Units: metres, seconds, radians; barrier values in m^2. Buffers and their layouts are the ``P_*``, ``I_*``,
``C_*`` and path indices below, filled by SafetyController.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from common import kernel_cache
from services.controller import kernels as K
from services.controller import qp_kernel as QK

kernel_cache.configure()  # before the decorators: this version's cache directory (common.kernel_cache)

INF = 1e30  # "no bound" for the solvers

# Fixed rows before the barrier rows (services.controller.core).
ROW_V, ROW_W, ROW_STEER_POS, ROW_STEER_NEG, ROW_SLACK, ROW_CLF, ROW_CURV = range(7)
N_FIXED = 7

V_FLOOR = 0.05  # m/s: speed below which steering is linearised as at this speed
VERIFY_TOL = 1e-6  # m^2: round-off allowed in the nonlinear check of h(X+)
LAMBDAS = (1.0, 0.5, 0.25, 0.1, 0.0)  # fractions of the QP command tried, towards the backup
EPS_CLAIM = 2.0  # body radii: a car this far ahead along the track is a leader whose braking is credited
EPS_PROMISE = 1.0  # body radii: a car this far behind is a follower this car promises not to close on
MAX_HOLD_CHECKS = 8  # states checked along the car's command hold
HOLD_SPACING_S = 0.025  # s: the closest those states are (beyond the first, one step on)

MODE_CLF_CBF, MODE_CBF, MODE_LOOKAHEAD, MODE_IHOCBF = range(4)
STATUS = ("solved", "infeasible", "solver_failed", "check_failed", "braking")  # the first four: qp_kernel's
SOLVED, INFEASIBLE, SOLVER_FAILED, CHECK_FAILED, BRAKING = range(5)
KIND_OBSTACLE, KIND_BOUNDARY, KIND_CAR = range(3)

# prm: the controller's constant numbers. The first nine are the barrier model's car as K.after_step takes
# it (v_min, v_max, delta_max, quantization, tau_v, tau_delta, a_max, b_max, wheelbase).
(
    P_V_MIN, P_V_MAX, P_DELTA_MAX, P_QUANT, P_TAU_V, P_TAU_D, P_A_MAX, P_B_MAX, P_L_DYN,
    P_L,  # the vehicle's wheelbase (steering <-> yaw rate)
    P_OMEGA_MAX, P_TAU_D_CAR, P_L_M, P_V_REF, P_ALPHA_P, P_ALPHA_Q, P_W_V, P_W_OMEGA, P_P_DIAG0, P_P_DIAG1,
    P_P_DIAG2, P_CHECK_TOL, P_SENSING, P_R_BOUNDARY, P_R_CAR, P_BV_SPACING, P_BV_DS, P_Q_X, P_Q_Y, P_Q_TH,
    P_CLF_EPS, P_FOLLOW_LA, P_STANLEY, P_IHOCBF_GAIN, P_BODY, P_TRACK_LEN, P_PLAN_DS, P_PLAN_LEN,
    P_HOLD,  # the barrier model's command hold (s): the longest the car applies one command
    N_PRM,
) = range(40)  # fmt: skip
# iprm: the controller's constant integers and switches; I_SOLVER: 1 solves the QPs without a closed form here
# (qp_kernel.solve_qp, controller.solver = "active_set"), 0 leaves them to the Python solver (stage 1).
(
    I_MODE, I_STANLEY, I_PATH_FOLLOWING, I_OMEGA_REF, I_USE_CLF, I_BRAKING_STATIC, I_PROFILE, I_CBF_CURV,
    I_REL, I_IDEAL, I_N_BND, I_N_NB, I_BV_STRIDE, I_NBV, I_SOLVER, N_IPRM,
) = range(16)  # fmt: skip
# ctx: what step_fast leaves for step_easy / step_finish, then q, z_nom, z (3 each), then C_PER_CAR numbers per
# car row: h, radius, promise (1: a leader's row), tail (1: the other car is a leader ahead whose braking path
# from now is kept for the check over the hold) and that path's horizon (s).
(
    C_X, C_Y, C_TH, C_V, C_DELTA, C_DT, C_MU_V, C_MU_D, C_C0, C_C1, C_V_NOM, C_W_NOM, C_SAG, C_D, C_R_B,
    C_WIN_LO, C_WIN_N, C_N_S, C_N_R, C_M_ROWS, C_N_CARS, C_S_CAR, C_LAT, C_HINT, C_Q, C_Z_NOM, C_Z,
) = (*range(24), 24, 27, 30)  # fmt: skip
C_CARS = 33
C_PER_CAR = 5
# Stations (12, N): the centreline's segments (ax, ay, abx, aby, 1/|ab|^2, s), then the plan's reference
# line (x, y, heading, curvature, offset) and the speed profile.
S_AX, S_AY, S_ABX, S_ABY, S_INV, S_S, S_PX, S_PY, S_PH, S_PK, S_POFF, S_PROF = range(12)
# Paths (N_PATHS + 2 n_nb, N_SAMPLES, 2): the braking path in the car frame and its derivatives, in the world
# frame and its derivatives, the path after the step, scratch, then one per car row (its predicted path),
# then one per car row (a leader's braking path from now, for the check over the hold).
PA_PC, PA_PCV, PA_PCD, PA_W, PA_WTH, PA_WV, PA_WD, PA_W1, PA_PC1, N_PATHS = range(10)
# Rows (12, max(M, 1)): per barrier row h, margin, circle centre (cx, cy), then the assembly's scratch:
# the gradient (g_e, g_th, g_v, g_d), share, shift and the promise bound.
R_H, R_MARGIN, R_CX, R_CY, R_G, R_SHARE, R_SHIFT, R_PBOUND = 0, 1, 2, 3, 4, 8, 9, 10
N_ROWS = 11


@njit(cache=True)
def lag_factors(tau_s: float, dt_s: float) -> tuple[float, float]:
    """(beta, mu) of a first-order lag over dt: x+ - x = beta (cmd - x), mean - x = mu (cmd - x),
    beta = 1 - e^(-dt/tau), mu = 1 - (tau/dt) beta (tau = 0: beta = mu = 1)."""
    if tau_s <= 0.0 or dt_s <= 0.0:
        return 1.0, 1.0
    beta = -math.expm1(-dt_s / tau_s)
    return beta, 1.0 - tau_s / dt_s * beta


@njit(cache=True)
def stop_distance(v: float, b: float, tau: float) -> float:
    """common.models.stopping_distance: D = v tau for v <= b tau, else (v^2 - (b tau)^2) / (2 b) + b tau^2 (m)."""
    v = max(v, 0.0)
    if math.isinf(b):
        return v * tau
    knee = b * tau
    if v <= knee:
        return v * tau
    return (v * v - knee * knee) / (2.0 * b) + knee * tau


@njit(cache=True)
def _on_segment(st: np.ndarray, length: float, i: int, x: float, y: float) -> tuple[int, float, float]:
    """common.track.Track._projection_on: (segment, arc length, signed lateral offset) of (x, y) on segment i."""
    ax, ay, abx, aby, inv = st[S_AX, i], st[S_AY, i], st[S_ABX, i], st[S_ABY, i], st[S_INV, i]
    t = ((x - ax) * abx + (y - ay) * aby) * inv
    t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
    px, py = ax + t * abx, ay + t * aby
    seg_len = math.sqrt(1.0 / inv)
    lat = (abx * (y - py) - aby * (x - px)) / seg_len
    return i, (st[S_S, i] + t * seg_len) % length, lat


@njit(cache=True)
def project(st: np.ndarray, length: float, x: float, y: float, hint: int) -> tuple[int, float, float]:
    """Nearest centreline point (SafetyController._project): the walk from ``hint`` (K.project_walk), else the
    first nearest segment within 96 of the hint (common.track.Track.project with a window), or of all
    segments when there is no hint (hint < 0)."""
    n = st.shape[1]
    if hint >= 0:
        i, s_m, lat = K.project_walk(st[S_AX], st[S_AY], st[S_ABX], st[S_ABY], st[S_INV], st[S_S], length, x, y,
                                     hint, 96)  # fmt: skip
        if i >= 0:
            return i, s_m, lat
        lo, cnt = hint % n - 96, 2 * 96 + 1
    else:
        lo, cnt = 0, n
    best = np.inf
    bi = 0
    for k in range(cnt):
        j = (lo + k) % n
        t = ((x - st[S_AX, j]) * st[S_ABX, j] + (y - st[S_AY, j]) * st[S_ABY, j]) * st[S_INV, j]
        t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
        dx = st[S_AX, j] + t * st[S_ABX, j] - x
        dy = st[S_AY, j] + t * st[S_ABY, j] - y
        d2 = dx * dx + dy * dy
        if d2 < best:
            best = d2
            bi = j
    return _on_segment(st, length, bi, x, y)


@njit(cache=True)
def _plan_index(prm: np.ndarray, n: int, s_m: float) -> int:
    """LateralPlan.index: the station of arc length s."""
    return int((s_m % prm[P_PLAN_LEN]) / prm[P_PLAN_DS]) % n


@njit(cache=True)
def _plan_offset(st: np.ndarray, prm: np.ndarray, s_m: float) -> float:
    """LateralPlan.offset_at: n_ref(s), linearly interpolated (m)."""
    n = st.shape[1]
    u = (s_m % prm[P_PLAN_LEN]) / prm[P_PLAN_DS]
    i = int(u) % n
    j = (i + 1) % n
    f = u - int(u)
    return (1 - f) * st[S_POFF, i] + f * st[S_POFF, j]


@njit(cache=True)
def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


@njit(cache=True)
def nominal(st: np.ndarray, prm: np.ndarray, ip: np.ndarray, x: float, y: float, th: float, v: float, s_car: float,
            lat_car: float, s_ref: float) -> tuple[float, float, float]:  # fmt: skip
    """(v_go, v_nom, omega_nom): the reference speed capped by the plan's profile over the next 2 tau_v v of
    track (SafetyController._profile_ahead), and the nominal input of the mode: (v_ref, 0) without path
    following; the plan's curvature times v_go (clf_cbf); Stanley or pure pursuit on the plan otherwise
    (services.controller.nominal), omega clipped to +-omega_max."""
    n = st.shape[1]
    v_ref = prm[P_V_REF]
    v_go = v_ref
    if ip[I_PROFILE]:
        i = _plan_index(prm, n, s_car)
        w = 1 + int(2.0 * prm[P_TAU_V] * v / prm[P_PLAN_DS])
        ahead = K.window_min(st[S_PROF], i, w) if w > 1 else st[S_PROF, i % n]
        v_go = min(v_ref, ahead)
    pl_len, pl_ds = prm[P_PLAN_LEN], prm[P_PLAN_DS]
    if not ip[I_PATH_FOLLOWING]:
        v_nom, w_nom = v_ref, 0.0
    elif ip[I_MODE] == MODE_CLF_CBF:
        v_nom = v_go
        w_nom = v_go * st[S_PK, _plan_index(prm, n, s_ref)] if ip[I_OMEGA_REF] else 0.0
    elif ip[I_STANLEY]:
        v_nom = v_go
        hp = K.plan_point(st[S_PX], st[S_PY], st[S_PH], pl_ds, pl_len, s_car)[2]
        e = lat_car - _plan_offset(st, prm, s_car)
        d = -_wrap(th - hp) - math.atan2(prm[P_STANLEY] * e, max(v_go, 1e-3))
        d = max(min(d, 1.2), -1.2)
        w_nom = v_go * math.tan(d) / prm[P_L]
    else:
        v_nom = v_go
        tx, ty, _ = K.plan_point(st[S_PX], st[S_PY], st[S_PH], pl_ds, pl_len, s_car + prm[P_FOLLOW_LA])
        alpha = math.atan2(ty - y, tx - x) - th
        ld = max(math.hypot(tx - x, ty - y), 1e-6)
        w_nom = 2.0 * v_go * math.sin(alpha) / ld
    w_max = prm[P_OMEGA_MAX]
    return v_go, v_nom, min(max(w_nom, -w_max), w_max)


@njit(cache=True)
def _brake_change(prm: np.ndarray, v: float, delta: float, dt: float, out: np.ndarray) -> None:
    """(change of position along the heading, of heading, of speed, of steering) over dt under the backup."""
    v1, dist = K._speed_response(v, 0.0, dt, prm[P_TAU_V], prm[P_A_MAX], prm[P_B_MAX])
    tau_d = prm[P_TAU_D]
    d1 = delta * math.exp(-dt / tau_d) if tau_d > 0 else 0.0
    dmean = 0.5 * (delta + d1)
    out[0] = dist
    out[1] = dist * math.tan(dmean) / prm[P_L]
    out[2] = v1 - v
    out[3] = d1 - delta


@njit(cache=True)
def car_rows(prm: np.ndarray, ip: np.ndarray, st: np.ndarray, paths: np.ndarray, rows: np.ndarray,
             ctx: np.ndarray, nbs: np.ndarray, n_nbs: int, k0: int, x: float, y: float, th: float, v: float,
             delta: float, sag: float, D: float, s_me: float, index: int, dt: float) -> int:  # fmt: skip
    """Barrier rows for the other cars (nbs: x, y, vx, vy, delta, theta or NaN) on the braking paths of both,
    h = dist(P_i, P_j)^2 - r_car^2, from row k0 of ``rows``; returns how many. Pairwise rule (the same in every
    mode), with g_i, g_j each car's own contribution to h' = g_i + g_j:

    * ``static`` barrier, or abreast (within the 1-radius band): each car keeps g_i >= -min(alpha(h),
      h / (2 dt)); both do, so h' >= -2 alpha(h) and h(t+dt) >= 0 to first order.
    * ``relative_velocity``, follower (the other more than 2 body radii ahead): the leader is predicted
      braking over the step (its worst admissible motion for the follower), g_f + g_l(brake) >= -alpha(h);
      an ideal leader at constant velocity (thesis sec. 6.2).
    * ``relative_velocity``, leader (the other more than 1 body radius behind): g_l >= g_l(brake), never
      closing on the follower faster than its own braking would; then h' = g_f + g_l >= -alpha(h).

    Whoever claims credit is matched by a promise; a car that stops keeps its promise, since braking is
    exactly g_l(brake). Each row's predicted path of the other car is kept in paths[N_PATHS + j] for the
    check after the step, a leader's braking path from now (its row's tail, beyond the first hold time) in
    paths[N_PATHS + n_nb + j], and (h, radius, promise, tail, the tail's horizon) in ctx."""
    P, dth, dv, dd = paths[PA_W], paths[PA_WTH], paths[PA_WV], paths[PA_WD]
    dyn = prm[:9]
    body = prm[P_BODY]
    rel = ip[I_REL] != 0
    ce, se = math.cos(th), math.sin(th)
    L = prm[P_TRACK_LEN]
    r_car = prm[P_R_CAR]
    g = np.empty(4)
    bc = np.empty(4)
    n_out = 0
    n_nb = ip[I_N_NB]
    for j in range(n_nbs):
        xj, yj, vx, vy, dj, thj = nbs[j, 0], nbs[j, 1], nbs[j, 2], nbs[j, 3], nbs[j, 4], nbs[j, 5]
        vj = math.hypot(vx, vy)
        if math.isnan(thj):
            thj = math.atan2(vy, vx) if vj > 1e-9 else 0.0
        Dj = stop_distance(vj, prm[P_B_MAX], prm[P_TAU_V])
        if math.hypot(xj - x, yj - y) > D + Dj + r_car + prm[P_SENSING] + prm[P_L_M] + 0.05:
            continue
        Q = paths[N_PATHS + n_out]
        sj = project(st, L, xj, yj, index)[1]
        ds = (sj - s_me + L / 2) % L - L / 2
        follower = rel and ds > EPS_CLAIM * body
        leader = rel and not follower and ds < -EPS_PROMISE * body
        Pj = paths[N_PATHS + n_nb + n_out] if follower else Q
        sag_j = K.after_step(xj, yj, thj, vj, dj, vj, dj, 0.0, dyn, 0.0, K.GRID, paths[PA_PC1], paths[PA_PCV],
                             Pj)[5]  # fmt: skip
        r = r_car + sag + sag_j
        d2, ox, oy = K.pair_row(P, dth, dv, dd, Pj, ce, se, g)
        h = d2 - r * r
        shift, share, bound = 0.0, 2.0, 0.0
        keep = ip[I_IDEAL] != 0
        if follower:
            K.after_step(xj, yj, thj, vj, dj, vj if keep else 0.0, dj if keep else 0.0, dt, dyn, 0.0, K.GRID,
                         paths[PA_PC1], paths[PA_PCV], Q)  # fmt: skip
            d2p, ox, oy = K.pair_row(P, dth, dv, dd, Q, ce, se, g)
            shift, share = (d2p - r * r) - h, 1.0
        if leader:
            _brake_change(prm, v, delta, dt, bc)
            bound = (g[0] * bc[0] + g[1] * bc[1] + g[2] * bc[2] + g[3] * bc[3]) / dt
        i = k0 + n_out
        rows[R_H, i] = h
        for a in range(4):
            rows[R_G + a, i] = g[a]
        rows[R_SHARE, i] = share
        rows[R_SHIFT, i] = shift
        rows[R_PBOUND, i] = bound
        rows[R_CX, i] = ox
        rows[R_CY, i] = oy
        c = C_CARS + C_PER_CAR * n_out
        ctx[c] = h
        ctx[c + 1] = r
        ctx[c + 2] = 1.0 if leader else 0.0
        tail = follower and not keep
        ctx[c + 3] = 1.0 if tail else 0.0
        ctx[c + 4] = K.horizon_s(vj, prm[P_B_MAX], prm[P_TAU_V], prm[P_TAU_D]) if tail else 0.0
        n_out += 1
        if n_out >= n_nb:
            break
    return n_out


@njit(cache=True)
def step_fast(prm: np.ndarray, ip: np.ndarray, st: np.ndarray, bv: np.ndarray, obs: np.ndarray, obs_r: np.ndarray,
              paths: np.ndarray, work: np.ndarray, ibuf: np.ndarray, A: np.ndarray, bnd: np.ndarray,
              rows: np.ndarray, kind: np.ndarray, act: np.ndarray, ctx: np.ndarray, nbs: np.ndarray, n_nbs: int,
              hint: int, x: float, y: float, th: float, v: float, delta: float,
              dt_s: float) -> tuple[int, int, float, float, float, int, float, float, bool, int]:  # fmt: skip
    """One step up to the command (see module docstring). Returns (stage, ...): stage 2, the step is done and
    the rest is step_finish's result; stage 1, the QP (A, bnd = (lo, up), q = ctx[C_Q:], z_nom) needs the
    solver; stage 0 (ihocbf), the iHOCBF rows are to be added from row ctx[C_M_ROWS] before step_easy."""
    c0 = 0.0
    c1 = 1.0
    dt = max(dt_s, 1e-4)
    v = max(v, 0.0)
    L = prm[P_L]
    l_m = prm[P_L_M]
    length = prm[P_TRACK_LEN]
    i_car, s_car, lat_car = project(st, length, x, y, hint)
    s_ref = s_car
    if l_m > 0:
        s_ref = project(st, length, x + l_m * math.cos(th), y + l_m * math.sin(th), i_car)[1]
    v_go, v_nom, w_nom = nominal(st, prm, ip, x, y, th, v, s_car, lat_car, s_ref)

    # ---- the car's response over the step
    beta_v, mu_v = lag_factors(prm[P_TAU_V], dt)
    beta_d, mu_d = lag_factors(prm[P_TAU_D], dt)
    ihocbf = ip[I_MODE] == MODE_IHOCBF
    if ihocbf:
        c0, c1 = v, dt / beta_v  # v_cmd = c0 + c1 u1
    # delta_bar = atan(L omega / v_bar), linearised at the current yaw rate and speed.
    vb0 = max(v, V_FLOOR)
    w_now = v * math.tan(delta) / L
    r0 = L * w_now / vb0
    db0 = math.atan(r0)
    slope = (L / vb0) / (1.0 + r0 * r0)
    kd = beta_d / mu_d  # delta+ - delta = kd (delta_bar - delta)

    lo, up = bnd[0], bnd[1]
    A[:] = 0.0
    lo[:] = -INF
    up[:] = INF
    # Speed command box: the acceleration it asks for stays within the limits (the linear regime).
    w_reg = max(prm[P_TAU_V], dt)
    vc_lo, vc_hi = prm[P_V_MIN], prm[P_V_MAX]
    if math.isfinite(prm[P_B_MAX]):
        vc_lo = max(vc_lo, v - prm[P_B_MAX] * w_reg)
    if math.isfinite(prm[P_A_MAX]):
        vc_hi = min(vc_hi, v + prm[P_A_MAX] * w_reg)
    vc_lo = min(vc_lo, vc_hi)
    A[ROW_V, 0] = 1.0
    lo[ROW_V], up[ROW_V] = (vc_lo - c0) / c1, (vc_hi - c0) / c1
    w_max = prm[P_OMEGA_MAX]
    A[ROW_W, 1] = 1.0
    lo[ROW_W], up[ROW_W] = -w_max, w_max
    # Steering: |delta_cmd| <= delta_max bounds the mean angle, so omega lies in v_bar tan(...) / L.
    dmax = prm[P_DELTA_MAX]
    k_hi = math.tan(delta + mu_d * (dmax - delta)) / L
    k_lo = math.tan(delta + mu_d * (-dmax - delta)) / L
    vb_const = (1.0 - mu_v) * v + mu_v * c0  # v_bar = vb_const + mu_v c1 u1
    A[ROW_STEER_POS, 0] = -k_hi * mu_v * c1
    A[ROW_STEER_POS, 1] = 1.0
    up[ROW_STEER_POS] = k_hi * vb_const
    A[ROW_STEER_NEG, 0] = -k_lo * mu_v * c1
    A[ROW_STEER_NEG, 1] = 1.0
    lo[ROW_STEER_NEG] = k_lo * vb_const
    A[ROW_SLACK, 2] = 1.0
    lo[ROW_SLACK] = 0.0
    up[ROW_SLACK] = INF if ip[I_USE_CLF] else 0.0
    if ip[I_CBF_CURV]:
        # cbf mode, a car that cannot stop at once: the centre barrier only slows the car. Its braking path
        # turns with the heading, so the steering would otherwise act on it: the path follower's curvature is
        # kept instead, omega = kappa v_bar (clipped to the curvature the lagging steering can give over this
        # step, so that setting off with the steering still to turn is possible).
        kap = min(max(w_nom / max(v_nom, 1e-6), k_lo), k_hi)
        A[ROW_CURV, 0] = -kap * mu_v * c1
        A[ROW_CURV, 1] = 1.0
        lo[ROW_CURV] = up[ROW_CURV] = kap * vb_const

    # ---- CLF row (unicycle in (v_cmd, omega), slack-relaxed)
    if ip[I_USE_CLF]:
        n = st.shape[1]
        xr, yr, hr = K.plan_point(st[S_PX], st[S_PY], st[S_PH], prm[P_PLAN_DS], prm[P_PLAN_LEN], s_ref)
        g_v, g_w, bound = K.clf_row(x, y, th, l_m, xr, yr, hr, v_go, v_go * st[S_PK, _plan_index(prm, n, s_ref)],
                                    prm[P_Q_X], prm[P_Q_Y], prm[P_Q_TH], prm[P_CLF_EPS])  # fmt: skip
        # The CLF is a soft pull towards the path, so it sees the response the commands settle to: v_cmd, and
        # the yaw rate once the steering lag has followed, omega_ss = w_now + (omega - w_now) / mu_d. (The
        # barriers, hard, use the exact one-step response instead.) Seen over one step only, a lagging servo
        # makes every turn towards the path look useless and a standing car would never set off.
        A[ROW_CLF, 0] = g_v * c1
        A[ROW_CLF, 1] = g_w / mu_d
        A[ROW_CLF, 2] = -1.0
        up[ROW_CLF] = bound - g_v * c0 - g_w * w_now * (1.0 - 1.0 / mu_d)

    # ---- barrier rows on the braking path
    pc, pcv, pcd = paths[PA_PC], paths[PA_PCV], paths[PA_PCD]
    W, Wth, Wv, Wd = paths[PA_W], paths[PA_WTH], paths[PA_WV], paths[PA_WD]
    sag, D = K.braking_path(v, delta, l_m, prm[P_B_MAX], prm[P_TAU_V], prm[P_TAU_D], prm[P_L_DYN], True, K.GRID,
                            pc, pcv, pcd)  # fmt: skip
    K.to_world(pc, pcv, pcd, x, y, th, W, Wth, Wv, Wd)
    reach = D + prm[P_SENSING] + l_m + 0.1 + prm[P_V_MAX] * prm[P_HOLD]  # the car may hold the command
    nbv = ip[I_NBV]
    ib = i_car // ip[I_BV_STRIDE]
    w = min(int(math.ceil(reach / prm[P_BV_DS])) + 1, nbv // 2)
    win_lo = nbv + ib - w
    left, right = bv[0, win_lo : win_lo + 2 * w + 1], bv[1, win_lo : win_lo + 2 * w + 1]
    r_b = math.sqrt((prm[P_R_BOUNDARY] + sag) ** 2 + (prm[P_BV_SPACING] / 2) ** 2)
    n_s = 0
    sel, selkind = ibuf[0], ibuf[1]
    if ip[I_BRAKING_STATIC]:
        obs_r_now = obs_r + sag
        cxy = np.empty((work.shape[1], 2))
        n_s = K.static_rows_pruned(W, Wth, Wv, Wd, math.cos(th), math.sin(th), obs, obs_r_now, left, right, r_b,
                                   prm[P_SENSING], ip[I_N_BND], work, sel, selkind, cxy)  # fmt: skip
        for j in range(n_s):
            i = sel[j]
            rows[R_H, j] = work[0, i]
            for a in range(4):
                rows[R_G + a, j] = work[1 + a, i]
            rows[R_SHARE, j] = 1.0
            rows[R_SHIFT, j] = 0.0
            rows[R_PBOUND, j] = 0.0
            rows[R_CX, j] = cxy[j, 0]
            rows[R_CY, j] = cxy[j, 1]
            kind[j] = selkind[j]
    n_c = car_rows(prm, ip, st, paths, rows, ctx, nbs, n_nbs, n_s, x, y, th, v, delta, sag, D, s_car, i_car, dt)
    promise = np.zeros(n_s + n_c, dtype=np.bool_)
    for j in range(n_c):
        kind[n_s + j] = KIND_CAR
        promise[n_s + j] = ctx[C_CARS + C_PER_CAR * j + 2] != 0.0
    n_r = n_s + n_c
    K.assemble(rows[R_H], rows[R_G : R_G + 4], rows[R_SHARE], rows[R_SHIFT], promise, rows[R_PBOUND], n_r, v, delta,
               dt, mu_v, beta_v, kd, slope, db0, w_now, c0, c1, prm[P_ALPHA_P], prm[P_ALPHA_Q], A, lo,
               N_FIXED)  # fmt: skip

    ctx[C_X], ctx[C_Y], ctx[C_TH], ctx[C_V], ctx[C_DELTA], ctx[C_DT] = x, y, th, v, delta, dt
    ctx[C_MU_V], ctx[C_MU_D], ctx[C_C0], ctx[C_C1], ctx[C_V_NOM], ctx[C_W_NOM] = mu_v, mu_d, c0, c1, v_nom, w_nom
    ctx[C_SAG], ctx[C_D], ctx[C_R_B], ctx[C_WIN_LO], ctx[C_WIN_N] = sag, D, r_b, win_lo, 2 * w + 1
    ctx[C_N_S], ctx[C_N_R], ctx[C_M_ROWS], ctx[C_N_CARS] = n_s, n_r, n_r, n_c
    ctx[C_S_CAR], ctx[C_LAT], ctx[C_HINT] = s_car, lat_car - _plan_offset(st, prm, s_car), i_car
    if ihocbf:
        return 0, 0, 0.0, 0.0, 0.0, 0, 0.0, 0.0, False, 0
    return step_easy(prm, ip, bv, obs, obs_r, paths, work, A, bnd, rows, kind, act, ctx)


@njit(cache=True)
def step_easy(prm: np.ndarray, ip: np.ndarray, bv: np.ndarray, obs: np.ndarray, obs_r: np.ndarray,
              paths: np.ndarray, work: np.ndarray, A: np.ndarray, bnd: np.ndarray, rows: np.ndarray,
              kind: np.ndarray, act: np.ndarray,
              ctx: np.ndarray) -> tuple[int, int, float, float, float, int, float, float, bool, int]:  # fmt: skip
    """The cost, min 1/2 (u - u_nom)^T W (u - u_nom) + p_slack s^2, and the easy QPs (the nominal feasible, or
    one violated row: K.easy_qp) whose closed-form optimum finishes the step (stage 2). The others: with
    ip[I_SOLVER] set, the compiled active-set method solves them and the step finishes here (stage 2, its
    status and iterations); stage 1 otherwise (the Python solver, then step_finish)."""
    v, v_nom, w_nom = ctx[C_V], ctx[C_V_NOM], ctx[C_W_NOM]
    u1_nom = prm[P_IHOCBF_GAIN] * (v_nom - v) if ip[I_MODE] == MODE_IHOCBF else v_nom
    q, z_nom, z = ctx[C_Q : C_Q + 3], ctx[C_Z_NOM : C_Z_NOM + 3], ctx[C_Z : C_Z + 3]
    q[0], q[1], q[2] = -prm[P_W_V] * u1_nom, -prm[P_W_OMEGA] * w_nom, 0.0
    z_nom[0], z_nom[1], z_nom[2] = u1_nom, w_nom, 0.0
    easy = K.easy_qp(A, bnd[0], bnd[1], prm[P_P_DIAG0 : P_P_DIAG0 + 3], z_nom, 0.1 * prm[P_CHECK_TOL], z)
    if easy >= 0:
        return step_finish(prm, ip, bv, obs, obs_r, paths, work, A, bnd, rows, kind, act, ctx, SOLVED, z, 0)
    if ip[I_SOLVER] == 0:
        return 1, 0, 0.0, 0.0, 0.0, 0, 0.0, 0.0, False, 0
    status, iters = QK.solve_qp(A, bnd[0], bnd[1], prm[P_P_DIAG0 : P_P_DIAG0 + 3], q, prm[P_CHECK_TOL], z, QK.MAX_ITER)
    return step_finish(prm, ip, bv, obs, obs_r, paths, work, A, bnd, rows, kind, act, ctx, status, z, iters)


@njit(cache=True)
def hold_times(dt: float, hold: float, taus: np.ndarray) -> int:
    """The times (s) the check after the step looks at into taus; returns how many: dt (the next command
    comes on time), then evenly spaced up to the car's command hold T (no newer command: its watchdog brakes
    after T), at least a step or HOLD_SPACING_S apart, at most MAX_HOLD_CHECKS in all (a 200 ms hold at
    100 Hz: every 27 ms)."""
    if hold <= dt * (1.0 + 1e-9):
        taus[0] = dt
        return 1
    n = min(int(math.ceil((hold - dt) / max(dt, HOLD_SPACING_S) - 1e-9)), MAX_HOLD_CHECKS - 1)
    for k in range(n + 1):
        taus[k] = dt + (hold - dt) * k / n
    return n + 1


# Fine-grid intervals that end at a midpoint between two vertices of a braking path (where its sag is measured):
# the longest, as a fraction of the path's horizon (_far_at_hold's bound on the sag).
_MID_STEP = float(np.max(K.GRID[1 : K.N_FINE - 1 : K.FINE] - K.GRID[0 : K.N_FINE - 2 : K.FINE]))


@njit(cache=True)
def path_bounds(prm: np.ndarray, v: float, d: float) -> tuple[float, float]:
    """(R, sag bound) of the braking path from speed v and steering d (|d| < pi/2), see _far_at_hold: every
    point of the path lies within R = D(v) + l_m of the car's centre, and its sag is at most
    1.25 v T g (1 + l_m tan|d| / L) (both with a relative 1e-9 and 1e-9 m for round-off)."""
    l_m = prm[P_L_M]
    v = max(v, 0.0)
    reach = stop_distance(v, prm[P_B_MAX], prm[P_TAU_V]) * (1.0 + 1e-9) + l_m + 1e-9
    T = K.horizon_s(v, prm[P_B_MAX], prm[P_TAU_V], prm[P_TAU_D])
    sag_max = 1.25 * v * T * _MID_STEP * (1.0 + l_m * math.tan(abs(d)) / prm[P_L_DYN]) * (1.0 + 1e-9) + 1e-9
    return reach, sag_max


@njit(cache=True)
def _far_at_hold(prm: np.ndarray, static: bool, n_nb: int, left: np.ndarray, right: np.ndarray, obs: np.ndarray,
                 obs_r: np.ndarray, paths: np.ndarray, ctx: np.ndarray, x: float, y: float, v: float, d: float,
                 k: int, t: float) -> bool:  # fmt: skip
    """Whether every circle and car row the check at this hold state looks at is certainly clear of the braking
    path from (x, y) at speed v and steering d, without computing the path (then _clear_at_hold holds; tests
    check it on random states). The path's vertices are its barrier point: the centre, which moves along
    chords no longer than the arcs, at most S = D(v) from (x, y) (the stopping distance, the path's length), plus
    l_m: the whole polyline lies in the disc of radius R = S + l_m round (x, y). Its sag, 1.25 x the largest
    distance of a midpoint from its piece's chord, is at most 1.25 v T g (1 + l_m kappa): the barrier point moves
    over the fine interval before a midpoint (at most g T long, speed at most v) by ds + l_m |dtheta| with
    |dtheta| <= ds kappa, kappa = tan|d| / L the largest curvature of the backup (the steering only relaxes). So a
    circle (centre o, radius r) with |o - (x, y)| > R + r + sag bound has h > 0 on the path whatever the sag
    change, and a car row whose other path's bounding box is farther than its radius plus the sag bound from the
    disc's box holds too."""
    if abs(d) >= 1.5:
        return False  # (tan|d| bounds the curvature only below pi/2; no car steers that far)
    reach, sag_max = path_bounds(prm, v, d)
    if static:
        for i in range(obs.shape[0]):
            lim = reach + obs_r[i] + sag_max
            if (obs[i, 0] - x) ** 2 + (obs[i, 1] - y) ** 2 <= lim * lim:
                return False
        lim = reach + ctx[C_R_B] + sag_max
        lim2 = lim * lim
        for j in range(left.shape[0]):
            if (left[j, 0] - x) ** 2 + (left[j, 1] - y) ** 2 <= lim2:
                return False
            if (right[j, 0] - x) ** 2 + (right[j, 1] - y) ** 2 <= lim2:
                return False
    for i in range(int(ctx[C_N_CARS])):
        cc = C_CARS + C_PER_CAR * i
        if ctx[cc + 2] != 0.0:
            continue  # (a leader's promise: not checked here)
        Q = _hold_other_path(paths, ctx, n_nb, i, k, t)
        q = K._box(Q)
        dx = max(q[0] - (x + reach), 0.0, (x - reach) - q[1])
        dy = max(q[2] - (y + reach), 0.0, (y - reach) - q[3])
        r = ctx[cc + 1] + sag_max
        if not K._beyond(dx * dx + dy * dy, r * r):
            return False
    return True


@njit(cache=True)
def _hold_other_path(paths: np.ndarray, ctx: np.ndarray, n_nb: int, i: int, k: int, t: float) -> np.ndarray:
    """The other car's path car row i checks against at hold time t (index k): its predicted path, or beyond
    the first hold time for a row with a tail the rest of the leader's braking path from now, from its vertex
    at or before t on (the leader does at least brake meanwhile)."""
    cc = C_CARS + C_PER_CAR * i
    if k > 0 and ctx[cc + 3] != 0.0:
        T_j = ctx[cc + 4]
        j0 = 0
        while j0 + 2 < K.N_SAMPLES and K.GRID[(j0 + 1) * K.FINE] * T_j <= t:
            j0 += 1
        return paths[N_PATHS + n_nb + i, j0:]
    return paths[N_PATHS + i]


@njit(cache=True)
def _clear_at_hold(prm: np.ndarray, static: bool, n_nb: int, left: np.ndarray, right: np.ndarray, obs: np.ndarray,
                   obs_r: np.ndarray, paths: np.ndarray, h_now: np.ndarray, ctx: np.ndarray, x: float, y: float,
                   th: float, v: float, d: float, k: int, t: float) -> bool:  # fmt: skip
    """The check at one hold state (x, y, th, v, d) at hold time t (index k): the braking path from it must keep
    every circle (static, by K.static_clear_pruned) and every car row but a leader's promise at
    h >= min(h now, 0) - tol, radii grown by the sag change (see _held_clear)."""
    W, pc, scratch = paths[PA_W1], paths[PA_PC1], paths[PA_PCV]
    sag = K.braking_path(v, d, prm[P_L_M], prm[P_B_MAX], prm[P_TAU_V], prm[P_TAU_D], prm[P_L_DYN], False, K.GRID,
                         pc, scratch, scratch)[0]  # fmt: skip
    c, s = math.cos(th), math.sin(th)
    for j in range(pc.shape[0]):
        W[j, 0] = c * pc[j, 0] - s * pc[j, 1] + x
        W[j, 1] = s * pc[j, 0] + c * pc[j, 1] + y
    dr = sag - ctx[C_SAG]
    if static and not K.static_clear_pruned(W, obs, obs_r, left, right, ctx[C_R_B], dr, h_now, VERIFY_TOL):
        return False
    for i in range(int(ctx[C_N_CARS])):
        cc = C_CARS + C_PER_CAR * i
        if ctx[cc + 2] != 0.0:
            continue  # the leader's promise is a rate bound; the follower holds the distance
        r = ctx[cc + 1] + dr
        Q = _hold_other_path(paths, ctx, n_nb, i, k, t)
        if K._beyond(K.boxes_d2(W, Q), r * r):
            continue  # h > 0: the row holds
        if K.polyline_gap(W, Q)[0] - r * r < min(ctx[cc], 0.0) - VERIFY_TOL:
            return False
    return True


@njit(cache=True)
def _held_clear(prm: np.ndarray, static: bool, n_nb: int, left: np.ndarray, right: np.ndarray, obs: np.ndarray,
                obs_r: np.ndarray, paths: np.ndarray, h_now: np.ndarray, ctx: np.ndarray, taus: np.ndarray,
                n_t: int, v_cmd: float, d_cmd: float) -> bool:  # fmt: skip
    """The check after the step over the car's command hold, on the step's buffers: the car holds (v_cmd,
    d_cmd) from the state in ctx and is moved under it to each hold time tau_k; the braking path from X(tau_k)
    must keep every circle (static, by K.static_clear_pruned) and every car row but a leader's promise at
    h >= min(h now, 0) - tol, radii grown by the sag change. Beyond the first hold time a row with a tail checks
    against the rest of the leader's braking path from now, from its vertex at or before tau_k on (the leader
    does at least brake meanwhile). A car row whose paths' bounding boxes are farther apart than its radius
    holds (h > 0) without the search. The states along the hold are integrated first and checked from the last
    one back: a command that fails almost always fails at the end of the hold, after one braking path instead
    of all of them (the answer is the same in any order). A hold state whose every circle and car row is
    certainly clear (_far_at_hold: all of them beyond the path's reach) passes without its braking path."""
    x, y, th, v, d = ctx[C_X], ctx[C_Y], ctx[C_TH], ctx[C_V], ctx[C_DELTA]
    held = np.empty((n_t, 5))  # (x, y, theta, v, delta) at each hold time
    t = 0.0
    for k in range(n_t):
        x, y, th, v, d = K.plant_step(x, y, th, v, d, v_cmd, d_cmd, taus[k] - t, prm[0], prm[1], prm[2], prm[3],
                                      prm[4], prm[5], prm[6], prm[7], prm[8])  # fmt: skip
        t = taus[k]
        held[k, 0], held[k, 1], held[k, 2], held[k, 3], held[k, 4] = x, y, th, v, d
    for k in range(n_t - 1, -1, -1):
        x, y, th, v, d = held[k, 0], held[k, 1], held[k, 2], held[k, 3], held[k, 4]
        if _far_at_hold(prm, static, n_nb, left, right, obs, obs_r, paths, ctx, x, y, v, d, k, taus[k]):
            continue
        if not _clear_at_hold(prm, static, n_nb, left, right, obs, obs_r, paths, h_now, ctx, x, y, th, v, d, k,
                              taus[k]):  # fmt: skip
            return False
    return True


@njit(cache=True)
def verify(prm: np.ndarray, ip: np.ndarray, left: np.ndarray, right: np.ndarray, obs: np.ndarray,
           obs_r: np.ndarray, paths: np.ndarray, h_now: np.ndarray, ctx: np.ndarray, v_cmd: float,
           d_cmd: float) -> float:  # fmt: skip
    """The check after the step: the largest fraction lambda of the command (of LAMBDAS) after which, with the
    car model, every circle and car barrier satisfies h(X(tau)) >= min(h(X), 0) - tol at every hold time tau
    (hold_times: the car may hold the command up to its watchdog): braking from any of those states is then
    safe wherever braking from X was. -1 when not even the backup passes (the state was already unsafe)."""
    static = ip[I_BRAKING_STATIC] != 0
    if not static and int(ctx[C_N_CARS]) == 0:
        return 1.0
    taus = np.empty(MAX_HOLD_CHECKS)
    n_t = hold_times(ctx[C_DT], prm[P_HOLD], taus)
    for lam in LAMBDAS:
        if _held_clear(prm, static, ip[I_N_NB], left, right, obs, obs_r, paths, h_now, ctx, taus, n_t, lam * v_cmd,
                       lam * d_cmd):  # fmt: skip
            return lam
    return -1.0


@njit(cache=True)
def step_finish(prm: np.ndarray, ip: np.ndarray, bv: np.ndarray, obs: np.ndarray, obs_r: np.ndarray,
                paths: np.ndarray, work: np.ndarray, A: np.ndarray, bnd: np.ndarray, rows: np.ndarray,
                kind: np.ndarray, act: np.ndarray, ctx: np.ndarray, status: int, z: np.ndarray,
                iters: int) -> tuple[int, int, float, float, float, int, float, float, bool, int]:  # fmt: skip
    """The command from the QP's solution z (status SOLVED) or the backup: v_cmd = c0 + c1 u1 clipped, the
    steering that gives the mean yaw rate omega, the row margins, then the check after the step (verify),
    backing off towards the backup until it holds. Returns (2, status, v_cmd, omega, delta_cmd, backed-off
    flag, fraction kept, slack, steering row active, iterations); margins and activity into rows / act."""
    v, delta = ctx[C_V], ctx[C_DELTA]
    mu_v, mu_d, c0, c1 = ctx[C_MU_V], ctx[C_MU_D], ctx[C_C0], ctx[C_C1]
    v_nom, w_nom = ctx[C_V_NOM], ctx[C_W_NOM]
    m_rows = int(ctx[C_M_ROWS])
    L = prm[P_L]
    dmax = prm[P_DELTA_MAX]
    backed = 1.0
    backed_step = 0
    margin = rows[R_MARGIN]
    steer_act = False
    slack = 0.0
    v_cmd, d_cmd, w = 0.0, 0.0, 0.0
    if status == SOLVED:
        u1, w, slack = z[0], z[1], max(z[2], 0.0)
        v_cmd = min(max(c0 + c1 * u1, prm[P_V_MIN]), prm[P_V_MAX])
        vbar = (1.0 - mu_v) * v + mu_v * v_cmd
        if vbar > 1e-6:
            d_bar = math.atan(L * w / vbar)
        else:  # standing: no yaw rate to ask for, but the servo can already turn to the nominal steering
            d_bar = delta + mu_d * (math.atan(L * w_nom / max(v_nom, 1e-6)) - delta)
        d_cmd = min(max(delta + (d_bar - delta) / mu_d, -dmax), dmax)
        steer_act = K.row_margins(A, bnd[0], bnd[1], z, N_FIXED, m_rows, margin, act, ROW_STEER_POS,
                                  ROW_STEER_NEG)  # fmt: skip
        # ---- the exact check after the step; back off towards the backup until it holds
        lo_w, n_w = int(ctx[C_WIN_LO]), int(ctx[C_WIN_N])
        left, right = bv[0, lo_w : lo_w + n_w], bv[1, lo_w : lo_w + n_w]
        h_now = work[0, : obs.shape[0] + 2 * n_w]
        lam = verify(prm, ip, left, right, obs, obs_r + ctx[C_SAG], paths, h_now, ctx, v_cmd, d_cmd)
        if lam < 0.0:
            status = BRAKING
            v_cmd, d_cmd, w = 0.0, 0.0, 0.0
        elif lam < 1.0:
            backed = lam
            backed_step = 1
            v_cmd, d_cmd = lam * v_cmd, lam * d_cmd
            vbar = (1.0 - mu_v) * v + mu_v * v_cmd
            w = vbar * math.tan(delta + mu_d * (d_cmd - delta)) / L
    if status != SOLVED:
        v_cmd, d_cmd, w, slack = 0.0, 0.0, 0.0, 0.0
        margin[:m_rows] = np.nan
        act[:m_rows] = False
    return 2, status, v_cmd, w, d_cmd, backed_step, backed, slack, steer_act, iters
