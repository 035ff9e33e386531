"""Compiled kernels of the controller step (numba, cached on disk): the braking path, the barriers on it and
the check after the step. They compute exactly what the numpy reference in services.controller.braking does
(tests compare them on random inputs); they exist because the step runs 100 times a second per car and a
small numpy call costs about a microsecond of interpreter overhead.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from common import kernel_cache
from common import models as _models

kernel_cache.configure()  # before the decorators: this version's cache directory (common.kernel_cache)

N_SAMPLES = 16  # polyline vertices of a braking path
FINE = 2  # integration points per polyline piece
N_FINE = (N_SAMPLES - 1) * FINE + 1
H_V = 1e-4  # finite-difference steps of the path's sensitivity to speed (m/s) and steering (rad)
H_D = 1e-4
GRID = np.linspace(0.0, 1.0, N_FINE) ** 1.6  # integration instants as fractions of the horizon


@njit(cache=True)
def horizon_s(v0: float, b: float, tau: float, tau_d: float) -> float:
    """Horizon of a braking path: the braking ramp plus four time constants of the lags (s)."""
    v0 = max(v0, 0.0)
    if math.isinf(b):
        t1 = 0.0
    else:
        t1 = max(v0 - (b * tau if tau > 0 else 0.0), 0.0) / b
    return max(t1 + 4.0 * max(tau, tau_d), 1e-3)


@njit(cache=True)
def _speed_distance(v0: float, t: float, b: float, tau: float) -> tuple[float, float]:
    """Speed and distance at time t under the backup (v_cmd = 0) from speed v0."""
    v0 = max(v0, 0.0)
    if tau <= 0.0:
        if math.isinf(b):
            return 0.0, 0.0
        tt = min(t, v0 / b)
        return v0 - b * tt, v0 * tt - 0.5 * b * tt * tt
    if math.isinf(b):
        ex = math.exp(-t / tau)
        return v0 * ex, v0 * tau * (1.0 - ex)
    knee = min(v0, b * tau)
    t1 = (v0 - knee) / b
    if t <= t1:
        return v0 - b * t, v0 * t - 0.5 * b * t * t
    s1 = (v0 * v0 - knee * knee) / (2.0 * b)
    ex = math.exp(-(t - t1) / tau)
    return knee * ex, s1 + knee * tau * (1.0 - ex)


@njit(cache=True)
def _backup_distances(v0: float, b: float, tau: float, T: float, grid: np.ndarray, s: np.ndarray) -> None:
    """Distance s_i travelled by the centre at the instants grid_i * T under the backup from speed v0 (m); the
    last one with the lag's tail beyond T, v tau, added (the path's straight end)."""
    n = grid.size
    s[0] = 0.0
    for i in range(1, n):
        v, si = _speed_distance(v0, grid[i] * T, b, tau)
        if i == n - 1:
            si += v * tau
        s[i] = si


@njit(cache=True)
def _backup_curvatures(d0: float, tau_d: float, L: float, T: float, grid: np.ndarray, k: np.ndarray) -> None:
    """Path curvature k_i = tan(delta_i) / L (1/m) at the instants grid_i * T under the backup from steering
    angle d0: delta(t) = d0 e^(-t / tau_delta); 0 after the start for tau_delta = 0."""
    k[0] = math.tan(d0) / L
    for i in range(1, grid.size):
        k[i] = math.tan(d0 * math.exp(-grid[i] * T / tau_d)) / L if tau_d > 0.0 else 0.0


@njit(cache=True)
def arc_piece(c: float, sn: float, ds: float, dth: float) -> tuple[float, float, float, float]:
    """One piece of a path from heading (cos, sin) = (c, sn): length ds (m), turning dth (rad). Returns the
    chord (dx, dy) = ds sinc(dth / 2) (cos, sin)(theta + dth / 2) and the new heading (cos, sin)(theta + dth),
    the heading turned by half the piece twice (two transcendental calls a piece)."""
    if dth == 0.0:
        return ds * c, ds * sn, c, sn
    half = 0.5 * dth
    ch, sh = math.cos(half), math.sin(half)
    sinc = sh / half if abs(half) > 1e-12 else 1.0
    cm, sm = c * ch - sn * sh, sn * ch + c * sh  # the mean heading, theta + dtheta / 2
    return ds * sinc * cm, ds * sinc * sm, cm * ch - sm * sh, sm * ch + cm * sh


@njit(cache=True)
def _integrate_path(s: np.ndarray, k: np.ndarray, tau_d: float, l_m: float, px: np.ndarray, py: np.ndarray,
                    every: int) -> None:  # fmt: skip
    """The barrier point's path in the car frame from the distances s_i and curvatures k_i: the heading turns
    by (s_i - s_{i-1}) (k_{i-1} + k_i) / 2 over each piece (not at all for tau_delta = 0), the centre moves
    along the chord of the piece's arc (dist sinc(dtheta / 2) along the mean heading, no cancellation as
    dtheta -> 0), and the point is l_m ahead of it. Writes px, py at every ``every``-th instant.

    The heading is carried as (cos theta, sin theta) and turned piece by piece (arc_piece): two transcendental
    calls a piece instead of five, the same path to a few ulps (cos^2 + sin^2 drifts from 1 by about 1e-16 a
    piece)."""
    c = 1.0  # cos theta
    sn = 0.0  # sin theta
    cx = 0.0
    cy = 0.0
    px[0] = l_m
    py[0] = 0.0
    for i in range(1, s.size):
        ds = s[i] - s[i - 1]
        dth = 0.5 * ds * (k[i - 1] + k[i]) if tau_d > 0.0 else 0.0
        dx, dy, c, sn = arc_piece(c, sn, ds, dth)
        cx += dx
        cy += dy
        if i % every == 0:
            px[i] = cx + l_m * c
            py[i] = cy + l_m * sn


@njit(cache=True)
def braking_path(v0: float, d0: float, l_m: float, b: float, tau: float, tau_d: float, L: float, sens: bool,
                 grid: np.ndarray, P: np.ndarray, dPv: np.ndarray, dPd: np.ndarray) -> tuple[float, float]:  # fmt: skip
    """Vertices P (N_SAMPLES, 2) of the braking path in the car frame and, with ``sens``, their derivatives
    with respect to v0 and d0 (forward differences on the same time grid: the speed changes only the
    distances, the steering only the curvatures). Returns (sag bound, length = stopping distance D(v0))."""
    T = horizon_s(v0, b, tau, tau_d)
    buf = np.empty((6, grid.size))
    s, k, fx, fy, s1, k1 = buf[0], buf[1], buf[2], buf[3], buf[4], buf[5]
    _backup_distances(v0, b, tau, T, grid, s)
    _backup_curvatures(d0, tau_d, L, T, grid, k)
    _integrate_path(s, k, tau_d, l_m, fx, fy, 1)
    length = s[grid.size - 1]
    for j in range(N_SAMPLES):
        P[j, 0] = fx[j * FINE]
        P[j, 1] = fy[j * FINE]
    # Sag: the largest distance of an integration point from the chord of its piece, times 1.25.
    sag = 0.0
    for j in range(N_SAMPLES - 1):
        ax, ay = P[j, 0], P[j, 1]
        ux, uy = P[j + 1, 0] - ax, P[j + 1, 1] - ay
        seg = math.sqrt(ux * ux + uy * uy)
        if seg > 1e-12:
            for m in range(1, FINE):
                i = j * FINE + m
                c = abs((fx[i] - ax) * uy - (fy[i] - ay) * ux) / seg
                if c > sag:
                    sag = c
    sag *= 1.25
    if sens:
        _backup_distances(v0 + H_V, b, tau, T, grid, s1)
        _integrate_path(s1, k, tau_d, l_m, fx, fy, FINE)
        for j in range(N_SAMPLES):
            dPv[j, 0] = (fx[j * FINE] - P[j, 0]) / H_V
            dPv[j, 1] = (fy[j * FINE] - P[j, 1]) / H_V
        _backup_curvatures(d0 + H_D, tau_d, L, T, grid, k1)
        _integrate_path(s, k1, tau_d, l_m, fx, fy, FINE)
        for j in range(N_SAMPLES):
            dPd[j, 0] = (fx[j * FINE] - P[j, 0]) / H_D
            dPd[j, 1] = (fy[j * FINE] - P[j, 1]) / H_D
    return sag, length


@njit(cache=True)
def to_world(P: np.ndarray, dPv: np.ndarray, dPd: np.ndarray, x: float, y: float, th: float,
             W: np.ndarray, Wth: np.ndarray, Wv: np.ndarray, Wd: np.ndarray) -> None:  # fmt: skip
    """World-frame path W and its derivatives with respect to theta, v and delta."""
    c, s = math.cos(th), math.sin(th)
    for j in range(P.shape[0]):
        rx = c * P[j, 0] - s * P[j, 1]
        ry = s * P[j, 0] + c * P[j, 1]
        W[j, 0] = rx + x
        W[j, 1] = ry + y
        Wth[j, 0] = -ry
        Wth[j, 1] = rx
        Wv[j, 0] = c * dPv[j, 0] - s * dPv[j, 1]
        Wv[j, 1] = s * dPv[j, 0] + c * dPv[j, 1]
        Wd[j, 0] = c * dPd[j, 0] - s * dPd[j, 1]
        Wd[j, 1] = s * dPd[j, 0] + c * dPd[j, 1]


@njit(cache=True)
def _nearest(W: np.ndarray, ox: float, oy: float) -> tuple[float, int, float, float, float]:
    """Nearest point of the polyline W to (ox, oy): (d2, piece k, parameter t, qx, qy)."""
    best = np.inf
    bk = 0
    bt = 0.0
    bqx = W[0, 0]
    bqy = W[0, 1]
    for k in range(W.shape[0] - 1):
        ax, ay = W[k, 0], W[k, 1]
        abx, aby = W[k + 1, 0] - ax, W[k + 1, 1] - ay
        l2 = abx * abx + aby * aby
        t = 0.0
        if l2 > 1e-18:
            t = ((ox - ax) * abx + (oy - ay) * aby) / l2
            t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
        qx = ax + t * abx
        qy = ay + t * aby
        d2 = (qx - ox) * (qx - ox) + (qy - oy) * (qy - oy)
        if d2 < best:
            best, bk, bt, bqx, bqy = d2, k, t, qx, qy
    return best, bk, bt, bqx, bqy


@njit(cache=True)
def circle_rows(W: np.ndarray, Wth: np.ndarray, Wv: np.ndarray, Wd: np.ndarray, ox: np.ndarray, oy: np.ndarray,
                rr: np.ndarray, out: np.ndarray) -> None:  # fmt: skip
    """Barriers h = dist(o, W)^2 - r^2 of every circle and their gradient: out[:, i] = (h, g_x, g_y, g_th,
    g_v, g_d, qx, qy), dh/dX = 2 (q - o)^T ((1 - t) dW_k/dX + t dW_{k+1}/dX) (envelope theorem)."""
    for i in range(ox.size):
        d2, k, t, qx, qy = _nearest(W, ox[i], oy[i])
        gx = 2.0 * (qx - ox[i])
        gy = 2.0 * (qy - oy[i])
        w0 = 1.0 - t
        out[0, i] = d2 - rr[i] * rr[i]
        out[1, i] = gx
        out[2, i] = gy
        out[3, i] = gx * (w0 * Wth[k, 0] + t * Wth[k + 1, 0]) + gy * (w0 * Wth[k, 1] + t * Wth[k + 1, 1])
        out[4, i] = gx * (w0 * Wv[k, 0] + t * Wv[k + 1, 0]) + gy * (w0 * Wv[k, 1] + t * Wv[k + 1, 1])
        out[5, i] = gx * (w0 * Wd[k, 0] + t * Wd[k + 1, 0]) + gy * (w0 * Wd[k, 1] + t * Wd[k + 1, 1])
        out[6, i] = qx
        out[7, i] = qy


@njit(cache=True)
def _orient(ax: float, ay: float, bx: float, by: float, cx: float, cy: float) -> float:
    return (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)


@njit(cache=True)
def polyline_gap(P: np.ndarray, Q: np.ndarray) -> tuple[float, float, float, int, float]:
    """Distance between two polylines (0 if they cross): (d2, o = nearest point of Q, piece k and parameter t
    of the nearest point on P). For non-crossing segments the minimum is at an endpoint of one of them."""
    best = np.inf
    box = boy = 0.0
    bk = 0
    bt = 0.0
    for j in range(Q.shape[0]):  # Q's vertices against P's pieces
        d2, k, t, qx, qy = _nearest(P, Q[j, 0], Q[j, 1])
        if d2 < best:
            best, box, boy, bk, bt = d2, Q[j, 0], Q[j, 1], k, t
    for i in range(P.shape[0]):  # P's vertices against Q's pieces
        d2, k, t, qx, qy = _nearest(Q, P[i, 0], P[i, 1])
        if d2 < best:
            best, box, boy = d2, qx, qy
            if i < P.shape[0] - 1:
                bk, bt = i, 0.0
            else:
                bk, bt = i - 1, 1.0
    for i in range(P.shape[0] - 1):
        for j in range(Q.shape[0] - 1):
            o1 = _orient(P[i, 0], P[i, 1], P[i + 1, 0], P[i + 1, 1], Q[j, 0], Q[j, 1])
            o2 = _orient(P[i, 0], P[i, 1], P[i + 1, 0], P[i + 1, 1], Q[j + 1, 0], Q[j + 1, 1])
            o3 = _orient(Q[j, 0], Q[j, 1], Q[j + 1, 0], Q[j + 1, 1], P[i, 0], P[i, 1])
            o4 = _orient(Q[j, 0], Q[j, 1], Q[j + 1, 0], Q[j + 1, 1], P[i + 1, 0], P[i + 1, 1])
            if o1 * o2 < 0 and o3 * o4 < 0:
                return 0.0, box, boy, bk, bt
    return best, box, boy, bk, bt


@njit(cache=True)
def _take_nearest(h: np.ndarray, near: np.ndarray, lo: int, hi: int, n_take: int, sel: np.ndarray, n_sel: int) -> int:
    """Append to ``sel`` the indices of the ``n_take`` smallest h among lo..hi-1 where ``near``."""
    for _ in range(n_take):
        best = -1
        bh = np.inf
        for i in range(lo, hi):
            if near[i] and h[i] < bh:
                bh = h[i]
                best = i
        if best < 0:
            break
        near[best] = False
        sel[n_sel] = best
        n_sel += 1
    return n_sel


@njit(cache=True)
def _circle_row(W: np.ndarray, Wth: np.ndarray, Wv: np.ndarray, Wd: np.ndarray, ce: float, se: float, ox: float,
                oy: float, r: float, work: np.ndarray, i: int) -> float:  # fmt: skip
    """One circle's barrier h = dist(o, W)^2 - r^2 and gradient (h, g_e, g_th, g_v, g_d) into work[:, i];
    returns the distance of o beyond r."""
    d2, k, t, qx, qy = _nearest(W, ox, oy)
    gx = 2.0 * (qx - ox)
    gy = 2.0 * (qy - oy)
    w0 = 1.0 - t
    work[0, i] = d2 - r * r
    work[1, i] = gx * ce + gy * se
    work[2, i] = gx * (w0 * Wth[k, 0] + t * Wth[k + 1, 0]) + gy * (w0 * Wth[k, 1] + t * Wth[k + 1, 1])
    work[3, i] = gx * (w0 * Wv[k, 0] + t * Wv[k + 1, 0]) + gy * (w0 * Wv[k, 1] + t * Wv[k + 1, 1])
    work[4, i] = gx * (w0 * Wd[k, 0] + t * Wd[k + 1, 0]) + gy * (w0 * Wd[k, 1] + t * Wd[k + 1, 1])
    return math.sqrt(max(d2, 0.0)) - r


@njit(cache=True)
def _select_rows(work: np.ndarray, near: np.ndarray, obs: np.ndarray, left: np.ndarray, right: np.ndarray,
                 n_bnd: int, sel: np.ndarray, kind: np.ndarray, cxy: np.ndarray) -> int:  # fmt: skip
    """The QP's static rows from the circles' barriers (work[0] = h) and ``near`` (within sensing): every near
    obstacle, then the n_bnd / 2 nearest near vertices of each boundary, into ``sel``, with each row's kind (0
    obstacle, 1 boundary) and centre; returns the number selected."""
    n_obs = obs.shape[0]
    n_l = left.shape[0]
    m = n_obs + n_l + right.shape[0]
    n_sel = 0
    for i in range(n_obs):
        if near[i]:
            sel[n_sel] = i
            n_sel += 1
    n_sel = _take_nearest(work[0], near, n_obs, n_obs + n_l, n_bnd - n_bnd // 2, sel, n_sel)
    n_sel = _take_nearest(work[0], near, n_obs + n_l, m, n_bnd // 2, sel, n_sel)
    for j in range(n_sel):  # kind (0 obstacle, 1 boundary) and centre of each selected row
        i = sel[j]
        if i < n_obs:
            kind[j] = 0
            cxy[j, 0], cxy[j, 1] = obs[i, 0], obs[i, 1]
        elif i < n_obs + n_l:
            kind[j] = 1
            cxy[j, 0], cxy[j, 1] = left[i - n_obs, 0], left[i - n_obs, 1]
        else:
            kind[j] = 1
            cxy[j, 0], cxy[j, 1] = right[i - n_obs - n_l, 0], right[i - n_obs - n_l, 1]
    return n_sel


@njit(cache=True)
def static_rows(W: np.ndarray, Wth: np.ndarray, Wv: np.ndarray, Wd: np.ndarray, ce: float, se: float,
                obs: np.ndarray, obs_r: np.ndarray, left: np.ndarray, right: np.ndarray, r_b: float,
                sensing: float, n_bnd: int, work: np.ndarray, sel: np.ndarray, kind: np.ndarray,
                cxy: np.ndarray) -> int:  # fmt: skip
    """Barriers on the braking path W of every obstacle (obs (n, 2), radii obs_r) and boundary vertex (left,
    right (M, 2), radius r_b), in that order, into work[:, i] = (h, g_e, g_th, g_v, g_d) with g_e the gradient
    along the heading. Selects the QP's rows into ``sel``: every obstacle within ``sensing`` of the path and
    the n_bnd / 2 nearest vertices of each boundary within it. Returns the number selected."""
    n_obs = obs.shape[0]
    n_l = left.shape[0]
    m = n_obs + n_l + right.shape[0]
    near = np.empty(m, dtype=np.bool_)
    for i in range(n_obs):
        near[i] = _circle_row(W, Wth, Wv, Wd, ce, se, obs[i, 0], obs[i, 1], obs_r[i], work, i) < sensing
    for j in range(n_l):
        i = n_obs + j
        near[i] = _circle_row(W, Wth, Wv, Wd, ce, se, left[j, 0], left[j, 1], r_b, work, i) < sensing
    for j in range(right.shape[0]):
        i = n_obs + n_l + j
        near[i] = _circle_row(W, Wth, Wv, Wd, ce, se, right[j, 0], right[j, 1], r_b, work, i) < sensing
    return _select_rows(work, near, obs, left, right, n_bnd, sel, kind, cxy)


# A lower bound of a distance stands for the exact value only when it clears the threshold by this much
# (relative, plus an absolute floor): far beyond the round-off of either computation.
PRUNE_REL = 1e-9
PRUNE_ABS = 1e-15


@njit(cache=True)
def _box(W: np.ndarray) -> tuple[float, float, float, float]:
    """Bounding box (x_min, x_max, y_min, y_max) of the polyline W's vertices, hence of all of W."""
    x0 = x1 = W[0, 0]
    y0 = y1 = W[0, 1]
    for j in range(1, W.shape[0]):
        x0, x1 = min(x0, W[j, 0]), max(x1, W[j, 0])
        y0, y1 = min(y0, W[j, 1]), max(y1, W[j, 1])
    return x0, x1, y0, y1


