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


async def run_cpu(fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)`` in a worker thread, one of at most as many as there are cores."""
    loop = asyncio.get_running_loop()
    limiter = _limiters.get(loop)
    if limiter is None:
        limiter = _limiters[loop] = anyio.CapacityLimiter(max(1, _cores()))
    return await anyio.to_thread.run_sync(functools.partial(fn, *args), limiter=limiter)
