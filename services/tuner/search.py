"""Feasibility-constrained search on the surrogates: the thesis' LP (eq. 5.2), stepped from several starts.

At a point u (normalised, [-1, 1]^d) with J = -f:  min_v  dJ/du . v
    s.t.  dH/du . v + beta H(u) >= 0,   -v_max <= v <= v_max,   u + eta v in [-1, 1]^d.
The step is u + eta v, with eta backtracked (halved) until the *true* model H(u + eta v) >= h_margin
and f does not decrease: the LP only sees H linearised, and eta beta <= 1 keeps the linearised H >= 0,
but curvature can still push the true H below 0, which the backtracking check catches.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linprog

from services.tuner.grbf import GrbfModel
from services.tuner.svm import FeasibilityModel


@dataclass(frozen=True)
class SearchParams:
    """LP search settings (normalised units). beta: gain of beta(H) = beta H; step: initial eta."""

    beta: float = 10.0
    step: float = 0.05
    v_max: float = 1.0
    max_iter: int = 80
    n_starts: int = 8
    min_step: float = 1.0e-4
    h_margin: float = 0.0
    max_backtracks: int = 12
    # Stop when the last ``stall_steps`` accepted steps together improved f by less than f_rtol (1 + |f|)
    # or moved less than x_tol (max-norm): sliding along a curved boundary H = 0 otherwise crawls on.
    f_rtol: float = 1.0e-5
    x_tol: float = 2.0e-3
    stall_steps: int = 5


@dataclass(frozen=True)
class StepResult:
    """One LP step: new point, LP direction v, step length taken (0 = rejected), H and f after."""

    u: NDArray[np.float64]
    v: NDArray[np.float64]
    eta: float
    H: float
    f: float
    lp_status: int


@dataclass(frozen=True)
class SearchResult:
    """Best end point over all starts and the paths (list of (k, d) arrays) for plotting."""

    u: NDArray[np.float64]
    f: float
    H: float
    paths: list[NDArray[np.float64]] = field(default_factory=list)
    lp_solves: int = 0


def lp_direction(
    u: NDArray[np.float64],
    grad_J: NDArray[np.float64],
    grad_H: NDArray[np.float64],
    H: float,
    sp: SearchParams,
    eta: float,
) -> tuple[NDArray[np.float64], int]:
    """Solve the LP (scipy linprog, HiGHS). Returns (v, status); status != 0 means v = 0 (no step)."""
    lo = np.maximum(-sp.v_max, (-1.0 - u) / eta)
    hi = np.minimum(sp.v_max, (1.0 - u) / eta)
    res = linprog(
        c=grad_J,
        A_ub=-grad_H.reshape(1, -1),
        b_ub=np.array([sp.beta * H]),
        bounds=np.column_stack([lo, hi]),
        method="highs",
    )
    if res.status != 0 or res.x is None:
        return np.zeros_like(u), int(res.status)
    return np.asarray(res.x, dtype=float), 0


def lp_step(
    u: NDArray[np.float64], hm: FeasibilityModel, fm: GrbfModel, sp: SearchParams, eta0: float | None = None
) -> StepResult:
    """One step from u: LP direction, then backtracking on eta until H(u') >= h_margin and f(u') >= f(u)."""
    u = np.asarray(u, dtype=float)
    eta = sp.step if eta0 is None else min(eta0, sp.step)
    H0 = float(hm.H(u)[0])
    f0 = float(fm.f(u)[0])
    v, status = lp_direction(u, -fm.grad_f(u), hm.grad_H(u), H0, sp, eta)
    if status != 0 or not np.any(v):
        return StepResult(u, v, 0.0, H0, f0, status)
    for _ in range(sp.max_backtracks + 1):
        cand = np.clip(u + eta * v, -1.0, 1.0)
        Hc = float(hm.H(cand)[0])
        fc = float(fm.f(cand)[0])
        if Hc >= min(sp.h_margin, H0) and fc >= f0:
            return StepResult(cand, v, eta, Hc, fc, status)
        eta *= 0.5
        if eta < sp.min_step:
            break
    return StepResult(u, v, 0.0, H0, f0, status)


def ascend(
    u0: NDArray[np.float64], hm: FeasibilityModel, fm: GrbfModel, sp: SearchParams
) -> tuple[NDArray[np.float64], int]:
    """Repeat LP steps from u0 until the step length collapses or f stalls. Returns path (k, d), LP solves."""
    path = [np.asarray(u0, dtype=float)]
    fs = [float(fm.f(path[0])[0])]
    eta = sp.step
    solves = 0
    for _ in range(sp.max_iter):
        r = lp_step(path[-1], hm, fm, sp, eta)
        solves += 1
        if r.eta == 0.0:
            if eta <= sp.min_step * 2:
                break
            eta *= 0.25  # a rejected step at this length: retry shorter before giving up
            continue
        path.append(r.u)
        fs.append(r.f)
        if len(path) > sp.stall_steps:
            gain = fs[-1] - fs[-1 - sp.stall_steps]
            moved = float(np.max(np.abs(path[-1] - path[-1 - sp.stall_steps])))
            if gain < sp.f_rtol * (1.0 + abs(fs[-1])) or moved < sp.x_tol:
                break
        eta = min(sp.step, 2.0 * r.eta)
    return np.array(path), solves


def search_optimum(
    hm: FeasibilityModel, fm: GrbfModel, starts: NDArray[np.float64], sp: SearchParams
) -> SearchResult | None:
    """Ascend from each start with H >= h_margin; return the end with the highest f (None: no start)."""
    starts = np.atleast_2d(starts)
    ok = starts[hm.H(starts) >= sp.h_margin] if starts.size else starts
    if ok.shape[0] == 0:
        return None
    best: SearchResult | None = None
    paths: list[NDArray[np.float64]] = []
    solves = 0
    for u0 in ok:
        path, n = ascend(u0, hm, fm, sp)
        solves += n
        paths.append(path)
        end = path[-1]
        f_end, H_end = float(fm.f(end)[0]), float(hm.H(end)[0])
        if best is None or f_end > best.f:
            best = SearchResult(end, f_end, H_end)
    assert best is not None
    return SearchResult(best.u, best.f, best.H, paths, solves)


def pick_starts(
    U: NDArray[np.float64],
    y: NDArray[np.float64],
    hm: FeasibilityModel,
    sp: SearchParams,
    rng: np.random.Generator,
) -> NDArray[np.float64]:
    """Starts: the best-scoring samples predicted feasible (half), random predicted-feasible points (rest)."""
    d = U.shape[1]
    pred_ok = hm.H(U) >= sp.h_margin
    order = np.argsort(-y)
    top = U[order][pred_ok[order]][: max(1, sp.n_starts // 2)]
    rand = rng.uniform(-1.0, 1.0, size=(20 * sp.n_starts, d))
    rand = rand[hm.H(rand) >= sp.h_margin][: sp.n_starts - top.shape[0]]
    return np.vstack([top, rand]) if rand.size else top
