"""Small helpers shared by test modules (imported as ``from _helpers import ...``)."""

from __future__ import annotations

import asyncio
import socket
from collections.abc import Callable, Coroutine
from typing import Any


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now (tests use unique loopback ports)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run(coro: Coroutine[Any, Any, None], timeout_s: float = 8.0) -> None:
    """Run ``coro`` to completion in a fresh event loop, failing after ``timeout_s``."""

    async def bounded() -> None:
        async with asyncio.timeout(timeout_s):
            await coro

    asyncio.run(bounded())


async def wait_until(pred: Callable[[], bool], timeout_s: float = 2.0, what: str = "condition") -> None:
    """Poll ``pred`` every millisecond; AssertionError naming ``what`` after ``timeout_s``."""
    try:
        async with asyncio.timeout(timeout_s):
            while not pred():
                await asyncio.sleep(0.001)
    except TimeoutError:
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}") from None
