"""The controller's QP solvers behind one small protocol: min 1/2 z'Pz + q'z s.t. l <= Az <= u (no I/O).

Three backends: the project's compiled dual active-set method for this QP (services.controller.qp_kernel:
three variables, diagonal P; the compiled controller step calls it itself, this object is for tests and
benchmarks), DAQP (a dual active-set method, exact on these small dense QPs) and OSQP (ADMM with
polishing, one persistent workspace per car with a fixed dense sparsity pattern). Either way a step whose
nominal input already satisfies every row returns it without a solve (it is the optimum), a solution is
accepted only with the solver's "solved" status, and every row is re-checked to ``check_tolerance``.
Bounds of magnitude >= 1e30 mean "none".
"""

from __future__ import annotations

import inspect
import math
import sys
from typing import Protocol

import numpy as np
from numba import njit

from common import kernel_cache
from common.config import ControllerParams
from services.controller import qp_kernel as QK
from services.controller.qp_kernel import rows_hold

kernel_cache.configure()  # before the decorators: this version's cache directory (common.kernel_cache)

INF = 1e30
STATUS = ("solved", "infeasible", "solver_failed", "check_failed")  # of qp_kernel's codes


class QPSolver(Protocol):
    def solve(
        self,
        P: np.ndarray,
        q: np.ndarray,
        A: np.ndarray,
        lo: np.ndarray,
        up: np.ndarray,
        z_nom: np.ndarray,
        tol: float,
    ) -> tuple[str, np.ndarray, int]:
        """Returns (status, z, iterations); status is "solved", "infeasible", "solver_failed" or
        "check_failed"."""
        ...


def _feasible(A: np.ndarray, lo: np.ndarray, up: np.ndarray, z: np.ndarray, tol: float) -> bool:
    Az = A @ z
    return bool(np.all(Az >= lo - tol) and np.all(Az <= up + tol))


@njit(cache=True)
def daqp_inputs(lo: np.ndarray, up: np.ndarray, sense: np.ndarray, lo_out: np.ndarray, up_out: np.ndarray) -> None:
    """DAQP's bounds (copies: the solver may work on them in place) and constraint types: 5 (equality) where
    lo == up, 0 (inequality) elsewhere."""
    for i in range(lo.shape[0]):
        lo_out[i] = lo[i]
        up_out[i] = up[i]
        sense[i] = 5 if lo[i] == up[i] else 0


@njit(cache=True)
def finite(z: np.ndarray) -> bool:
    for i in range(z.shape[0]):
        if not math.isfinite(z[i]):
            return False
    return True


def _positional_defaults(fn: object) -> tuple | None:
    """The defaults of daqp.solve's parameters after ``sense`` and before ``iter_limit``. Passed by position
    (the very default objects) with iter_limit after them, the call is the keyword call without its keyword
    parsing (about half of the call's cost here). None if the signature is not the expected one."""
    try:
        params = list(inspect.signature(fn).parameters.values())  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    names = [p.name for p in params]
    if names[:6] != ["H", "f", "A", "bupper", "blower", "sense"] or "iter_limit" not in names:
        return None
    k = names.index("iter_limit")
    if any(p.kind is not p.POSITIONAL_OR_KEYWORD or p.default is p.empty for p in params[6 : k + 1]):
        return None
    return tuple(p.default for p in params[6:k])


class DaqpSolver:
    """DAQP on the dense QP (0 failures on feasible captured QPs), cold-started every solve."""

    def __init__(self, iter_limit: int = 1000) -> None:
        import daqp

        self._daqp_solve = daqp.solve
        self.iter_limit = iter_limit
        self._defaults = _positional_defaults(daqp.solve)
        self._m = -1

    def _buffers(self, m: int) -> None:
        self._m = m
        self._sense = np.zeros(m, dtype=np.intc)
        self._lo, self._up = np.zeros(m), np.zeros(m)

    def solve(self, P, q, A, lo, up, z_nom, tol):  # type: ignore[no-untyped-def]
        if rows_hold(A, lo, up, z_nom, 0.0):
            return "solved", z_nom, 0
        if lo.shape[0] != self._m:
            self._buffers(lo.shape[0])
        daqp_inputs(lo, up, self._sense, self._lo, self._up)
        if self._defaults is not None:
            x, _, exitflag, info = self._daqp_solve(
                P, q, A, self._up, self._lo, self._sense, *self._defaults, self.iter_limit
            )
        else:
            x, _, exitflag, info = self._daqp_solve(
                P, q, A, self._up, self._lo, self._sense, iter_limit=self.iter_limit
            )
        iters = int(info.get("iterations", 0)) if isinstance(info, dict) else 0
        z = np.asarray(x, dtype=float)
        if exitflag == -1:
            return "infeasible", z, iters
        if exitflag < 1 or not finite(z):
            return "solver_failed", z, iters
        if not rows_hold(A, lo, up, z, tol):
            return "check_failed", z, iters
        return "solved", z, iters


