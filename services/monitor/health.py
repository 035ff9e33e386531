"""The monitor's health view: the newest status of every controller (``car/<id>/status``), of the sim
(``world/status``) and of every BLE bridge (``car/<id>/bridge``), with what each has dropped and why.

Bounded memory: at most ``common.latency.MAX_CARS`` controllers and as many services. A status is dropped and
counted when it does not decode or when its car id is not the one of the key it came on (a controller's status
on another car's key, a bridge's on another's). Ages are on this process's monotonic clock (``now_ns``).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

from common import keys
from common.latency import MAX_CARS
from common.messages import ControllerStatus, Decoder, ServiceStatus

#: Every controller, sim and bridge publishes its status once a second; one not heard from for this long is
#: reported as such [s].
STATUS_STALE_S = 3.0


def _counters_text(counters: dict[str, int]) -> str:
    """``"counters foreign_source 1, future_stamp 2"`` (the non-zero ones, by name), or ``"counters all 0"``:
    the drops by reason, and for a bridge also what it received, clamped, held, ..."""
    nonzero = [f"{k} {v}" for k, v in sorted(counters.items()) if v]
    return "counters " + (", ".join(nonzero) if nonzero else "all 0")


class Health:
    """Newest status per controller and per service (see module docstring)."""

    def __init__(self, now_ns: Callable[[], int], stale_s: float = STATUS_STALE_S) -> None:
        self._now_ns = now_ns
        self.stale_ns = int(stale_s * 1e9)
        self._ctrl_dec = Decoder(ControllerStatus, name="monitor controller status")
        self._svc_dec = Decoder(ServiceStatus, name="monitor service status")
        self.mismatched_ids = 0
        self._lock = threading.Lock()
        self.controllers: dict[str, tuple[ControllerStatus, int]] = {}  # car id -> (status, received ns)
        self.services: dict[str, tuple[ServiceStatus, int]] = {}  # "sim", "bridge <car>" -> (status, received)

    @property
    def dropped(self) -> int:
        return self._ctrl_dec.dropped_total + self._svc_dec.dropped_total + self.mismatched_ids

    def on_controller_status(self, key: str, payload: bytes) -> None:
        msg = self._ctrl_dec.decode(payload)
        if msg is None:
            return
        with self._lock:
            if not self._key_has(key, msg.car_id):
                return
            if msg.car_id in self.controllers or len(self.controllers) < MAX_CARS:
                self.controllers[msg.car_id] = (msg, self._now_ns())

    def on_service_status(self, key: str, payload: bytes) -> None:
        msg = self._svc_dec.decode(payload)
        if msg is None:
            return
        with self._lock:
            if key == keys.world_status():
                if msg.car_id is not None:  # (the sim's status names no car)
                    self.mismatched_ids += 1
                    return
                name = msg.service
            elif msg.car_id is None:  # (a bridge's status names its car)
                self.mismatched_ids += 1
                return
            elif not self._key_has(key, msg.car_id):
                return
            else:
                name = f"{msg.service} {msg.car_id}"
            if name in self.services or len(self.services) < MAX_CARS:
                self.services[name] = (msg, self._now_ns())

    def _key_has(self, key: str, car_id: str) -> bool:
        """Whether ``key`` is ``car_id``'s per-car key; counts a mismatch (lock held)."""
        try:
            ok = keys.parse_car_id(key) == car_id
        except ValueError:
            ok = False
        if not ok:
            self.mismatched_ids += 1
        return ok

    def lines(self) -> list[str]:
        """One line per controller and service heard from, oldest news flagged; [] before any."""
        now = self._now_ns()
        out: list[str] = []
        with self._lock:
            for cid, (c, t) in sorted(self.controllers.items()):
                cpu = "" if c.cpu_ms_per_state is None else f", CPU {c.cpu_ms_per_state:.2f} ms per state"
                state = "" if c.alive else " (says it is not alive)"
                out.append(
                    f"{cid} controller{state}: {c.steps} steps, {c.infeasible} infeasible, {c.stale_stops} stale "
                    f"stops, {c.dropped_messages} dropped{cpu}; {_counters_text(dict(c.counters))}"
                    f"{self._age(now, t)}"
                )
            for name, (s, t) in sorted(self.services.items()):
                out.append(f"{name}: {_counters_text(dict(s.counters))}{self._age(now, t)}")
        return out

    def _age(self, now: int, t: int) -> str:
        age = now - t
        return f"; no status for {age / 1e9:.1f} s" if age > self.stale_ns else ""

    def summary(self) -> dict[str, Any]:
        """The newest status of each, with its age [s] (JSON-ready)."""
        now = self._now_ns()
        with self._lock:
            return {
                "controllers": {
                    cid: {
                        "steps": c.steps,
                        "infeasible": c.infeasible,
                        "stale_stops": c.stale_stops,
                        "dropped_messages": c.dropped_messages,
                        "counters": dict(c.counters),
                        "cpu_ms_per_state": c.cpu_ms_per_state,
                        "alive": c.alive,
                        "status_age_s": (now - t) / 1e9,
                    }
                    for cid, (c, t) in sorted(self.controllers.items())
                },
                "services": {
                    name: {"counters": dict(s.counters), "status_age_s": (now - t) / 1e9}
                    for name, (s, t) in sorted(self.services.items())
                },
                "dropped_statuses": self.dropped,
            }
