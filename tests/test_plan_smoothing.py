"""The planner's smoothing QP (services.controller.plan._smooth_line): the line it returns, with no bound active
and with some, and no solver chatter on stdout (OSQP 1.x prints "Polishing not needed" at the C level whatever
its ``verbose`` says when polishing finds no active set)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from common.config import load_scenario
from common.geometry import build_track
from services.controller.plan import _smooth_line


def _objective(track, base: np.ndarray, settle_m: float):  # type: ignore[no-untyped-def]
    """(P, q) of the docstring's objective: 1/2 z'Pz + q'z = ds/2 |D2 z|^2 + w ds/2 |z - base|^2 + const, with
    (D2 z)_i = (z_{i+1} - 2 z_i + z_{i-1}) / ds^2 round the closed circuit and w = settle^-4."""
    n, ds = track.n, track.ds_m
    i = np.arange(n)
    rows = np.concatenate([i, i, i])
    cols = np.concatenate([(i - 1) % n, i, (i + 1) % n])
    vals = np.concatenate([np.ones(n), -2.0 * np.ones(n), np.ones(n)]) / ds**2
    D2 = sp.csc_matrix((vals, (rows, cols)), shape=(n, n))
    w = settle_m**-4
    return (D2.T @ D2) * ds + sp.identity(n, format="csc") * (w * ds), -w * ds * base


def _value(P, q: np.ndarray, z: np.ndarray) -> float:  # type: ignore[no-untyped-def]
    return float(0.5 * z @ (P @ z) + q @ z)


@pytest.mark.parametrize("name", ["lab", "circuit"])
def test_free_and_bounded_lines_without_output(name: str, capfd: pytest.CaptureFixture[str]) -> None:
    track = build_track(load_scenario(name).track)
    n = track.n
    rng = np.random.default_rng(3)
    for k in range(8):
        base = 0.05 * np.sin(np.arange(n) * rng.uniform(0.01, 0.1)) + rng.uniform(-0.02, 0.02)
        settle = rng.uniform(0.1, 0.5)
        P, q = _objective(track, base, settle)
        free = spla.spsolve(P.tocsc(), -q)
        if k < 4:  # bounds far away: the unconstrained minimiser is the answer
            x = _smooth_line(track, base, -np.ones(n), np.ones(n), settle)
            np.testing.assert_allclose(x, free, atol=1e-5)
        else:  # bounds the free line crosses: they hold, and the line is no worse than any feasible one tried
            half = 0.6 * float(np.abs(free).max())
            lo, up = -half * np.ones(n), half * np.ones(n)
            x = _smooth_line(track, base, lo, up, settle)
            assert np.all(x >= lo - 1e-12) and np.all(x <= up + 1e-12)
            assert np.any(np.isclose(np.abs(x), half, atol=1e-6))  # a bound is active
            fx = _value(P, q, x)
            assert fx <= _value(P, q, np.clip(free, lo, up)) + 1e-9
            assert fx <= _value(P, q, np.zeros(n)) + 1e-9
    out = capfd.readouterr()
    assert out.out == "" and out.err == "", out
