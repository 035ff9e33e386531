"""Injectable clocks.

Every message is stamped at its source with ``Clock.now_ns()``: wall-clock nanoseconds since the Unix
epoch (``time.time_ns``), so stamps taken by different processes on ONE host are directly comparable
(one-way latency = receiver ``now_ns()`` - sender stamp). Across hosts they are only as good as the
hosts' clock sync. Durations measured inside one process use ``monotonic_ns()`` (never jumps).

``ManualClock`` is for tests: time only moves when ``advance(dt_s)`` (or ``sleep``) is called.
No module-level state: each clock is an explicit object that callers pass around.
"""

from __future__ import annotations

import time
from typing import Protocol, runtime_checkable

NS_PER_S = 1_000_000_000
NS_PER_MS = 1_000_000


@runtime_checkable
class Clock(Protocol):
    """Source of time stamps [ns] and (for loops) of sleeping."""

    def now_ns(self) -> int:
        """Wall-clock time [ns since Unix epoch], comparable across processes on one host."""
        ...

    def monotonic_ns(self) -> int:
        """Monotonic time [ns, arbitrary origin] for durations within one process."""
        ...

    def sleep(self, dt_s: float) -> None:
        """Wait ``dt_s`` seconds; ``dt_s <= 0`` returns at once (a ManualClock advances instead)."""
        ...


class WallClock:
    """The real clock: ``time.time_ns`` / ``time.monotonic_ns`` / ``time.sleep``."""

    def now_ns(self) -> int:
        return time.time_ns()

    def monotonic_ns(self) -> int:
        return time.monotonic_ns()

    def sleep(self, dt_s: float) -> None:
        if dt_s > 0.0:
            time.sleep(dt_s)


class ManualClock:
    """A clock that moves only when told to; wall and monotonic time advance together.

    Args:
        start_ns: initial wall-clock reading [ns since epoch]; default 1.7e18 (late 2023) so stamps
            look like real ones.
        start_monotonic_ns: initial monotonic reading [ns].
    """

    def __init__(self, start_ns: int = 1_700_000_000 * NS_PER_S, start_monotonic_ns: int = 0) -> None:
        if start_ns < 0 or start_monotonic_ns < 0:
            raise ValueError(f"ManualClock start times must be >= 0 ns, got {start_ns}, {start_monotonic_ns}")
        self._now_ns = int(start_ns)
        self._mono_ns = int(start_monotonic_ns)

    def now_ns(self) -> int:
        return self._now_ns

    def monotonic_ns(self) -> int:
        return self._mono_ns

    def advance_ns(self, dt_ns: int) -> None:
        """Move both clocks forward by ``dt_ns`` >= 0 nanoseconds."""
        if dt_ns < 0:
            raise ValueError(f"ManualClock cannot go backwards (dt_ns={dt_ns})")
        self._now_ns += int(dt_ns)
        self._mono_ns += int(dt_ns)

    def advance(self, dt_s: float) -> None:
        """Move both clocks forward by ``dt_s`` >= 0 seconds (rounded to the nearest ns)."""
        if not dt_s >= 0.0:  # also rejects NaN
            raise ValueError(f"ManualClock cannot go backwards (dt_s={dt_s})")
        self.advance_ns(round(dt_s * NS_PER_S))

    def sleep(self, dt_s: float) -> None:
        """Advance by ``dt_s`` instead of waiting; ``dt_s <= 0`` (a loop already late) does nothing,
        as in ``WallClock.sleep``."""
        self.advance(max(dt_s, 0.0))


def ns_to_ms(dt_ns: int) -> float:
    """Convert a duration [ns] to [ms]."""
    return dt_ns / NS_PER_MS
