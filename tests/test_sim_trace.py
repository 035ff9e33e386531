"""The in-process simulator's trace: the control columns built a chunk at a time against each result's own
fields (ControlResult.h_min included), and the trace against what the world and the agents did step by step."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.config import load_scenario
from services.controller.agent import ControlAgent
from services.controller.core import ControlResult
from services.sim import core
from services.sim.core import STATUS_CODES, ControlColumns, control_rows, simulate
from services.sim.world import World


def _result(rng: np.random.Generator, h: np.ndarray, status: str) -> ControlResult:
    m = h.size
    v, w, d, vn, wn, slack = rng.normal(size=6).tolist()
    return ControlResult(
        v, w, d, vn, wn, status, slack, h, np.zeros(m, int), np.zeros(m, bool), np.zeros(m), False, 1.0, 3, 0.0, 0.0
    )


def _reference_row(r: ControlResult) -> tuple[float, ...]:
    return (r.v_mps, r.omega_radps, r.delta_rad, r.v_nom_mps, r.omega_nom_radps, r.h_min, r.slack,
            STATUS_CODES.get(r.status, 9))  # fmt: skip


def _hostile_results(n: int, seed: int) -> list[ControlResult]:
    """Results with no rows, one row, NaN rows, +-inf rows, ties, negative values, and unknown statuses."""
    rng = np.random.default_rng(seed)
    kinds = [
        lambda: np.empty(0),
        lambda: rng.normal(size=1),
        lambda: rng.normal(size=int(rng.integers(2, 40))),
        lambda: np.array([1.0, math.nan, -2.0]),
        lambda: np.array([math.inf, -math.inf, 0.5]),
        lambda: np.array([math.inf, math.inf]),
        lambda: np.array([0.25, 0.25, 3.0]),
        lambda: np.array([math.nan]),
    ]
    statuses = [*STATUS_CODES, "something_new"]
    return [
        _result(rng, kinds[int(rng.integers(len(kinds)))](), statuses[int(rng.integers(len(statuses)))])
        for _ in range(n)
    ]


@pytest.mark.parametrize("seed", range(5))
def test_control_rows_are_each_results_fields_and_h_min(seed: int) -> None:
    results = _hostile_results(300, seed)
    got = control_rows(results)
    want = np.array([_reference_row(r) for r in results], dtype=np.float64)
    assert got.shape == (300, 8)
    assert np.array_equal(got, want, equal_nan=True)
    assert control_rows([]).shape == (0, 8)


def test_control_columns_in_chunks_index_every_result_and_none_last(monkeypatch: pytest.MonkeyPatch) -> None:
    """Chunked or not, row i is result i's, and index -1 (no result yet) is the row of NaNs with status -1."""
    monkeypatch.setattr(ControlColumns, "CHUNK", 7)
    results = _hostile_results(40, 9)
    cols = ControlColumns()
    assert cols.last == -1
    for i, r in enumerate(results):
        cols.add(r)
        assert cols.last == i
    rows = cols.rows()
    assert rows.shape == (41, 8)
    assert np.array_equal(rows[:-1], control_rows(results), equal_nan=True)
    assert np.isnan(rows[-1, :7]).all() and rows[-1, 7] == -1


@pytest.mark.parametrize(
    "sets", [[], ["sim.state_period_s=0.0333", "sim.state_delay_ms=40", "sim.state_drop_prob=0.3"]]
)
def test_trace_is_the_world_state_and_the_result_in_force_at_each_step(
    monkeypatch: pytest.MonkeyPatch, sets: list[str]
) -> None:
    """Every step's row is the cars' true state as the world step starts, and the control columns those of the
    agent's newest result then (NaN, status -1 before the first
    one and in the final row), recorded here as the agents produce them, with a chunk smaller than the run."""
    monkeypatch.setattr(ControlColumns, "CHUNK", 50)
    solve = ControlAgent.solve
    log: dict[int, list[tuple[int, ControlResult]]] = {}  # id(agent) -> (t_ns, result)

    def recording(self: ControlAgent, t_ns: int, *args, **kwargs) -> ControlResult:
        res = solve(self, t_ns, *args, **kwargs)
        log.setdefault(id(self), []).append((t_ns, res))
        return res

    monkeypatch.setattr(ControlAgent, "solve", recording)
    made: list[core.CarRun] = []
    car_run = core.CarRun

    def keep(*args, **kwargs) -> core.CarRun:
        made.append(car_run(*args, **kwargs))
        return made[-1]

    monkeypatch.setattr(core, "CarRun", keep)
    seen: list[tuple[int, dict[str, tuple[float, ...]]]] = []  # (t_ns, car states) before each world step
    advance = World.advance

    def watching(self: World, *args, **kwargs) -> None:
        seen.append((self.t_ns, {cid: tuple(c.state) for cid, c in self.cars.items()}))
        advance(self, *args, **kwargs)

    monkeypatch.setattr(World, "advance", watching)
    sc = load_scenario("four_cars", [*sets, "sim.duration_s=3"])
    res = simulate(sc)
    assert len(made) == len(sc.cars)
    for run in made:
        tr = res.traces[run.cfg.id]
        states = np.array([s[run.cfg.id] for _, s in seen])
        assert len(tr["t"]) == len(seen) + 1
        assert np.array_equal(tr["t"][:-1], np.array([t for t, _ in seen]) / 1e9)
        for j, key in enumerate(("x", "y", "theta", "v", "delta_actual")):
            assert np.array_equal(tr[key][:-1], states[:, j]), key
        t_ns = np.rint(tr["t"] * 1e9).astype(np.int64)
        solved = log[id(run.agent)]
        assert len(solved) > 100
        want = []
        i = -1
        for k, t in enumerate(t_ns):
            while i + 1 < len(solved) and solved[i + 1][0] <= t and k < len(t_ns) - 1:
                i += 1
            want.append(_reference_row(solved[i][1]) if i >= 0 and k < len(t_ns) - 1 else (math.nan,) * 7 + (-1,))
        want_a = np.array(want, dtype=np.float64)
        for j, key in enumerate(("v_cmd", "omega", "delta", "v_nom", "omega_nom", "h_min", "slack", "status")):
            assert np.array_equal(tr[key], want_a[:, j], equal_nan=True), key
        assert tr["status"].dtype == np.int64
