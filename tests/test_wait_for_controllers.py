"""The real-time sim's wait for its cars' controllers (services.sim.realtime.wait_for_controllers): it gives the
rest another timeout each time one appears, and names the missing cars when none has come for that long."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import pytest

from common import keys
from common.bus import InMemoryHub, LivelinessToken
from common.errors import UserError
from services.sim.realtime import wait_for_controllers

CARS = ["car1", "car2", "car3", "car4"]


def _appear(hub: InMemoryHub, cars: list[str], gaps_s: list[float], tokens: list[LivelinessToken]) -> threading.Thread:
    """Declare each car's controller token after its gap (from the previous one), on a thread."""

    def run() -> None:
        for cid, gap in zip(cars, gaps_s, strict=True):
            time.sleep(gap)
            tokens.append(hub.bus(f"ctrl-{cid}").declare_liveliness(keys.controller_liveliness(cid)))

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


@pytest.mark.timeout(20)
def test_a_slow_start_that_keeps_progressing_is_waited_for() -> None:
    hub, tokens = InMemoryHub(), list[LivelinessToken]()
    # 4 x 0.4 s = 1.6 s in all, more than the 1.2 s timeout, but never 1.2 s without a new controller
    t = _appear(hub, CARS, [0.4] * 4, tokens)
    t0 = time.monotonic()
    wait_for_controllers(hub.bus("sim"), CARS, 1.2, [])
    assert time.monotonic() - t0 >= 1.5 and len(tokens) == 4
    t.join()


@pytest.mark.timeout(20)
def test_a_stall_names_the_missing_cars() -> None:
    hub, tokens = InMemoryHub(), list[LivelinessToken]()
    t = _appear(hub, CARS[:2], [0.1, 0.1], tokens)  # car3 and car4 never come
    t0 = time.monotonic()
    with pytest.raises(UserError, match=r"car\(s\) car3, car4 within 0.6 s of when the last one appeared"):
        wait_for_controllers(hub.bus("sim"), CARS, 0.6, [])
    waited = time.monotonic() - t0
    assert 0.75 <= waited < 5.0  # from the second controller (at 0.2 s) on, not from the start
    t.join()
    with pytest.raises(UserError, match=r"car\(s\) car1, car2, car3, car4 within 0.6 s of when the wait began"):
        wait_for_controllers(InMemoryHub().bus("sim"), CARS, 0.6, [])


@pytest.mark.timeout(20)
def test_a_controller_of_another_car_does_not_extend_the_wait() -> None:
    hub, tokens = InMemoryHub(), list[LivelinessToken]()
    t = _appear(hub, ["other1", "other2", "other3"], [0.3, 0.3, 0.3], tokens)
    t0 = time.monotonic()
    with pytest.raises(UserError, match="within 0.6 s of when the wait began"):
        wait_for_controllers(hub.bus("sim"), CARS, 0.6, [])
    assert time.monotonic() - t0 < 0.9 + 0.5
    t.join()


@pytest.mark.timeout(20)
def test_a_spawned_process_that_exits_ends_the_wait_at_once() -> None:
    p = subprocess.Popen([sys.executable, "-c", "import sys; sys.exit(3)"])
    p.wait()
    with pytest.raises(UserError, match="exited with status 3 before the run started"):
        wait_for_controllers(InMemoryHub().bus("sim"), CARS, 10.0, [p])
