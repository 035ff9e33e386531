"""WorldStates (every car's state of one sample on up2speed/world/states): the wire format, the sim's and the
controllers' side of it, and what it buys (a controller wakes once per sample whatever the number of cars, its own
state taken from the message too, and solves with its neighbours' states of the same sample)."""

from __future__ import annotations

from typing import Any, Literal

import pytest

from common import keys
from common.bus import InMemoryHub
from common.config import load_scenario
from common.messages import MAX_WORLD_CARS, CarState, Decoder, WorldStates, encode
from common.timing import ManualClock
from services.controller.service import ControllerNode, ControllerServiceConfig
from services.sim.runtime import SimNode


def _state(car_id: str, seq: int, x: float = 0.5) -> CarState:
    return CarState(car_id=car_id, seq=seq, x_m=x, y_m=0.0, theta_rad=0.0, v_mps=0.3, omega_radps=0.0,
                    t_acquired_ns=10, t_processed_ns=20, source="sim", publisher_id="sim/1")  # fmt: skip


def test_world_states_round_trip_and_every_inner_state_is_checked_when_decoding() -> None:
    dec = Decoder(WorldStates)
    msg = WorldStates(states=(_state("c1", 1), _state("c2", 1)), seq=3, t_published_ns=30, publisher_id="sim/2")
    assert dec.decode(encode(msg)) == msg
    bad_inner = WorldStates(states=(_state("c1", 1), _state("c2", 1, x=float("nan"))), seq=4, t_published_ns=30)
    too_many = WorldStates(
        states=tuple(_state(f"c{i}", 1) for i in range(MAX_WORLD_CARS + 1)), seq=5, t_published_ns=30
    )
    assert dec.decode(encode(bad_inner)) is None and dec.decode(encode(too_many)) is None
    assert dec.dropped["invalid"] == 2


def test_the_sim_publishes_one_world_message_per_step_before_the_cars_states() -> None:
    hub, clock = InMemoryHub(), ManualClock()
    sc = load_scenario("four_cars")
    node = SimNode(hub.bus("sim"), sc, clock)
    bus = hub.bus("test")
    order: list[tuple[str, Any]] = []
    wdec, sdec = Decoder(WorldStates), Decoder(CarState)
    bus.subscribe(keys.world_states(), lambda k, p: order.append(("world", wdec.decode(p))))
    bus.subscribe(keys.all_car_states(), lambda k, p: order.append(("car", sdec.decode(p))))
    node.start()
    seqs = []
    for _ in range(5):
        order.clear()
        node.step()
        clock.advance(sc.sim.dt_s)
        kinds = [k for k, _ in order]
        assert kinds == ["world"] + ["car"] * len(sc.cars), kinds
        world = order[0][1]
        assert world.states == tuple(m for _, m in order[1:])  # the very states of the cars' keys
        seqs.append(world.seq)
    assert seqs == list(range(seqs[0], seqs[0] + 5))  # one sequence, one step apart


def _run(neighbours: Literal["world", "cars"], steps: int = 60) -> dict[str, Any]:
    """four_cars through the real sim and controller nodes in memory; per step and controller: the messages its
    state subscriptions delivered, and whether the neighbours it holds are of the sample its own state is from."""
    hub, clock = InMemoryHub(), ManualClock()
    sc = load_scenario("four_cars", ["vehicle.ideal=true"])
    sim = SimNode(hub.bus("sim"), sc, clock)
    nodes = [
        ControllerNode(hub.bus(f"c-{c.id}"), ControllerServiceConfig(c.id, neighbours=neighbours), clock)
        for c in sc.cars
    ]
    same_sample: list[bool] = []
    delivered = [0] * len(nodes)

    def counted(i: int, on: Any) -> Any:
        def on_sample(key: str, payload: bytes) -> None:
            delivered[i] += 1
            on(key, payload)

        return on_sample

    def watched(n: ControllerNode) -> Any:
        solve = n._solve

        def at_solve(known: Any, **kw: Any) -> None:
            t = known.state.t_acquired_ns
            same_sample.append(all(k.state.t_acquired_ns == t for k in n._others.values()))
            solve(known, **kw)

        return at_solve

    for i, n in enumerate(nodes):
        n._solve = watched(n)  # type: ignore[method-assign]
        n._on_state = counted(i, n._on_state)  # type: ignore[method-assign]
        n._on_world = counted(i, n._on_world)  # type: ignore[method-assign]
        n.start()
    sim.start()
    per_step = []
    for _ in range(steps):
        before = list(delivered)
        sim.step()
        for n in nodes:
            n.tick()
        per_step.append([d - b for d, b in zip(delivered, before, strict=True)])
        clock.advance(sc.sim.dt_s)
    assert all(len(n._others) == len(sc.cars) - 1 for n in nodes)
    return {"per_step": per_step[5:], "same_sample": same_sample[5 * len(nodes) :], "steps": [n.steps for n in nodes]}


