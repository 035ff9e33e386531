"""The controller's QP solved exactly by a compiled dual active-set method (numba, cached on disk; no I/O).

The QP of every controller step (services.controller.core) is

    minimise 1/2 z'Pz + q'z   subject to   lo <= A z <= up,      z = (u1, omega, s) in R^3,

P diagonal and positive, up to a few dozen rows; a bound of magnitude >= 1e30 is "none", a row with
lo == up an equality. :func:`solve_qp` is the dual method of Goldfarb and Idnani (1983), the family DAQP
belongs to, specialised to three variables and a diagonal P:

* Scaled variables y = P^(1/2) z turn the cost into 1/2 |y - y0|^2 (y0 = -P^(-1/2) q, the unconstrained
  optimum) and row i into b_i'y with b_i = P^(-1/2) a_i: the QP is the projection of y0 onto the polyhedron.
* Each side of a row is a one-sided constraint n'y >= c (n = b_i, c = lo_i; or n = -b_i, c = -up_i). The
  method starts at y0 with no active constraint (dual feasible) and repeats: take the most violated
  constraint p (the largest violation over |b_p|; equalities first), and move the primal point along
  z = (I - Q1 Q1') n_p (the part of n_p orthogonal to the active normals N = Q1 R, recomputed by
  Gram-Schmidt each time: at most three columns) while the multipliers u of the active constraints change
  by -t r, r = R^(-1) Q1' n_p, and p's own multiplier by +t. The step t is the smaller of the full step
  t2 = -s_p / |z|^2 (s_p = n_p'y - c_p < 0: p becomes active and joins the set) and the partial step t1 =
  min u_j / r_j over the active inequalities with r_j > 0 (one of them would turn negative: it leaves the
  set, and the step goes on with the same p). With z = 0 (n_p in the span of the active normals: parallel
  rows, or three active ones) only the dual step is taken. Equalities join the set but never leave it; their
  multipliers are free. The dual objective grows with every constraint added, so the method terminates;
  it is also bounded by ``max_iter`` additions and removals.
* Infeasible: a violated p for which both steps are unbounded (z = 0 and no active inequality with r_j >
  0): n_p = N r with r_j <= 0 on the active inequalities, so every point that satisfies the active
  constraints has n_p'y <= r'c = n_p'y_now < c_p (Farkas): none satisfies them and p together. A row with
  b = 0 and a violated bound is infeasible at once.

It stops when no constraint is violated by more than ``TOL_PRIMAL``. There the KKT conditions hold: P z + q
= A' lambda (stationarity, by construction: y - y0 = N u over the active set), lambda_i >= 0 at an active
lower bound, <= 0 at an active upper bound, free at an equality (dual feasibility, kept by every step),
lambda_i = 0 on the rows not active (complementarity: inactive rows have no multiplier), and lo - TOL_PRIMAL
<= A z <= up + TOL_PRIMAL (primal feasibility). As in services.controller.qp, the solution is accepted only
if every row holds to the check tolerance (:func:`rows_hold`) and z is finite; the status codes are those
of services.controller.step_kernels.STATUS: solved, infeasible, solver_failed, check_failed.

Scope: the tolerances are absolute in row units, as the check's, for rows at the controller's scale (row
norms up to about 1e2; the controller's are below 4). Nearly parallel rows, rows repeated, more rows active
at the optimum than variables and rows nearly parallel to an equality are handled (tests/test_controller_qp.py);
two equalities nearly parallel to each other (an angle below about 1e-7) make the intermediate multipliers
huge and can end in a wrong "infeasible" (the backup then acts); the controller's equalities, the slack fixed
at 0 and cbf's curvature row, are orthogonal.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from common import kernel_cache

kernel_cache.configure()  # before the decorators: this version's cache directory (common.kernel_cache)

INF = 1e30  # bounds of at least this magnitude are "none"
SOLVED, INFEASIBLE, SOLVER_FAILED, CHECK_FAILED = range(4)  # = step_kernels.STATUS[:4]
TOL_PRIMAL = 1e-7  # largest row violation (row units) left at the solution: a tenth of the 1e-6 check
EPS_DEPENDENT = 1e-10  # |z| <= EPS_DEPENDENT |n_p|: n_p lies in the span of the active normals
MAX_ITER = 200  # additions and removals of active constraints (the captured QPs need a few)


@njit(cache=True)
def rows_hold(A: np.ndarray, lo: np.ndarray, up: np.ndarray, z: np.ndarray, tol: float) -> bool:
    """lo - tol <= A z <= up + tol on every row (A has 3 columns); False for a NaN in z."""
    for i in range(A.shape[0]):
        az = A[i, 0] * z[0] + A[i, 1] * z[1] + A[i, 2] * z[2]
        if not (az >= lo[i] - tol and az <= up[i] + tol):
            return False
    return True


@njit(cache=True)
def _factor(nrm: np.ndarray, k: int, Q: np.ndarray, R: np.ndarray) -> None:
    """N = Q1 R for the k active normals (rows of nrm): Gram-Schmidt, each vector orthogonalised twice
    (nearly parallel rows), Q1's vectors the rows of Q, R upper triangular."""
    for j in range(k):
        v0, v1, v2 = nrm[j, 0], nrm[j, 1], nrm[j, 2]
        for i in range(j):
            R[i, j] = 0.0
        for _ in range(2):
            for i in range(j):
                c = Q[i, 0] * v0 + Q[i, 1] * v1 + Q[i, 2] * v2
                R[i, j] += c
                v0 -= c * Q[i, 0]
                v1 -= c * Q[i, 1]
                v2 -= c * Q[i, 2]
        rr = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        R[j, j] = rr
        Q[j, 0], Q[j, 1], Q[j, 2] = v0 / rr, v1 / rr, v2 / rr


