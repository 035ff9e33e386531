"""LP search (thesis eq. 5.2): steps stay where the SVM predicts feasible (H >= 0) and climb f."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from services.tuner.grbf import GrbfModel, fit_grbf
from services.tuner.search import SearchParams, ascend, lp_direction, lp_step, search_optimum
from services.tuner.svm import FeasibilityModel, fit_feasibility

PEAK = np.array([0.7, 0.6])  # score peak outside the feasible disc: the search is pushed to the boundary


@pytest.fixture(scope="module")
def models() -> tuple[FeasibilityModel, GrbfModel]:
    rng = np.random.default_rng(11)
    U = rng.uniform(-1, 1, (150, 2))
    feas = (U[:, 0] + 0.2) ** 2 + (U[:, 1] + 0.1) ** 2 < 0.55
    y = 140.0 - 50.0 * np.sum((U - PEAK) ** 2, axis=1)
    return fit_feasibility(U, feas), fit_grbf(U, y)


def _feasible_starts(hm: FeasibilityModel, n: int, seed: int) -> np.ndarray:
    cand = np.random.default_rng(seed).uniform(-1, 1, (20 * n, 2))
    return cand[hm.H(cand) >= 0.0][:n]


@pytest.mark.parametrize("step", [0.05, 0.2, 0.5])
def test_lp_step_never_leaves_predicted_feasible_region(models: tuple, step: float) -> None:
    hm, fm = models
    sp = dataclasses.replace(SearchParams(), step=step)
    starts = _feasible_starts(hm, 300, seed=int(step * 100))
    assert len(starts) == 300
    moved = raw_violations = 0
    for u in starts:
        H0, f0 = hm.H(u)[0], fm.f(u)[0]
        r = lp_step(u, hm, fm, sp)
        assert r.H == pytest.approx(hm.H(r.u)[0])
        assert hm.H(r.u)[0] >= -1e-9, (u, r)
        assert np.all(np.abs(r.u) <= 1.0)
        assert fm.f(r.u)[0] >= f0 - 1e-9
        # the LP solution obeys the linearised CBF constraint and the box
        assert hm.grad_H(u) @ r.v + sp.beta * H0 >= -1e-7
        assert np.all(np.abs(r.v) <= sp.v_max + 1e-9)
        moved += r.eta > 0
        raw_violations += hm.H(np.clip(u + sp.step * r.v, -1, 1))[0] < 0.0
    assert moved >= 0.9 * len(starts)  # the guarantee is not bought by refusing to move
    if step == 0.5:
        # With eta*beta = 5 the linearisation alone is wrong often; the backtracking on the true H caught it.
        assert raw_violations > 0


def test_lp_direction_is_bang_bang_when_constraint_inactive(models: tuple) -> None:
    hm, fm = models
    sp = SearchParams()
    u = np.array([-0.2, -0.1])  # deep inside the feasible disc
    assert hm.H(u)[0] > 1.0
    v, status = lp_direction(u, -fm.grad_f(u), hm.grad_H(u), float(hm.H(u)[0]), sp, sp.step)
    assert status == 0
    np.testing.assert_allclose(v, np.sign(fm.grad_f(u)) * sp.v_max, atol=1e-9)


def test_ascent_ends_on_the_boundary_towards_the_peak(models: tuple) -> None:
    hm, fm = models
    sp = SearchParams()
    path, solves = ascend(np.array([-0.6, -0.5]), hm, fm, sp)
    assert solves >= len(path) - 1
    assert np.all(hm.H(path) >= -1e-9)
    assert np.all(np.diff(fm.f(path)) >= -1e-9)  # monotone in the surrogate
    end = path[-1]
    # Active constraint at the end: H close to 0 (boundary), and the end is the feasible point closest
    # to the peak among a dense grid (within grid spacing).
    assert hm.H(end)[0] < 0.5
    g = np.stack(np.meshgrid(np.linspace(-1, 1, 201), np.linspace(-1, 1, 201)), -1).reshape(-1, 2)
    g = g[hm.H(g) >= 0]
    best_grid = g[np.argmax(fm.f(g))]
    assert np.linalg.norm(end - best_grid) < 0.05
    res = search_optimum(hm, fm, _feasible_starts(hm, 6, seed=3), sp)
    assert res is not None and res.H >= 0.0
    assert res.f >= fm.f(best_grid)[0] - 0.5


def test_search_without_feasible_start_returns_none(models: tuple) -> None:
    hm, fm = models
    infeasible = np.array([[0.95, 0.95], [-0.95, 0.95]])
    assert np.all(hm.H(infeasible) < 0)
    assert search_optimum(hm, fm, infeasible, SearchParams()) is None
