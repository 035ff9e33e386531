"""A nominal that goes round: the reference line's lateral offset, chosen per obstacle before any barrier
has to act (pure numpy, precomputed per track and obstacle layout).

A barrier alone steers a car around an obstacle only once the obstacle is close; with the thesis' nominal
aimed straight at it, a slow car or a strong alpha leaves the QP balanced against the obstacle and the car
stops in front of it (trapped). Here every obstacle on or near the reference line gets a side, the one with
the wider gap, and the reference line is moved over to pass it with ``clearance`` beyond the barrier radius:

    n_ref(s) = base + sum of smooth bumps (raised cosine ramps of ``ramp_in_m`` before and ``ramp_out_m``
    after a plateau beside the obstacle), clipped to the lane minus the body and margin.

Where two obstacles want opposite sides too close together the ramps overlap and the clipped envelope
passes between them; the barriers still guarantee safety, the plan only makes progress likely.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from common.geometry import Circle, Track

if TYPE_CHECKING:
    from scipy.spatial import cKDTree
from common.models import CarDynamics, stopping_distance

#: How far inside every bound the unconstrained smooth line must lie for the smoothing QP to skip polishing [m]
#: (OSQP's tolerances are 1e-7; well inside, no bound is in the active set OSQP guesses).
POLISH_MARGIN_M = 1e-6


@dataclass(frozen=True)
class LateralPlan:
    """Reference line as a lateral offset per centreline station, with its geometry (arrays of shape (N,))."""

    offset_m: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    heading_rad: np.ndarray
    curvature_1pm: np.ndarray
    ds_m: float
    length_m: float

    def index(self, s_m: float) -> int:
        return int((s_m % self.length_m) / self.ds_m) % self.offset_m.size

    def offset_at(self, s_m: float) -> float:
        """n_ref(s), linearly interpolated (m, left +)."""
        u = (s_m % self.length_m) / self.ds_m
        i = int(u) % self.offset_m.size
        j = (i + 1) % self.offset_m.size
        f = u - int(u)
        return float((1 - f) * self.offset_m[i] + f * self.offset_m[j])

    def point_at(self, s_m: float) -> tuple[float, float, float]:
        """(x, y, heading) of the reference line at arc length s of the centreline."""
        u = (s_m % self.length_m) / self.ds_m
        i = int(u) % self.offset_m.size
        j = (i + 1) % self.offset_m.size
        f = u - int(u)
        dh = (self.heading_rad[j] - self.heading_rad[i] + math.pi) % (2 * math.pi) - math.pi
        return (
            float((1 - f) * self.x_m[i] + f * self.x_m[j]),
            float((1 - f) * self.y_m[i] + f * self.y_m[j]),
            float(self.heading_rad[i] + f * dh),
        )

    def curvature_at(self, s_m: float) -> float:
        return float(self.curvature_1pm[self.index(s_m)])


@dataclass(frozen=True)
class _Pass:
    """An obstacle to pass: arc length, half length of the plateau beside it, target offsets per side."""

    s_m: float
    half_m: float
    n_m: float  # the obstacle centre's lateral offset
    left_m: float | None  # offset passing on its left (None: no room)
    right_m: float | None
    room_left_m: float
    room_right_m: float


def _passes(
    track: Track,
    obstacles: list[Circle],
    base: float,
    pass_radius: float,
    keep_m: float,
    clearance: float,
    extra: float,
) -> list[_Pass]:
    """Obstacles near the reference line, with the offsets that pass them on either side: ``clearance``
    beyond the barrier radius, plus up to ``extra`` more where the lane leaves room (a wider berth lets a
    small alpha, which slows the car near anything, pass faster)."""
    out = []
    for ob in obstacles:
        pr = track.project(ob.x_m, ob.y_m)
        hl, hr = track.half_widths(pr.index)
        left_lim, right_lim = max(hl - keep_m, 0.0), max(hr - keep_m, 0.0)
        # Tight passages: the lane edge's own barrier radius (keep_m less its 3 cm comfort) is the hard limit.
        left_hard, right_hard = max(hl - keep_m + 0.025, 0.0), max(hr - keep_m + 0.025, 0.0)
        need = ob.radius_m + pass_radius + clearance
        if abs(pr.lateral_m - base) >= need + extra:
            # The reference line already passes clear: it keeps that side, and the berth still bounds the line
            # (which may move towards this obstacle for another one's sake).
            above = base > pr.lateral_m
            out.append(
                _Pass(
                    pr.s_m,
                    ob.radius_m + pass_radius,
                    pr.lateral_m,
                    base if above else None,
                    None if above else base,
                    1.0,
                    1.0,
                )
            )
            continue
        left, right = pr.lateral_m + need, pr.lateral_m - need
        # A side is open when the barrier radius itself (+ 5 mm) fits inside the hard limit; its target takes
        # the full berth as far as the comfortable limit allows, the hard one where it must.
        tight = ob.radius_m + pass_radius + 0.005
        left_ok, right_ok = pr.lateral_m + tight <= left_hard, pr.lateral_m - tight >= -right_hard
        if not left_ok and not right_ok:
            # No side has room even for the barrier radius: take the roomier side as far over as the lane
            # allows (the barriers then find what room there is).
            if left_hard - left >= right + right_hard:
                left_ok = True
            else:
                right_ok = True
        left_lim = max(left_lim, min(pr.lateral_m + tight, left_hard))
        right_lim = max(right_lim, min(-(pr.lateral_m - tight), right_hard))
        left, right = min(left, left_lim), max(right, -right_lim)
        out.append(
            _Pass(
                pr.s_m,
                ob.radius_m + pass_radius,
                pr.lateral_m,
                min(left + extra, left_lim) if left_ok else None,
                max(right - extra, -right_lim) if right_ok else None,
                left_lim - left,
                right + right_lim,
            )
        )
    out.sort(key=lambda p: p.s_m)
    return out


def _choose_sides(passes: list[_Pass], base: float, length: float, max_slope: float) -> list[float]:
    """Pick each obstacle's side by dynamic programming round the closed circuit: minimise the lateral
    travel and the steepness of each change of side (slope of the offset over the free distance between
    two plateaus, above ``max_slope``), and prefer the roomier side. Returns the target offset per pass."""
    n = len(passes)
    options = []
    for p in passes:
        opts = [(t, room) for t, room in ((p.left_m, p.room_left_m), (p.right_m, p.room_right_m)) if t is not None]
        options.append(opts)

    def step_cost(i: int, a: float, j: int, b: float) -> float:
        # Free distance between the two plateaus round the circuit (overlapping plateaus leave none).
        ahead = (passes[j].s_m - passes[i].s_m) % length if j != i else length
        gap = max(ahead - passes[i].half_m - passes[j].half_m, 0.01)
        change = abs(b - a)
        slope = change / max(gap, 1e-3)
        return change + 10.0 * max(slope - max_slope, 0.0) ** 2

    best_total, best_sides = math.inf, None
    for first in range(len(options[0])):
        cost = [math.inf] * len(options[0])
        cost[first] = 0.0
        back: list[list[int]] = []
        for i in range(1, n):
            new = []
            arg = []
            for b, room_b in options[i]:
                cands = [
                    cost[a_i] + step_cost(i - 1, a, i, b) + 0.02 / max(room_b, 0.01)
                    for a_i, (a, _) in enumerate(options[i - 1])
                ]
                k = int(np.argmin(cands))
                new.append(cands[k])
                arg.append(k)
            cost = new
            back.append(arg)
        for last, c_last in enumerate(cost):
            a = options[n - 1][last][0]
            b = options[0][first][0]
            total = c_last + (step_cost(n - 1, a, 0, b) if n > 1 else 0.0) + 0.02 / max(options[0][first][1], 0.01)
            if total < best_total:
                sides = [last]
                for arg in reversed(back):
                    sides.append(arg[sides[-1]])
                sides.reverse()
                if sides[0] == first:
                    best_total, best_sides = total, sides
    assert best_sides is not None
    return [options[i][k][0] for i, k in enumerate(best_sides)]


def plan_offsets(
    track: Track,
    obstacles: list[Circle],
    base_offset_m: float,
    pass_radius_m: float,
    keep_m: float,
    clearance_m: float = 0.03,
    extra_clearance_m: float = 0.03,
    settle_m: float = 0.3,
) -> LateralPlan:
    """Offsets that pass every obstacle near the reference line on a chosen side: the smoothest line
    (least squared second derivative, a pull back to the base offset over about ``settle_m``) that keeps
    out of every obstacle's berth and ``keep_m`` inside the lane edges.

    Sides come from _choose_sides. Beside an obstacle the berth is the circle of radius R = obstacle radius +
    ``pass_radius_m`` (the barrier radius) + ``clearance_m`` (+ up to ``extra_clearance_m`` where the lane
    leaves room) about it: on its left the line keeps n(s) >= n_o + sqrt(R^2 - ((s - s_o)(1 - kappa n_o))^2).
    The line is the solution of one sparse QP over the stations (OSQP), with the berths and the lane as
    bounds; where they cannot all hold (a chicane too tight for the extra clearance) the clearance beyond the
    barrier radius is given up first, then the line meets the bounds as far as it can (the barriers decide)."""
    passes = _passes(track, obstacles, base_offset_m, pass_radius_m, keep_m, clearance_m, extra_clearance_m)
    if not passes:
        return _geometry(track, np.full(track.n, base_offset_m))
    targets = _choose_sides(passes, base_offset_m, track.length_m, max_slope=0.5)
    # The lane bounds are the hard limits (the edge's barrier radius + 5 mm); the comfort keep_m shapes the
    # targets and the middle of the free interval the line is drawn to.
    hi_edge = np.maximum(track.half_left_m - keep_m + 0.025, 0.0)
    lo_edge = -np.maximum(track.half_right_m - keep_m + 0.025, 0.0)
    for extra in (clearance_m + extra_clearance_m, clearance_m, 0.005):
        lo, up = lo_edge.copy(), hi_edge.copy()
        for p, t in zip(passes, targets, strict=True):
            pr_n = p.n_m
            R = p.half_m + extra
            ds = (track.s - p.s_m + track.length_m / 2) % track.length_m - track.length_m / 2
            kap = track.curvature[int(p.s_m / track.ds_m) % track.n]
            d_long = ds * max(1.0 - kap * pr_n, 0.2)
            inside = np.abs(d_long) < R
            bump = np.sqrt(np.maximum(R * R - d_long[inside] ** 2, 0.0))
            if t > pr_n:
                lo[inside] = np.maximum(lo[inside], pr_n + bump)
            else:
                up[inside] = np.minimum(up[inside], pr_n - bump)
        if np.all(lo <= up + 1e-9):
            break
    clash = lo > up
    lo[clash] = up[clash] = 0.5 * (lo[clash] + up[clash])
    lo, up = np.minimum(lo, up), np.maximum(up, lo)
    # Beside obstacles the line is drawn to the middle of the free interval (as much clearance on both sides
    # as there is); elsewhere to the base offset.
    beside = (lo > lo_edge + 1e-9) | (up < hi_edge - 1e-9)
    target = np.where(beside, 0.5 * (lo + up), base_offset_m)
    off = _smooth_line(track, target, lo, up, settle_m)
    return _geometry(track, off)


def _smooth_line(track: Track, base: np.ndarray, lo: np.ndarray, up: np.ndarray, settle_m: float) -> np.ndarray:
    """argmin sum ((n_{i+1} - 2 n_i + n_{i-1}) / ds^2)^2 ds + w sum (n_i - base_i)^2 ds, lo <= n <= up, on the
    closed circuit; w = settle^-4 sets the length over which the line settles on ``base``."""
    import osqp
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    n = track.n
    ds = track.ds_m
    i = np.arange(n)
    D2 = sp.csc_matrix(
        (
            np.concatenate([np.ones(n), -2.0 * np.ones(n), np.ones(n)]) / ds**2,
            (np.concatenate([i, i, i]), np.concatenate([(i - 1) % n, i, (i + 1) % n])),
        ),
        shape=(n, n),
    )
    w = settle_m**-4
    P = (D2.T @ D2) * ds + sp.identity(n, format="csc") * (w * ds)
    q = -w * ds * np.broadcast_to(base, (n,)).astype(float)
    # Polishing (OSQP's refinement on the active set it finds) helps only when a bound is active. When the
    # unconstrained minimiser (P x = -q, P positive definite) lies inside every bound by more than POLISH_MARGIN_M
    # it is the solution, OSQP finds no active set and returns its iterate unpolished either way -- but OSQP 1.x
    # then prints "Polishing not needed" whatever `verbose` says (a line in every tuner trial's output). So
    # polishing is asked for only when that minimiser touches a bound; the result is the same.
    free = spla.spsolve(P.tocsc(), -q)
    polish = not bool(np.all(free > lo + POLISH_MARGIN_M) and np.all(free < up - POLISH_MARGIN_M))
    solver = osqp.OSQP()
    solver.setup(
        sp.triu(P, format="csc"),
        q,
        sp.identity(n, format="csc"),
        lo,
        up,
        verbose=False,
        eps_abs=1e-7,
        eps_rel=1e-7,
        max_iter=20000,
        polishing=polish,
    )
    res = solver.solve(raise_error=False)
    x = np.asarray(res.x, dtype=float)
    if not np.all(np.isfinite(x)):
        x = np.clip(np.broadcast_to(base, (n,)).astype(float), lo, up)
    return np.clip(x, lo, up)


def _geometry(track: Track, off: np.ndarray) -> LateralPlan:
    """Points, heading and curvature of the centreline offset by ``off`` (central differences, periodic)."""
    normal = np.stack([-np.sin(track.heading), np.cos(track.heading)], axis=1)
    xy = track.xy + off[:, None] * normal
    d = np.roll(xy, -1, axis=0) - np.roll(xy, 1, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    seg = np.hypot(*(np.roll(xy, -1, axis=0) - xy).T)
    dh = (np.roll(heading, -1) - np.roll(heading, 1) + np.pi) % (2 * np.pi) - np.pi
    curvature = dh / np.maximum(seg + np.roll(seg, 1), 1e-9)
    return LateralPlan(off, xy[:, 0].copy(), xy[:, 1].copy(), heading, curvature, track.ds_m, track.length_m)


def straight_plan(track: Track, base_offset_m: float) -> LateralPlan:
    """The thesis' reference line: a constant offset from the centreline."""
    return _geometry(track, np.full(track.n, base_offset_m))