@njit(cache=True)
def solve_qp(A: np.ndarray, lo: np.ndarray, up: np.ndarray, p_diag: np.ndarray, q: np.ndarray, tol: float,
             z: np.ndarray, max_iter: int) -> tuple[int, int]:  # fmt: skip
    """min 1/2 z'diag(p_diag)z + q'z s.t. lo <= A z <= up (see the module docstring), z into ``z``. Returns
    (status, iterations): SOLVED (every row holds to ``tol``), INFEASIBLE, SOLVER_FAILED (``max_iter``
    steps taken, or z not finite) or CHECK_FAILED (a row violated by more than ``tol``). Iterations: the steps
    (each adds or removes an active constraint) and the final pass that finds no row violated."""
    m = A.shape[0]
    d0, d1, d2 = 1.0 / math.sqrt(p_diag[0]), 1.0 / math.sqrt(p_diag[1]), 1.0 / math.sqrt(p_diag[2])
    y = np.empty(3)
    y[0], y[1], y[2] = -q[0] * d0, -q[1] * d1, -q[2] * d2
    nrm = np.empty((3, 3))  # active normals n_j (scaled space), as rows
    Q = np.empty((3, 3))
    R = np.empty((3, 3))
    u = np.empty(3)  # their multipliers (>= 0 for inequalities)
    row = np.full(3, -1, dtype=np.int64)
    eq = np.zeros(3, dtype=np.bool_)
    in_set = np.zeros(m, dtype=np.bool_)
    w = np.empty(3)
    r = np.empty(3)
    k = 0
    it = 0
    status = SOLVER_FAILED
    while True:
        # ---- the most violated constraint (equalities first), its side as n'y >= c
        p = -1
        p_eq = False
        best = 0.0
        sg = 1.0
        for i in range(m):
            if in_set[i]:
                continue
            a0, a1, a2 = A[i, 0], A[i, 1], A[i, 2]
            av = a0 * d0 * y[0] + a1 * d1 * y[1] + a2 * d2 * y[2]
            li, ui = lo[i], up[i]
            is_eq = li == ui and abs(li) < INF
            if li > -INF and av < li - TOL_PRIMAL:
                viol, side = li - av, 1.0
            elif ui < INF and av > ui + TOL_PRIMAL:
                viol, side = av - ui, -1.0
            else:
                continue
            bn = math.sqrt((a0 * d0) ** 2 + (a1 * d1) ** 2 + (a2 * d2) ** 2)
            if bn == 0.0:
                status = INFEASIBLE  # 0 >= lo > 0 or 0 <= up < 0
                break
            score = viol / bn
            if (is_eq and not p_eq) or (is_eq == p_eq and score > best):
                p, p_eq, best, sg = i, is_eq, score, side
        if status == INFEASIBLE:
            break
        if p < 0:
            status = SOLVED
            it += 1  # the pass that found every row satisfied (counted as DAQP counts its iterations)
            break
        n0, n1, n2 = sg * A[p, 0] * d0, sg * A[p, 1] * d1, sg * A[p, 2] * d2
        c_p = sg * (lo[p] if sg > 0 else up[p])
        nn = n0 * n0 + n1 * n1 + n2 * n2
        s = n0 * y[0] + n1 * y[1] + n2 * y[2] - c_p  # < 0
        u_p = 0.0
        added = False
        while not added:
            it += 1
            if it > max_iter:
                break
            # z = (I - Q1 Q1') n_p (twice: nearly parallel rows), r = R^-1 Q1' n_p
            z0, z1, z2 = n0, n1, n2
            for j in range(k):
                w[j] = 0.0
            for _ in range(2):
                for j in range(k):
                    cj = Q[j, 0] * z0 + Q[j, 1] * z1 + Q[j, 2] * z2
                    w[j] += cj
                    z0 -= cj * Q[j, 0]
                    z1 -= cj * Q[j, 1]
                    z2 -= cj * Q[j, 2]
            for j in range(k - 1, -1, -1):
                acc = w[j]
                for i in range(j + 1, k):
                    acc -= R[j, i] * r[i]
                r[j] = acc / R[j, j]
            zz = z0 * z0 + z1 * z1 + z2 * z2
            t2 = math.inf if zz <= EPS_DEPENDENT * EPS_DEPENDENT * nn else -s / zz
            t1 = math.inf
            drop = -1
            for j in range(k):
                if not eq[j] and r[j] > 0.0 and u[j] / r[j] < t1:
                    t1 = u[j] / r[j]
                    drop = j
            if math.isinf(t1) and math.isinf(t2):
                status = INFEASIBLE
                break
            t = min(t1, t2)
            if not math.isinf(t2):
                y[0] += t * z0
                y[1] += t * z1
                y[2] += t * z2
                s += t * zz
            for j in range(k):
                u[j] -= t * r[j]
            u_p += t
            if t2 <= t1:  # full step: p joins the active set
                nrm[k, 0], nrm[k, 1], nrm[k, 2] = n0, n1, n2
                u[k], row[k], eq[k] = u_p, p, p_eq
                in_set[p] = True
                k += 1
                added = True
            else:  # partial step: the active inequality ``drop`` leaves the set
                in_set[row[drop]] = False
                for j in range(drop, k - 1):
                    nrm[j, 0], nrm[j, 1], nrm[j, 2] = nrm[j + 1, 0], nrm[j + 1, 1], nrm[j + 1, 2]
                    u[j], row[j], eq[j] = u[j + 1], row[j + 1], eq[j + 1]
                k -= 1
            _factor(nrm, k, Q, R)
        if not added:
            break
    z[0], z[1], z[2] = d0 * y[0], d1 * y[1], d2 * y[2]
    if status != SOLVED:
        return status, it
    if not (math.isfinite(z[0]) and math.isfinite(z[1]) and math.isfinite(z[2])):
        return SOLVER_FAILED, it
    if not rows_hold(A, lo, up, z, tol):
        return CHECK_FAILED, it
    return SOLVED, it