def test_a_controller_wakes_once_per_sample_and_solves_with_its_neighbours_of_that_sample() -> None:
    world, cars = _run("world"), _run("cars")
    # the own key unsubscribed once the WorldStates carried the own state: nothing else is delivered
    assert all(m == [1, 1, 1, 1] for m in world["per_step"]), world["per_step"][:3]
    assert all(m == [4, 4, 4, 4] for m in cars["per_step"]), cars["per_step"][:3]  # one message per car
    assert all(world["same_sample"])
    # the control: on the cars' keys, the first car's controller solves before the others' states of the
    # sample have come
    assert not all(cars["same_sample"])
    assert world["steps"] == cars["steps"]  # one solve per own state either way


@pytest.mark.parametrize("neighbours", ["world", "cars"])
def test_both_sources_drive_four_cars_without_collision(neighbours: Literal["world", "cars"]) -> None:
    from common.geometry import build_track
    from services.sim.core import default_duration_s
    from services.sim.harness import run_inmemory

    sc = load_scenario("four_cars")
    s = run_inmemory(sc, default_duration_s(sc, build_track(sc.track)), neighbours=neighbours)
    assert not s["collided_any"], {c: v["min_clearance_cars_m"] for c, v in s["cars"].items()}
    assert all(v["completed"] for v in s["cars"].values()), {c: v["completed"] for c, v in s["cars"].items()}


def test_the_own_state_comes_from_its_key_again_when_the_world_states_stop() -> None:
    """A source that stops sending WorldStates (or no longer lists the car): after OWN_FROM_WORLD_FALLBACK_S the
    controller subscribes its own key again and solves on the states there; when they come back, it leaves it."""
    from services.controller.service import OWN_FROM_WORLD_FALLBACK_S

    hub, clock = InMemoryHub(), ManualClock()
    sc = load_scenario("four_cars", ["vehicle.ideal=true"])
    sim = SimNode(hub.bus("sim"), sc, clock)
    node = ControllerNode(hub.bus("ctrl"), ControllerServiceConfig(sc.cars[0].id), clock)
    node.start()
    sim.start()
    publish = sim.bus.publish
    mute = {"world": False}

    def maybe(key: str, payload: bytes) -> None:
        if not (mute["world"] and key == keys.world_states()):
            publish(key, payload)

    sim.bus.publish = maybe  # type: ignore[method-assign]

    def run(steps: int) -> list[int]:
        solved = []
        for _ in range(steps):
            before = node.steps
            sim.step()
            node.tick()
            solved.append(node.steps - before)
            clock.advance(sc.sim.dt_s)
        return solved

    run(10)
    assert node._own_from_world and node._own_sub is None
    mute["world"] = True
    quiet_steps = int(OWN_FROM_WORLD_FALLBACK_S / sc.sim.dt_s)
    gap = run(quiet_steps + 3)
    assert sum(gap[:quiet_steps]) == 0  # the own key is not listened to meanwhile (the stale stop covers it)
    assert not node._own_from_world and node._own_sub is not None
    assert run(5) == [1] * 5  # on its own key again, one solve per state
    mute["world"] = False
    assert run(5) == [1] * 5 and node._own_from_world and node._own_sub is None