@njit(cache=True)
def _box_d2(box: tuple[float, float, float, float], ox: float, oy: float) -> float:
    """Squared distance from (ox, oy) to the box: a lower bound of dist(o, W)^2 for the polyline in it."""
    dx = max(box[0] - ox, 0.0, ox - box[1])
    dy = max(box[2] - oy, 0.0, oy - box[3])
    return dx * dx + dy * dy


@njit(cache=True)
def _beyond(lb_d2: float, d2: float) -> bool:
    """A lower bound lb_d2 of a squared distance proves the distance exceeds sqrt(d2), round-off included."""
    return lb_d2 > d2 * (1.0 + PRUNE_REL) + PRUNE_ABS


@njit(cache=True)
def _side_rows(W: np.ndarray, Wth: np.ndarray, Wv: np.ndarray, Wd: np.ndarray, ce: float, se: float,
               box: tuple[float, float, float, float], pts: np.ndarray, r: float, sensing: float, n_take: int,
               i0: int, work: np.ndarray, near: np.ndarray) -> None:  # fmt: skip
    """One boundary's vertex circles for static_rows_pruned, from work column i0 (see there)."""
    n = pts.shape[0]
    lb = np.empty(n)
    done = np.zeros(n, dtype=np.bool_)
    for j in range(n):
        lb[j] = _box_d2(box, pts[j, 0], pts[j, 1])
    t_d2 = -np.inf  # the largest exact d2 of the probes
    for _ in range(min(n_take, n)):  # probes: the n_take vertices with the smallest lower bound, exactly
        best = -1
        for j in range(n):
            if not done[j] and (best < 0 or lb[j] < lb[best]):
                best = j
        done[best] = True
        near[i0 + best] = _circle_row(W, Wth, Wv, Wd, ce, se, pts[best, 0], pts[best, 1], r, work, i0 + best) < sensing
        t_d2 = max(t_d2, work[0, i0 + best] + r * r)  # its d2, to round-off (which PRUNE_REL covers)
    thr = max(t_d2, r * r)
    for j in range(n):
        if done[j]:
            continue
        i = i0 + j
        if _beyond(lb[j], thr):
            work[0, i] = lb[j] - r * r
            work[1, i] = work[2, i] = work[3, i] = work[4, i] = 0.0
            near[i] = False
        else:
            near[i] = _circle_row(W, Wth, Wv, Wd, ce, se, pts[j, 0], pts[j, 1], r, work, i) < sensing


