"""Deterministic closed loop through the real service logic on an in-memory bus and a manual clock.

The sim node and one controller node per car exchange the same encoded messages as over Zenoh, but
delivery is synchronous and time moves only when the loop advances it, so a run is reproducible and
runs faster than real time. Used by tests and benchmarks to measure what the sim-to-real effects
(state delay, heading from displacement, dropped states, command latency) do to the closed loop.
"""

from __future__ import annotations

from typing import Any

from common.bus import InMemoryHub
from common.config import Scenario
from common.timing import ManualClock
from services.controller.service import ControllerNode, ControllerServiceConfig
from services.sim.runtime import SimNode


def run_inmemory(
    scenario: Scenario,
    duration_s: float,
    predict: bool = True,
    until_done: bool = True,
    control_period_ms: float = 15.0,
) -> dict[str, Any]:
    """Run ``scenario`` for ``duration_s`` of simulated time; returns the sim node's summary."""
    hub = InMemoryHub()
    clock = ManualClock()
    sim = SimNode(hub.bus("sim"), scenario, clock)
    nodes = [
        ControllerNode(
            hub.bus(f"controller-{c.id}"),
            ControllerServiceConfig(
                c.id,
                predict=predict,
                cmd_latency_ms=scenario.sim.cmd_latency_ms,
                stale_state_ms=max(100.0, 2 * scenario.sim.state_delay_ms),
                control_period_ms=control_period_ms,
            ),
            clock,
        )
        for c in scenario.cars
    ]
    for n in nodes:
        n.start()
    sim.start()
    dt = scenario.sim.dt_s
    for _ in range(int(round(duration_s / dt))):
        sim.step()
        for n in nodes:
            n.tick()
        clock.advance(dt)
        if until_done and sim.done():
            break
    out = sim.summary()
    out["controllers"] = {
        n.cfg.car_id: {"steps": n.steps, "infeasible": n.infeasible, "stale_stops": n.stale_stops, "dropped": n.dropped}
        for n in nodes
    }
    for n in nodes:
        n.close()
    sim.close()
    return out