class ActiveSetSolver:
    """The compiled dual active-set method (services.controller.qp_kernel.solve_qp) behind the protocol: what
    the compiled step does with ``controller.solver = "active_set"``, callable from Python."""

    def __init__(self, max_iter: int = QK.MAX_ITER) -> None:
        self.max_iter = max_iter

    def solve(self, P, q, A, lo, up, z_nom, tol):  # type: ignore[no-untyped-def]
        if rows_hold(A, lo, up, z_nom, 0.0):
            return "solved", z_nom, 0
        z = np.empty(3)
        code, iters = QK.solve_qp(A, lo, up, np.ascontiguousarray(np.diagonal(P)), q, tol, z, self.max_iter)
        return STATUS[code], z, iters


class _NullWriter:
    """A sys.stdout stand-in that drops text (OSQP 1.x prints "Polishing not needed" through Python)."""

    def write(self, text: str) -> int:
        return len(text)

    def flush(self) -> None:
        pass


class OsqpSolver:
    """OSQP with a persistent workspace: numeric update + warm start each step, polished solutions."""

    def __init__(self, P: np.ndarray, m: int, params: ControllerParams) -> None:
        import osqp
        import scipy.sparse as sp

        self._osqp = osqp
        self._solved = osqp.SolverStatus.OSQP_SOLVED
        self._infeasible = (
            osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE,
            osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE,
        )
        self.m = m
        self.eps_tight = params.solver_eps
        self.eps = max(params.solver_eps, 1e-6)
        indptr = np.arange(0, 3 * m + 1, m)
        indices = np.tile(np.arange(m), 3)
        A0 = sp.csc_matrix((np.zeros(3 * m), indices, indptr), shape=(m, 3))
        self._solver = osqp.OSQP()
        self._solver.setup(
            sp.csc_matrix(P),
            np.zeros(3),
            A0,
            np.full(m, -INF),
            np.full(m, INF),
            verbose=False,
            eps_abs=self.eps,
            eps_rel=self.eps,
            eps_prim_inf=1e-7,
            eps_dual_inf=1e-7,
            max_iter=params.solver_max_iter,
            polishing=True,
            warm_starting=True,
            adaptive_rho=True,
        )
        self._ws = self._solver._solver
        self._null = _NullWriter()

    def _run(self) -> None:
        saved = sys.stdout
        sys.stdout = self._null  # type: ignore[assignment]
        try:
            self._ws.solve()
        finally:
            sys.stdout = saved

    def solve(self, P, q, A, lo, up, z_nom, tol):  # type: ignore[no-untyped-def]
        if _feasible(A, lo, up, z_nom, 0.0):
            return "solved", z_nom, 0
        ws = self._ws
        ws.update_data_vec(q=q, l=lo, u=up)
        ws.update_data_mat(P_x=None, P_i=None, A_x=np.asfortranarray(A).ravel(order="F"), A_i=None)
        self._run()
        iters = int(ws.info.iter)
        status = ws.info.status_val
        if status == self._solved and ws.info.status_polish == -1:
            self._solver.update_settings(eps_abs=self.eps_tight, eps_rel=self.eps_tight)
            self._run()
            self._solver.update_settings(eps_abs=self.eps, eps_rel=self.eps)
            iters += int(ws.info.iter)
            status = ws.info.status_val
        if status != self._solved:
            # A warm start from a very different active set can mislead the infeasibility test: retry cold.
            ws.warm_start(x=np.zeros(3), y=np.zeros(self.m))
            self._solver.update_settings(eps_abs=self.eps_tight, eps_rel=self.eps_tight)
            self._run()
            self._solver.update_settings(eps_abs=self.eps, eps_rel=self.eps)
            iters += int(ws.info.iter)
            status = ws.info.status_val
        z = np.array(ws.solution.x)
        if status != self._solved or not np.isfinite(z).all():
            return ("infeasible" if status in self._infeasible else "solver_failed"), z, iters
        if not _feasible(A, lo, up, z, tol):
            return "check_failed", z, iters
        return "solved", z, iters


def make_solver(name: str, P: np.ndarray, m: int, params: ControllerParams) -> QPSolver:
    """The backend named by ``controller.solver``."""
    if name == "osqp":
        return OsqpSolver(P, m, params)
    if name == "active_set":
        return ActiveSetSolver()
    return DaqpSolver()
