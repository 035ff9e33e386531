"""The monitor's state: timing records from the bus into a whole-run table and per-car rolling windows, and the
newest status of every controller, the sim and every bridge (services.monitor.health).

Bounded memory whatever the run length: the whole-run rows are HDR histograms (common.latency), the
windows fixed-size ring buffers, and at most ``common.latency.MAX_CARS`` car ids are kept. A record is
dropped and counted when it does not decode or when its ``car_id`` is not the one of the key it came on.
Freshness is judged on this process's monotonic clock (``now_ns``), not on the senders' stamps.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from common import keys
from common.latency import LatencyTable, RollingLatency
from common.messages import Decoder, TimingRecord
from services.monitor.health import STATUS_STALE_S, Health

if TYPE_CHECKING:
    from common.viz import Viz


class Monitor:
    """Collects timing records into a latency table and rolling windows (and optionally Rerun)."""

    def __init__(
        self,
        viz: Viz | None = None,
        *,
        window_s: float = 10.0,
        stale_s: float = 1.0,
        viz_hz: float = 20.0,
        now_ns: Callable[[], int] = time.monotonic_ns,
        status_stale_s: float = STATUS_STALE_S,
    ) -> None:
        self.table = LatencyTable()
        self.window = RollingLatency(window_s=window_s, stale_s=stale_s)
        self.decoder = Decoder(TimingRecord, name="monitor timing")
        self.mismatched_ids = 0
        self._lock = threading.Lock()
        self.viz = viz
        self._viz_period_ns = int(1e9 / viz_hz)
        self._next_viz_ns: dict[str, int] = {}
        self._now_ns = now_ns
        self._t0_wall_ns = time.time_ns()
        self.health = Health(now_ns, status_stale_s)
        self.on_controller_status = self.health.on_controller_status
        self.on_service_status = self.health.on_service_status

    def on_timing(self, key: str, payload: bytes) -> None:
        rec = self.decoder.decode(payload)
        if rec is None:
            return
        now = self._now_ns()
        try:
            key_id = keys.parse_car_id(key)
        except ValueError:
            key_id = None
        with self._lock:
            if key_id != rec.car_id:
                self.mismatched_ids += 1
                return
            self.table.add(rec)
            self.window.add(rec, now)
            nxt = self._next_viz_ns.get(rec.car_id)
            due = (nxt is None or now >= nxt) and rec.car_id in self.window.cars
            if due:  # on a fixed grid of viz_hz, so the records' jitter does not lower the rate
                p = self._viz_period_ns
                self._next_viz_ns[rec.car_id] = now + p if nxt is None or now - nxt >= p else nxt + p
        if self.viz is not None and due:
            t_s = (rec.t_cmd_applied_ns - self._t0_wall_ns) / 1e9
            cid = rec.car_id
            self.viz.log_latency(t_s, f"{cid} total loop", (rec.t_cmd_applied_ns - rec.t_state_acquired_ns) / 1e6)
            self.viz.log_latency(t_s, f"{cid} QP solution", (rec.t_solve_end_ns - rec.t_solve_start_ns) / 1e6)
            self.viz.log_latency(t_s, f"{cid} state age", (rec.t_solve_start_ns - rec.t_state_acquired_ns) / 1e6)

    @property
    def dropped(self) -> int:
        return self.decoder.dropped_total + self.mismatched_ids

    def report(self) -> str:
        """The live view: per car, the rows of the last ``window_s`` seconds (or "no data"); then, once any
        status came, one line per controller, the sim and each bridge (what each dropped and why)."""
        now = self._now_ns()
        with self._lock:
            text = self.window.format(now)
            n, cars = self.table.loops, len(self.table.cars)
        head = f"{n} loops from {cars} car(s), {self.dropped} dropped, window {self.window.window_s:g} s"
        health = self.health.lines()
        tail = "".join(f"\n  {line}" for line in health)
        n_bad = self.health.dropped
        return f"{head}\n{text}" + (f"\nstatus ({n_bad} dropped):{tail}" if health else "")

    def summary(self) -> dict[str, Any]:
        """Whole-run rows and rates, plus the current per-car windows (JSON-ready)."""
        now = self._now_ns()
        with self._lock:
            return {
                "latency": self.table.summary(),
                "loop_rate_hz": self.table.loop_rate_hz(),
                "command_rate_hz": self.table.command_rate_hz(),
                "loops": self.table.loops,
                "dropped_messages": self.decoder.dropped_total,
                "mismatched_ids": self.mismatched_ids,
                "ignored_cars": self.table.ignored_cars,
                "window_s": self.window.window_s,
                "cars": self.window.summary(now),
                "health": self.health.summary(),
            }
