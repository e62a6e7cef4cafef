"""CPU-bound work off the event loop, at most one thread per core at a time.

Parsing a large body, running the pipeline and serialising a response hold the GIL for long
stretches. Sent to an unbounded thread pool, eight such requests make eight threads that the
event loop queues behind for the GIL, so even ``/health`` waits; with one thread per core the
loop waits for at most as many. One limiter for all of them.
"""

from __future__ import annotations

import asyncio
import functools
import os
import weakref
from collections.abc import Callable
from typing import Any, TypeVar

import anyio
import anyio.to_thread

T = TypeVar("T")

# One limiter per event loop (a test client runs its own loop; a limiter belongs to one).
_limiters: weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, anyio.CapacityLimiter] = weakref.WeakKeyDictionary()


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


_heavy: weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, anyio.Lock] = weakref.WeakKeyDictionary()

# Requests with bodies from this size run their CPU work one at a time (``heavy=True``).
HEAVY_FROM = 1 << 20


async def run_cpu(fn: Callable[..., T], *args: Any, heavy: bool = False) -> T:
    """``fn(*args)`` in a worker thread, one of at most as many as there are cores. ``heavy``
    work (a large request's) also waits for the one heavy lane: however many large requests
    arrive, they hold one thread, and the event loop competes for the GIL with one of them."""
    loop = asyncio.get_running_loop()
    limiter = _limiters.get(loop)
    if limiter is None:
        limiter = _limiters[loop] = anyio.CapacityLimiter(max(1, _cores()))
    call = functools.partial(fn, *args)
    if not heavy:
        return await anyio.to_thread.run_sync(call, limiter=limiter)
    lane = _heavy.get(loop)
    if lane is None:
        lane = _heavy[loop] = anyio.Lock()
    async with lane:
        return await anyio.to_thread.run_sync(call, limiter=limiter)
