"""Where each millisecond goes: the thesis' Table 7.1 rows from the stamps of each control loop.

Every hop stamps its message at the source with wall-clock nanoseconds (comparable across processes on
one host; across hosts only as well as the clocks are synchronised). One :class:`TimingRecord` holds all
stamps of one loop; :class:`LatencyTable` turns many of them into median / p95 / p99 per row.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from common.messages import TimingRecord

#: (row name, start stamp, end stamp) of each row; a row is skipped for records missing either stamp.
ROWS: tuple[tuple[str, str, str], ...] = (
    ("image acquisition", "t_state_acquired_ns", "t_state_frame_ns"),
    ("image processing", "t_state_frame_ns", "t_state_processed_ns"),
    ("state transport", "t_state_processed_ns", "t_received_ns"),
    ("QP solution", "t_solve_start_ns", "t_solve_end_ns"),
    ("command transport", "t_published_ns", "t_cmd_received_ns"),
    ("BLE communication", "t_cmd_received_ns", "t_ble_write_ns"),
    ("total loop", "t_state_acquired_ns", "t_cmd_applied_ns"),
    ("state age at solve", "t_state_acquired_ns", "t_solve_start_ns"),
)
#: What each row means for the thesis' Table 7.1 (our rows are finer-grained).
THESIS_MS = {
    "image acquisition": 6.76,
    "image processing": 27.39,
    "state transport": 28.29,
    "QP solution": 7.49,
    "BLE communication": 4.34,
    "total loop": 40.0,
    "state age at solve": 62.44,
}


@dataclass
class LatencyTable:
    """Accumulates timing records (thread-compatible: one writer) and summarises them."""

    samples_ms: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    extra_ms: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    first_cmd_ns: dict[str, int] = field(default_factory=dict)
    last_cmd_ns: dict[str, int] = field(default_factory=dict)
    commands: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    last_state_seq: dict[str, int] = field(default_factory=dict)
    resolves: dict[str, int] = field(default_factory=lambda: defaultdict(int))

    def add(self, rec: TimingRecord) -> None:
        """Add one loop. Only the first command answering a state counts: the controller may solve again
        from the same state, predicted forward, between camera frames; those commands are counted in
        ``resolves`` but would otherwise show the frame period as latency."""
        cid = rec.car_id
        if self.last_state_seq.get(cid) == rec.state_seq:
            self.resolves[cid] += 1
            return
        self.last_state_seq[cid] = rec.state_seq
        for name, a, b in ROWS:
            ta, tb = getattr(rec, a), getattr(rec, b)
            if name == "image processing" and ta is None:
                ta = rec.t_state_acquired_ns  # no separate frame stamp: acquisition -> estimate ready
            if ta is not None and tb is not None:
                self.samples_ms[name].append((tb - ta) / 1e6)
        self.first_cmd_ns.setdefault(cid, rec.t_cmd_applied_ns)
        self.last_cmd_ns[cid] = rec.t_cmd_applied_ns
        self.commands[cid] += 1

    def add_sample(self, row: str, ms: float) -> None:
        """A row measured elsewhere (e.g. image acquisition in the camera driver)."""
        self.extra_ms[row].append(ms)

    def loop_rate_hz(self) -> float | None:
        """Closed loops per second (states answered by an applied command), per car, averaged over cars."""
        rates = []
        for cid, n in self.commands.items():
            span = (self.last_cmd_ns[cid] - self.first_cmd_ns[cid]) / 1e9
            if n > 1 and span > 0:
                rates.append((n - 1) / span)
        return float(np.mean(rates)) if rates else None

    def command_rate_hz(self) -> float | None:
        """Commands applied per second per car, re-solves between states included."""
        rates = []
        for cid, n in self.commands.items():
            span = (self.last_cmd_ns[cid] - self.first_cmd_ns[cid]) / 1e9
            if n > 1 and span > 0:
                rates.append((n - 1 + self.resolves.get(cid, 0)) / span)
        return float(np.mean(rates)) if rates else None

    def summary(self) -> dict[str, dict[str, float]]:
        """{row: {median_ms, p95_ms, p99_ms, n}} for every row with samples."""
        out: dict[str, dict[str, float]] = {}
        ordered = [(n, self.samples_ms[n]) for n, _, _ in ROWS if n in self.samples_ms]
        for name, vals in list(self.extra_ms.items()) + ordered:
            if not vals:
                continue
            a = np.asarray(vals)
            out[name] = {
                "median_ms": float(np.median(a)),
                "p95_ms": float(np.percentile(a, 95)),
                "p99_ms": float(np.percentile(a, 99)),
                "n": int(a.size),
            }
        return out

    def format(self) -> str:
        """The table as text, with the thesis' averages beside our medians."""
        s = self.summary()
        lines = [f"{'stage':<22}{'median ms':>10}{'p95 ms':>9}{'p99 ms':>9}{'n':>8}{'thesis ms (mean)':>18}"]
        for name, row in s.items():
            th = THESIS_MS.get(name)
            lines.append(
                f"{name:<22}{row['median_ms']:>10.3f}{row['p95_ms']:>9.3f}{row['p99_ms']:>9.3f}"
                f"{row['n']:>8d}{(f'{th:.2f}' if th is not None else '-'):>18}"
            )
        rate = self.loop_rate_hz()
        lines.append(f"{'loop rate':<22}{(f'{rate:.1f} Hz' if rate else '-'):>10}{'':>26}{'25 Hz':>18}")
        crate = self.command_rate_hz()
        if crate and rate and crate > 1.05 * rate:
            lines.append(f"{'command rate':<22}{f'{crate:.1f} Hz':>10}  (solved again between states, predicted)")

        return "\n".join(lines)