@njit(cache=True)
def static_rows_pruned(W: np.ndarray, Wth: np.ndarray, Wv: np.ndarray, Wd: np.ndarray, ce: float, se: float,
                       obs: np.ndarray, obs_r: np.ndarray, left: np.ndarray, right: np.ndarray, r_b: float,
                       sensing: float, n_bnd: int, work: np.ndarray, sel: np.ndarray, kind: np.ndarray,
                       cxy: np.ndarray) -> int:  # fmt: skip
    """static_rows with the boundary vertices that cannot matter skipped: the same rows selected, in the same
    order, with the same values. A vertex circle's exact barrier is needed only if the circle may be among
    the n_take nearest of its boundary, or its barrier may be negative (the check after the step compares
    with min(h now, 0)). With d2_lb the squared distance from the circle to the path's bounding box
    (<= dist(o, W)^2) and T the largest exact d2 of the n_take circles with the smallest d2_lb: a circle
    with d2_lb > max(T, r^2) (by PRUNE_REL) has d2 > T, so n_take circles are nearer (h and "within
    sensing" are monotone in d2), and h > 0. Its work column holds d2_lb - r^2 (a positive lower bound of
    h) and no gradient; every other column is static_rows' exactly."""
    n_obs = obs.shape[0]
    n_l = left.shape[0]
    m = n_obs + n_l + right.shape[0]
    near = np.empty(m, dtype=np.bool_)
    for i in range(n_obs):
        near[i] = _circle_row(W, Wth, Wv, Wd, ce, se, obs[i, 0], obs[i, 1], obs_r[i], work, i) < sensing
    box = _box(W)
    _side_rows(W, Wth, Wv, Wd, ce, se, box, left, r_b, sensing, n_bnd - n_bnd // 2, n_obs, work, near)
    _side_rows(W, Wth, Wv, Wd, ce, se, box, right, r_b, sensing, n_bnd // 2, n_obs + n_l, work, near)
    return _select_rows(work, near, obs, left, right, n_bnd, sel, kind, cxy)


@njit(cache=True)
def static_clear_pruned(W: np.ndarray, obs: np.ndarray, obs_r: np.ndarray, left: np.ndarray, right: np.ndarray,
                        r_b: float, dr: float, h_now: np.ndarray, tol: float) -> bool:  # fmt: skip
    """The check after the step: every circle's barrier on the new braking path W (radii grown by ``dr``, the
    change of the sag bound) is >= min(h now, 0) - tol, circles in static_rows' order; the circles whose barrier
    on W is provably positive (squared distance to W's bounding box > r^2 by PRUNE_REL) are skipped, since
    h(X+) > 0 >= min(h now, 0) - tol holds for them (tests check it against the unpruned check)."""
    box = _box(W)
    n_obs = obs.shape[0]
    n_l = left.shape[0]
    for i in range(n_obs):
        ox, oy, r = obs[i, 0], obs[i, 1], obs_r[i] + dr
        if not _beyond(_box_d2(box, ox, oy), r * r) and _nearest(W, ox, oy)[0] - r * r < min(h_now[i], 0.0) - tol:
            return False
    r = r_b + dr
    for j in range(n_l):
        ox, oy = left[j, 0], left[j, 1]
        if (
            not _beyond(_box_d2(box, ox, oy), r * r)
            and _nearest(W, ox, oy)[0] - r * r < min(h_now[n_obs + j], 0.0) - tol
        ):
            return False
    for j in range(right.shape[0]):
        ox, oy = right[j, 0], right[j, 1]
        h0 = h_now[n_obs + n_l + j]
        if not _beyond(_box_d2(box, ox, oy), r * r) and _nearest(W, ox, oy)[0] - r * r < min(h0, 0.0) - tol:
            return False
    return True


@njit(cache=True)
def boxes_d2(P: np.ndarray, Q: np.ndarray) -> float:
    """Squared distance between the bounding boxes of two polylines: a lower bound of polyline_gap's d2."""
    a, b = _box(P), _box(Q)
    dx = max(b[0] - a[1], 0.0, a[0] - b[1])
    dy = max(b[2] - a[3], 0.0, a[2] - b[3])
    return dx * dx + dy * dy


@njit(cache=True)
def assemble(h: np.ndarray, g: np.ndarray, share: np.ndarray, shift: np.ndarray, promise: np.ndarray,
             pbound: np.ndarray, n: int, v: float, delta: float, dt: float, mu_v: float, beta_v: float, kd: float,
             slope: float, db0: float, w_now: float, c0: float, c1: float, alpha_p: float, alpha_q: float,
             A: np.ndarray, lo: np.ndarray, s0: int) -> None:  # fmt: skip
    """QP rows of n barriers (services.controller.core: the discrete-time CBF condition, linearised):
    dh/dt = g_e v_bar + g_th omega + g_v beta_v (v_cmd - v) / dt + g_d kd (delta_bar - delta) / dt >= bound,
    bound = -min(alpha(h), h / (share dt)) - shift / dt, or the promise bound for a leader's row."""
    for i in range(n):
        ge, gth, gv, gd = g[0, i], g[1, i], g[2, i], g[3, i]
        a_vc = ge * mu_v + gv * beta_v / dt
        a_w = gth + gd * kd * slope / dt
        const = ge * (1.0 - mu_v) * v - gv * beta_v * v / dt + gd * kd * (db0 - slope * w_now - delta) / dt
        if promise[i]:
            bound = pbound[i]
        else:
            hi = h[i]
            if alpha_q == 1.0:
                alpha = alpha_p * hi
            else:
                alpha = alpha_p * math.copysign(abs(hi) ** alpha_q, hi)
            if hi >= 0.0:
                alpha = min(alpha, hi / (share[i] * dt))
            bound = -alpha - shift[i] / dt
        A[s0 + i, 0] = a_vc * c1
        A[s0 + i, 1] = a_w
        A[s0 + i, 2] = 0.0
        lo[s0 + i] = bound - const - a_vc * c0


# The car model's scalar functions, compiled from the one source in common.models (the plant of every
# simulator), so the check after the step integrates exactly what the simulators integrate.
_speed_response = njit(cache=True)(_models.speed_response)
_lag_response = njit(cache=True)(_models.lag_response)
_arc_step = njit(cache=True)(_models.arc_step)


@njit(cache=True)
def plant_step(x: float, y: float, th: float, v: float, d: float, v_cmd: float, d_cmd: float, dt: float,
               v_min: float, v_max: float, dmax: float, quant: float, tau: float, tau_d: float, a: float, b: float,
               L: float) -> tuple[float, float, float, float, float]:  # fmt: skip
    """common.models.plant_step on plain numbers: (x, y, theta, v, delta) after dt."""
    vc = min(max(v_cmd, v_min), v_max)
    dc = min(max(d_cmd, -dmax), dmax)
    if quant > 0:
        dc = quant * round(dc / quant)
    n = max(1, math.ceil(dt / _models.MAX_SUBSTEP_S - 1e-9))
    h = dt / n
    for _ in range(n):
        v, dist = _speed_response(v, vc, h, tau, a, b)
        d, d_mean = _lag_response(d, dc, h, tau_d)
        x, y, th = _arc_step(x, y, th, dist, dist * math.tan(d_mean) / L)
    return x, y, th, v, d


def plant_args(dyn: _models.CarDynamics) -> tuple[float, ...]:
    """The numbers :func:`plant_step` takes of the car ``dyn``, in its order (v_min .. L), as Python floats."""
    return (
        float(dyn.v_min_mps),
        float(dyn.v_max_mps),
        float(dyn.delta_max_rad),
        float(dyn.steer_quantization_rad),
        float(dyn.speed_lag_s),
        float(dyn.steer_lag_s),
        float(dyn.accel_max_mps2),
        float(dyn.brake_max_mps2),
        float(dyn.wheelbase_m),
    )


@njit(cache=True)
def after_step(x: float, y: float, th: float, v: float, d: float, v_cmd: float, d_cmd: float, dt: float,
               dyn: np.ndarray, l_m: float, grid: np.ndarray, pc: np.ndarray, scratch: np.ndarray,
               W: np.ndarray) -> tuple[float, float, float, float, float, float]:  # fmt: skip
    """The car after holding the command for dt (the plant), and its braking path then, in world coordinates
    into W. ``dyn`` = (v_min, v_max, delta_max, quantization, tau_v, tau_delta, a_max, b_max, L). Returns the
    new state and the path's sag bound."""
    x1, y1, th1, v1, d1 = plant_step(
        x, y, th, v, d, v_cmd, d_cmd, dt, dyn[0], dyn[1], dyn[2], dyn[3], dyn[4], dyn[5], dyn[6], dyn[7], dyn[8]
    )
    sag, _ = braking_path(v1, d1, l_m, dyn[7], dyn[4], dyn[5], dyn[8], False, grid, pc, scratch, scratch)
    c, s = math.cos(th1), math.sin(th1)
    for j in range(pc.shape[0]):
        W[j, 0] = c * pc[j, 0] - s * pc[j, 1] + x1
        W[j, 1] = s * pc[j, 0] + c * pc[j, 1] + y1
    return x1, y1, th1, v1, d1, sag


@njit(cache=True)
def easy_qp(A: np.ndarray, lo: np.ndarray, up: np.ndarray, p_diag: np.ndarray, z_nom: np.ndarray, tol: float,
            z: np.ndarray) -> int:  # fmt: skip
    """The QP min 1/2 (z - z_nom)' P (z - z_nom), lo <= A z <= up, P diagonal, when it is easy: 0 if z_nom is
    feasible (it is the optimum); 1 if exactly one row is violated and the P-projection of z_nom onto that
    row's bound, z = z_nom + P^-1 a (b - a z_nom) / (a' P^-1 a), satisfies every row (then it is the optimum:
    the KKT conditions hold with that row active and a multiplier of the right sign); -1 otherwise."""
    m = A.shape[0]
    worst = -1
    n_bad = 0
    b = 0.0
    for i in range(m):
        az = A[i, 0] * z_nom[0] + A[i, 1] * z_nom[1] + A[i, 2] * z_nom[2]
        if az < lo[i] or az > up[i]:
            n_bad += 1
            worst = i
            b = lo[i] if az < lo[i] else up[i]
    for k in range(3):
        z[k] = z_nom[k]
    if n_bad == 0:
        return 0
    if n_bad > 1:
        return -1
    a0, a1, a2 = A[worst, 0], A[worst, 1], A[worst, 2]
    den = a0 * a0 / p_diag[0] + a1 * a1 / p_diag[1] + a2 * a2 / p_diag[2]
    if den <= 0.0:
        return -1
    lam = (b - (a0 * z_nom[0] + a1 * z_nom[1] + a2 * z_nom[2])) / den
    z[0] = z_nom[0] + a0 / p_diag[0] * lam
    z[1] = z_nom[1] + a1 / p_diag[1] * lam
    z[2] = z_nom[2] + a2 / p_diag[2] * lam
    for i in range(m):
        az = A[i, 0] * z[0] + A[i, 1] * z[1] + A[i, 2] * z[2]
        if az < lo[i] - tol or az > up[i] + tol:
            return -1
    return 1


@njit(cache=True)
def project_walk(ax: np.ndarray, ay: np.ndarray, abx: np.ndarray, aby: np.ndarray, inv: np.ndarray,
                 s: np.ndarray, length: float, x: float, y: float, hint: int,
                 max_walk: int) -> tuple[int, float, float]:  # fmt: skip
    """common.track.Track.project_local compiled: walk from segment ``hint`` to the neighbour that is closer
    until none is. Returns (segment, arc length, signed lateral offset), or segment -1 when it walked
    max_walk segments (the caller falls back to the windowed search)."""
    n = ax.size
    i = hint % n

    def d2(j: int) -> float:
        j = j % n
        t = ((x - ax[j]) * abx[j] + (y - ay[j]) * aby[j]) * inv[j]
        t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
        dx = ax[j] + t * abx[j] - x
        dy = ay[j] + t * aby[j] - y
        return dx * dx + dy * dy

    best = d2(i)
    moved = 0
    for direction in (1, -1):
        moved = 0
        while moved < max_walk:
            d = d2(i + direction)
            if d >= best:
                break
            best = d
            i += direction
            moved += 1
        if moved:
            break
    if moved >= max_walk:
        return -1, 0.0, 0.0
    i = i % n
    t = ((x - ax[i]) * abx[i] + (y - ay[i]) * aby[i]) * inv[i]
    t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
    px, py = ax[i] + t * abx[i], ay[i] + t * aby[i]
    seg_len = math.sqrt(1.0 / inv[i])
    lat = (abx[i] * (y - py) - aby[i] * (x - px)) / seg_len
    return i, (s[i] + t * seg_len) % length, lat


@njit(cache=True)
def plan_point(px: np.ndarray, py: np.ndarray, ph: np.ndarray, ds: float, length: float,
               s_m: float) -> tuple[float, float, float]:  # fmt: skip
    """services.controller.plan.LateralPlan.point_at compiled: (x, y, heading) at centreline arc length s."""
    n = px.size
    u = (s_m % length) / ds
    i = int(u) % n
    j = (i + 1) % n
    f = u - int(u)
    dh = (ph[j] - ph[i] + math.pi) % (2 * math.pi) - math.pi
    return (1 - f) * px[i] + f * px[j], (1 - f) * py[i] + f * py[j], ph[i] + f * dh


@njit(cache=True)
def clf_row(x: float, y: float, th: float, l_m: float, xr: float, yr: float, hr: float, v_ref: float,
            omega_ref: float, q_x: float, q_y: float, q_th: float,
            eps: float) -> tuple[float, float, float]:  # fmt: skip
    """services.controller.barriers.tracking_errors + clf_row compiled: (g_v, g_w, bound) of V' <= -eps V + s."""
    px, py = x + l_m * math.cos(th), y + l_m * math.sin(th)
    cr, sr = math.cos(hr), math.sin(hr)
    ddx, ddy = px - xr, py - yr
    ex = cr * ddx + sr * ddy
    ey = -sr * ddx + cr * ddy
    et = (th - hr + math.pi) % (2 * math.pi) - math.pi
    ce, se = math.cos(et), math.sin(et)
    V = 0.5 * (q_x * ex * ex + q_y * ey * ey + q_th * et * et)
    g_v = q_x * ex * ce + q_y * ey * se
    g_w = -q_x * ex * l_m * se + q_y * ey * l_m * ce + q_th * et
    c = -q_x * ex * v_ref + omega_ref * ex * ey * (q_x - q_y) - q_th * et * omega_ref
    return g_v, g_w, -c - eps * V


@njit(cache=True)
def row_margins(A: np.ndarray, lo: np.ndarray, up: np.ndarray, z: np.ndarray, s0: int, m: int,
                margin: np.ndarray, active: np.ndarray, i_pos: int, i_neg: int) -> bool:  # fmt: skip
    """Row value minus lower bound of the m barrier rows from s0 at z (inf for inert rows), whether each is
    active (within 1e-7), and whether a steering-limit row (i_pos upper, i_neg lower) is active."""
    for j in range(m):
        i = s0 + j
        if lo[i] > -1e29:
            mg = A[i, 0] * z[0] + A[i, 1] * z[1] + A[i, 2] * z[2] - lo[i]
        else:
            mg = np.inf
        margin[j] = mg
        active[j] = mg < 1e-7
    ap = A[i_pos, 0] * z[0] + A[i_pos, 1] * z[1] + A[i_pos, 2] * z[2]
    an = A[i_neg, 0] * z[0] + A[i_neg, 1] * z[1] + A[i_neg, 2] * z[2]
    return abs(z[1]) > 1e-9 and (up[i_pos] - ap < 1e-7 or an - lo[i_neg] < 1e-7)


@njit(cache=True)
def window_min(a: np.ndarray, i: int, w: int) -> float:
    """min(a[i], ..., a[i + w - 1]) round the closed circuit."""
    n = a.size
    best = a[i % n]
    for k in range(1, w):
        v = a[(i + k) % n]
        if v < best:
            best = v
    return best


@njit(cache=True)
def pair_row(P: np.ndarray, Pth: np.ndarray, Pv: np.ndarray, Pd: np.ndarray, Q: np.ndarray, ce: float, se: float,
             g: np.ndarray) -> tuple[float, float, float]:  # fmt: skip
    """Distance between this car's braking path P and another's Q, and the gradient of d2 with respect to this
    car's state into g = (g_e, g_th, g_v, g_d) (the other's nearest point o held). Returns (d2, ox, oy)."""
    d2, ox, oy, k, t = polyline_gap(P, Q)
    w0 = 1.0 - t
    qx = w0 * P[k, 0] + t * P[k + 1, 0]
    qy = w0 * P[k, 1] + t * P[k + 1, 1]
    gx = 2.0 * (qx - ox)
    gy = 2.0 * (qy - oy)
    g[0] = gx * ce + gy * se
    g[1] = gx * (w0 * Pth[k, 0] + t * Pth[k + 1, 0]) + gy * (w0 * Pth[k, 1] + t * Pth[k + 1, 1])
    g[2] = gx * (w0 * Pv[k, 0] + t * Pv[k + 1, 0]) + gy * (w0 * Pv[k, 1] + t * Pv[k + 1, 1])
    g[3] = gx * (w0 * Pd[k, 0] + t * Pd[k + 1, 0]) + gy * (w0 * Pd[k, 1] + t * Pd[k + 1, 1])
    return d2, ox, oy


def warm_up() -> None:
    """Load every kernel (numba's on-disk cache, or a compile on first use) by calling it once on dummy data:
    a process that controls a car does this before it says it is alive, so its first step is not 0.5 s late."""
    ns = N_SAMPLES
    P, a, b, c = (np.zeros((ns, 2)) for _ in range(4))
    W, Wth, Wv, Wd = (np.zeros((ns, 2)) for _ in range(4))
    braking_path(0.3, 0.1, 0.04, 3.0, 0.1, 0.05, 0.06, True, GRID, P, a, b)
    to_world(P, a, b, 0.0, 0.0, 0.0, W, Wth, Wv, Wd)
    obs = np.zeros((1, 2)) + 1.0
    r = np.ones(1) * 0.1
    work = np.zeros((5, 8))
    sel = np.zeros(8, dtype=np.int64)
    static_rows(
        W, Wth, Wv, Wd, 1.0, 0.0, obs, r, obs, obs, 0.1, 0.3, 2, work, sel, np.zeros(8, np.int8), np.zeros((8, 2))
    )
    out = np.zeros((8, 1))
    circle_rows(W, Wth, Wv, Wd, obs[:, 0], obs[:, 1], r, out)
    pair_row(W, Wth, Wv, Wd, W + 1.0, 1.0, 0.0, np.zeros(4))
    dyn = np.array([0.0, 0.8, 0.45, 0.0, 0.1, 0.05, 2.5, 3.0, 0.06])
    after_step(0.0, 0.0, 0.0, 0.3, 0.1, 0.3, 0.0, 0.01, dyn, 0.04, GRID, P, a, W)
    A = np.zeros((3, 3))
    A[0, 0] = A[1, 1] = A[2, 2] = 1.0
    lo, up = -np.ones(3), np.ones(3)
    z = np.zeros(3)
    easy_qp(A, lo, up, np.ones(3), np.zeros(3), 1e-7, z)
    m = np.zeros(3)
    row_margins(A, lo, up, z, 0, 3, m, np.zeros(3, np.bool_), 0, 1)
    h = np.zeros(2)
    g = np.zeros((4, 2))
    assemble(h, g, np.ones(2), np.zeros(2), np.zeros(2, np.bool_), np.zeros(2), 0, 0.1, 0.0, 0.01, 1.0, 1.0, 1.0, 1.0,
             0.0, 0.0, 0.0, 1.0, 3.0, 1.0, np.zeros((2, 3)), np.zeros(2), 0)  # fmt: skip
    x = np.arange(4.0)
    project_walk(x, x, x + 1, x, x + 1, x, 4.0, 0.1, 0.1, 0, 40)
    plan_point(x, x, x, 1.0, 4.0, 0.5)
    clf_row(0.0, 0.0, 0.0, 0.04, 0.1, 0.0, 0.0, 0.4, 0.0, 1.0, 50.0, 1.0, 2.0)
    window_min(x, 1, 2)