def inverse_stopping_distance(dist_m: float, dyn: CarDynamics) -> float:
    """The largest speed whose stopping distance (common.models.stopping_distance) is at most ``dist_m``."""
    d = max(dist_m, 0.0)
    b, tau = dyn.brake_max_mps2, dyn.speed_lag_s
    if math.isinf(b):
        return math.inf if tau <= 0 else d / tau
    knee = b * tau
    if tau > 0 and d <= knee * tau:
        return d / tau
    return math.sqrt(max(2.0 * b * (d - knee * tau) + knee * knee, 0.0))


def _stopping_distances(v: np.ndarray, dyn: CarDynamics) -> np.ndarray:
    """Vectorised common.models.stopping_distance."""
    v = np.maximum(v, 0.0)
    b, tau = dyn.brake_max_mps2, dyn.speed_lag_s
    if math.isinf(b):
        return v * tau
    knee = b * tau
    return np.where(v <= knee, v * tau, (v * v - knee * knee) / (2.0 * b) + knee * tau)


def _lateral(track: Track, tree: cKDTree, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Signed lateral offset of points (M, 2) from the centreline (nearest station's normal), with that
    station's left and right half-widths."""
    _, idx = tree.query(pts)
    normal = np.stack([-np.sin(track.heading[idx]), np.cos(track.heading[idx])], axis=1)
    return np.einsum("ij,ij->i", pts - track.xy[idx], normal), track.half_left_m[idx], track.half_right_m[idx]


def speed_profile(
    plan: LateralPlan,
    track: Track,
    circles: list[tuple[float, float, float]],
    boundary_clear_m: float,
    lead_m: float,
    dyn: CarDynamics,
    v_cap_mps: float,
    alpha_p: float = 3.0,
    alpha_q: float = 1.0,
    settle: float = 0.5,
    samples: int = 24,
) -> np.ndarray:
    """Speed limit per station of the plan so that a car on the reference line keeps its barriers as the
    controller does (pure; computed once per plan). Three limits, then a backward pass:

    1. Room: the straight ray from the station along the reference heading is free for a length Lambda
       (first hit of a barrier circle (x, y, R), or of the lane edge less ``boundary_clear_m``); braking from
       there must fit: D(v) <= Lambda - ``lead_m`` (the barrier point leads the centre by lead_m).
    2. Rate: on the line at speed v each barrier h(s) of the braking path [p + lead e, p + (lead + D(v)) e]
       changes at v dh/ds, and the controller lets it fall no faster than alpha(h): v <= alpha(h) / (-dh/ds)
       where h falls (iterated, since D depends on v).
    3. Lag: D(v_i) <= D(v_{i+1}) + settle * ds, i.e. braking at ``settle`` times the car's rate reaches the
       next station's limit in time (the car cannot slow at once either)."""
    from scipy.spatial import cKDTree

    n = plan.offset_m.size
    e = np.stack([np.cos(plan.heading_rad), np.sin(plan.heading_rad)], axis=1)
    p = np.stack([plan.x_m, plan.y_m], axis=1)
    reach = stopping_distance(v_cap_mps, dyn) + lead_m + 0.05
    lam = np.full(n, reach)
    for ox, oy, R in circles:
        d = p - (ox, oy)
        b = np.einsum("ij,ij->i", e, d)
        c = np.einsum("ij,ij->i", d, d) - R * R
        disc = b * b - c
        hit = np.where(c <= 0.0, 0.0, np.where((b < 0) & (disc > 0), -b - np.sqrt(np.maximum(disc, 0.0)), np.inf))
        lam = np.minimum(lam, hit)
    tree = cKDTree(track.xy)
    sig = np.linspace(0.0, reach, samples)
    pts = p[:, None, :] + sig[None, :, None] * e[:, None, :]
    lat, hl, hr = _lateral(track, tree, pts.reshape(-1, 2))
    lat, hl, hr = lat.reshape(n, samples), hl.reshape(n, samples), hr.reshape(n, samples)
    out = (lat > hl - boundary_clear_m) | (lat < -(hr - boundary_clear_m))
    first = np.where(out.any(axis=1), np.argmax(out, axis=1), samples)
    edge = np.where(first < samples, sig[np.maximum(first - 1, 0)], np.inf)
    lam = np.minimum(lam, edge)
    v = np.array([min(inverse_stopping_distance(x - lead_m, dyn), v_cap_mps) for x in lam])
    if dyn.ideal:
        return np.minimum(np.nan_to_num(v, posinf=v_cap_mps), v_cap_mps)
    ds = plan.ds_m
    a = p + lead_m * e
    prev, nxt = np.roll(np.arange(n), 1), np.roll(np.arange(n), -1)

    # The barrier circles as arrays, and each station's neighbours: (previous, itself, next) stacked.
    cxy = np.array([(ox, oy) for ox, oy, _ in circles], dtype=float).reshape(-1, 2)
    cr2 = np.array([R * R for _, _, R in circles], dtype=float)
    idx3 = np.stack((prev, np.arange(n), nxt))  # (3, n)
    e3, start3 = e[idx3], a[idx3]  # (3, n, 2)
    rel3 = cxy[None, None, :, :] - start3[:, :, None, :]  # (3, n, C, 2)

    def rate_cap(vs: np.ndarray) -> np.ndarray:
        """alpha(h) / (-dh/ds) at every station for speeds vs (each station's h and its neighbours' at the
        station's own speed, so the difference is along s only)."""
        D = _stopping_distances(vs, dyn)
        seg = D[None, :, None] * e3  # (3, n, 2): the braking segment at each of the three stations
        # Each circle's h on the segment: the squared distance from its centre to the nearest point, minus R^2.
        t = np.clip(np.einsum("kicj,kij->kic", rel3, seg) / np.maximum(D * D, 1e-12)[None, :, None], 0.0, 1.0)
        q = start3[:, :, None, :] + t[..., None] * seg[:, :, None, :] - cxy[None, None, :, :]
        h_circles = np.einsum("kicj,kicj->kic", q, q) - cr2  # (3, n, C)
        end = (start3 + seg).reshape(-1, 2)
        lat_e, hl_e, hr_e = _lateral(track, tree, end)
        d_edge = np.minimum(hl_e - lat_e, hr_e + lat_e).reshape(3, n)
        h_edge = d_edge * np.abs(d_edge) - boundary_clear_m**2
        hs = np.concatenate((np.moveaxis(h_circles, 2, 1), h_edge[:, None, :]), axis=1)  # (3, C + 1, n)
        h_prev, h, h_next = hs
        dh = (h_next - h_prev) / (2 * ds)
        falling = (dh < 0) & (h > 0)
        alpha = alpha_p * np.abs(h) ** alpha_q
        cap = np.where(falling, alpha / np.maximum(-dh, 1e-12), np.inf).min(axis=0)
        return np.where((h <= 0).any(axis=0), 0.0, cap)

    # The largest v at each station with v <= 0.8 cap(v) (cap grows as v falls), by bisection.
    lo_v = np.zeros(n)
    hi_v = v.copy()
    ok = hi_v <= 0.8 * rate_cap(hi_v)
    lo_v[ok] = hi_v[ok]
    for _ in range(14):
        mid = 0.5 * (lo_v + hi_v)
        good = mid <= 0.8 * rate_cap(mid)
        lo_v = np.where(good | ok, np.maximum(lo_v, mid), lo_v)
        hi_v = np.where(good | ok, hi_v, mid)
    v = np.maximum(lo_v, 0.05)
    # Backward pass (twice round, the circuit is closed): reach the next station's limit in time.
    Dv = _stopping_distances(v, dyn)
    v = v.copy()
    for _ in range(2):
        for i in range(n - 1, -1, -1):
            j = (i + 1) % n
            lim = Dv[j] + settle * ds
            if Dv[i] > lim:
                Dv[i] = lim
                v[i] = inverse_stopping_distance(lim, dyn)
    return v
