"""services.monitor: rolling rows per car from the bus, "no data" after the sim stops, bad records counted."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from test_latency import T0, record

from common import keys
from common.bus import InMemoryHub
from common.messages import encode
from services.monitor.monitor import Monitor

ROOT = Path(__file__).resolve().parents[1]


class FakeClock:
    def __init__(self) -> None:
        self.ns = 0

    def __call__(self) -> int:
        return self.ns


def test_monitor_shows_recent_rows_per_car_then_no_data() -> None:
    hub = InMemoryHub()
    clock = FakeClock()
    mon = Monitor(window_s=5.0, stale_s=1.0, now_ns=clock)
    mon_bus, sim_bus = hub.bus("monitor"), hub.bus("sim")
    mon_bus.subscribe(keys.all_car_timings(), mon.on_timing)
    for k in range(1000):  # 10 s at 100 Hz for two cars; car2 through a camera
        clock.ns = k * 10_000_000
        sim_bus.publish(keys.car_timing("car1"), encode(record("car1", k, T0 + clock.ns)))
        sim_bus.publish(keys.car_timing("car2"), encode(record("car2", k, T0 + clock.ns, camera=True)))
    text = mon.report()
    assert text.startswith("2000 loops from 2 car(s), 0 dropped, window 5 s")
    car1, car2 = text.split("\ncar2: ")
    assert "car1: last 5.0 s, 501 loops, loop rate 100.0 Hz" in car1 and "image processing" not in car1
    assert "image processing" in car2 and "image acquisition" in car2
    s = mon.summary()
    json.dumps(s)  # JSON-ready
    assert s["latency"]["total loop"]["n"] == 2000 and s["loops"] == 2000
    assert s["cars"]["car1"]["rows"]["QP solution"]["n"] == 501
    # the sim stops: the live view says so instead of repeating the last rate
    clock.ns += 3_000_000_000
    assert mon.report().splitlines()[1:] == [
        "car1: no data (last loop 3.0 s ago)",
        "car2: no data (last loop 3.0 s ago)",
    ]
    assert mon.summary()["cars"]["car1"]["loop_rate_hz"] is None
    assert mon.summary()["loop_rate_hz"] == pytest.approx(100.0, rel=1e-6)  # whole run, for the record


def test_records_on_the_wrong_key_or_undecodable_are_dropped_and_counted() -> None:
    hub = InMemoryHub()
    clock = FakeClock()
    mon = Monitor(now_ns=clock)
    hub.bus("m").subscribe(keys.all_car_timings(), mon.on_timing)
    pub = hub.bus("x")
    pub.publish(keys.car_timing("car2"), encode(record("car1", 1, T0)))  # car1's record on car2's key
    pub.publish(keys.car_timing("car1"), b"\x00garbage")
    pub.publish(keys.car_timing("car1"), encode(record("car1", 2, T0)))
    s = mon.summary()
    assert (s["mismatched_ids"], s["dropped_messages"], s["loops"]) == (1, 1, 1)
    assert list(s["cars"]) == ["car1"]
    assert mon.report().startswith("1 loops from 1 car(s), 2 dropped")


def test_monitor_logs_latency_to_rerun_at_the_given_rate() -> None:
    calls: list[tuple[float, str, float]] = []

    class Recorder:
        def log_latency(self, t_s: float, row: str, ms: float) -> None:
            calls.append((t_s, row, ms))

    clock = FakeClock()
    mon = Monitor(Recorder(), viz_hz=10.0, now_ns=clock)  # type: ignore[arg-type]
    for k in range(200):  # 2 s at 100 Hz
        clock.ns = k * 10_000_000
        mon.on_timing(keys.car_timing("car1"), encode(record("car1", k, T0 + clock.ns)))
    assert len(calls) == 3 * 20  # three rows, 10 times a second
    assert {row for _, row, _ in calls} == {"car1 total loop", "car1 QP solution", "car1 state age"}


@pytest.mark.parametrize("flag", ["--window", "--stale", "--interval", "--duration"])
def test_bad_durations_are_usage_errors(flag: str) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "services.monitor", flag, "0"], cwd=ROOT, capture_output=True, text=True, timeout=30
    )
    assert r.returncode == 2 and f"error: {flag}: expected S > 0, got 0.0" in r.stderr
    assert "Traceback" not in r.stderr


def _ctrl_status(car: str, **kw: object) -> bytes:
    from common.messages import ControllerStatus

    fields: dict = dict(car_id=car, alive=True, steps=1200, infeasible=2, stale_stops=1, dropped_messages=3,
                        t_published_ns=T0, counters={"future_stamp": 2, "foreign_source": 1, "unknown_car": 0},
                        own_states=1200, cpu_ms_per_state=0.81)  # fmt: skip
    fields.update(kw)
    return encode(ControllerStatus(**fields))


def _svc_status(service: str, car: str | None = None, **counters: int) -> bytes:
    from common.messages import ServiceStatus

    return encode(ServiceStatus(service=service, car_id=car, counters=counters, t_published_ns=T0))


def test_monitor_shows_each_controller_sim_and_bridge_status_with_what_it_dropped() -> None:
    hub, clock = InMemoryHub(), FakeClock()
    mon = Monitor(now_ns=clock)
    m = hub.bus("monitor")
    m.subscribe(keys.all_car_statuses(), mon.on_controller_status)
    m.subscribe(keys.world_status(), mon.on_service_status)
    m.subscribe(keys.all_car_bridge_statuses(), mon.on_service_status)
    pub = hub.bus("x")
    assert "status" not in mon.report()  # nothing heard yet: no block
    pub.publish(keys.car_status("car1"), _ctrl_status("car1"))
    pub.publish(keys.car_status("car2"), _ctrl_status("car2", counters={}, dropped_messages=0, cpu_ms_per_state=None))
    pub.publish(keys.world_status(), _svc_status("sim", key_mismatch=0, seq_jump=4))
    pub.publish(keys.car_bridge_status("car1"), _svc_status("bridge", "car1", link_lost=1))
    # on the wrong key, undecodable, or a bridge status naming no car: dropped and counted, not shown
    pub.publish(keys.car_status("car3"), _ctrl_status("car1", steps=1))
    pub.publish(keys.car_bridge_status("car2"), _svc_status("bridge", "car1"))
    pub.publish(keys.car_bridge_status("car2"), _svc_status("bridge", None))
    pub.publish(keys.car_status("car1"), b"\x00junk")
    lines = mon.report().split("\nstatus (4 dropped):\n")[1].splitlines()
    assert lines == [
        "  car1 controller: 1200 steps, 2 infeasible, 1 stale stops, 3 dropped, CPU 0.81 ms per state; counters "
        "foreign_source 1, future_stamp 2",
        "  car2 controller: 1200 steps, 2 infeasible, 1 stale stops, 0 dropped; counters all 0",
        "  bridge car1: counters link_lost 1",
        "  sim: counters seq_jump 4",
    ]
    h = mon.summary()["health"]
    json.dumps(h)
    assert h["controllers"]["car1"]["counters"]["future_stamp"] == 2 and h["controllers"]["car1"]["steps"] == 1200
    assert set(h["controllers"]) == {"car1", "car2"} and set(h["services"]) == {"sim", "bridge car1"}
    assert h["dropped_statuses"] == 4
    # a controller that stops reporting is flagged; one that reports again is not
    clock.ns += 4_000_000_000
    pub.publish(keys.car_status("car2"), _ctrl_status("car2"))
    lines = mon.report().split(" dropped):\n")[1].splitlines()
    assert lines[0].startswith("  car1 controller: ") and lines[0].endswith("future_stamp 2; no status for 4.0 s")
    assert lines[1] == lines[0].replace("car1", "car2").removesuffix("; no status for 4.0 s")
    assert lines[2:] == [
        "  bridge car1: counters link_lost 1; no status for 4.0 s",
        "  sim: counters seq_jump 4; no status for 4.0 s",
    ]


def test_status_memory_is_bounded_whatever_the_car_ids() -> None:
    from common.latency import MAX_CARS

    mon = Monitor(now_ns=FakeClock())
    for k in range(3 * MAX_CARS):
        mon.on_controller_status(keys.car_status(f"c{k}"), _ctrl_status(f"c{k}"))
        mon.on_service_status(keys.car_bridge_status(f"c{k}"), _svc_status("bridge", f"c{k}"))
    h = mon.summary()["health"]
    assert len(h["controllers"]) == MAX_CARS and len(h["services"]) == MAX_CARS
    mon.on_controller_status(keys.car_status("c0"), _ctrl_status("c0", steps=7))  # a known one still updates
    assert mon.summary()["health"]["controllers"]["c0"]["steps"] == 7
