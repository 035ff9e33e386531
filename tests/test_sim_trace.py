"""The in-process simulator's trace against what the world and the agents did step by step."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.config import load_scenario
from services.controller.agent import ControlAgent
from services.controller.core import ControlResult
from services.sim import core
from services.sim.core import STATUS_CODES, simulate
from services.sim.world import World


def _reference_row(r: ControlResult) -> tuple[float, ...]:
    return (r.v_mps, r.omega_radps, r.delta_rad, r.v_nom_mps, r.omega_nom_radps, r.h_min, r.slack,
            STATUS_CODES.get(r.status, 9))  # fmt: skip


@pytest.mark.parametrize(
    "sets", [[], ["sim.state_period_s=0.0333", "sim.state_delay_ms=40", "sim.state_drop_prob=0.3"]]
)
def test_trace_is_the_world_state_and_the_result_in_force_at_each_step(
    monkeypatch: pytest.MonkeyPatch, sets: list[str]
) -> None:
    """Every step's row is the cars' true state as the world step starts, and the control columns those of the
    agent's newest result then (NaN, status -1 before the first
    one and in the final row), recorded here as the agents produce them."""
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
