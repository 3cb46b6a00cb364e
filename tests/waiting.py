"""Waiting in the asyncio tests: for a condition, or for the first samples of a source.

The deadlines only bound a failing test's time; no test asserts how fast something happens.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterable, Callable
from typing import TypeVar

T = TypeVar("T")


async def until(pred: Callable[[], bool], timeout: float = 15.0) -> None:
    """Poll ``pred`` until it holds; fail the test after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, "condition not reached in time"
        await asyncio.sleep(0.01)


async def take(src: AsyncIterable[T], n: int, timeout: float = 10.0) -> list[T]:
    """The next ``n`` samples of ``src``; fail the test after ``timeout`` s."""
    async def first() -> list[T]:
        out: list[T] = []
        async for sample in src:
            out.append(sample)
            if len(out) == n:
                break
        return out

    return await asyncio.wait_for(first(), timeout)
