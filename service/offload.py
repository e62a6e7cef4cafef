"""CPU-bound work off the event loop, at most one thread per core at a time.

Parsing a large body, running the pipeline and serialising a response hold the GIL for long
stretches. Sent to an unbounded thread pool, eight such requests make eight threads that the
event loop queues behind for the GIL, so even ``/health`` waits; with one thread per core the
loop waits for at most as many. One limiter for all of them. Large requests' work
(``heavy=True``, see ``body.is_heavy``) also takes one heavy lane, so that however many arrive,
the loop competes for the GIL with one of them.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable
from typing import Any, TypeVar

import anyio
import anyio.to_thread
from anyio.lowlevel import RunVar

T = TypeVar("T")

# One limiter and one heavy lane per event loop (a test client runs its own loop).
_limiter: RunVar[anyio.CapacityLimiter] = RunVar("dmin_cpu_limiter")
_lane: RunVar[anyio.Lock] = RunVar("dmin_heavy_lane")

# Requests whose bodies reach this size are heavy (body.is_heavy): their CPU work runs in the lane.
HEAVY_FROM = 1 << 20


def cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _of(var: RunVar[Any], make: Callable[[], Any]) -> Any:
    try:
        return var.get()
    except LookupError:
        var.set(value := make())
        return value


async def run_cpu(fn: Callable[..., T], *args: Any, heavy: bool = False) -> T:
    """``fn(*args)`` in a worker thread, one of at most as many as there are cores. ``heavy``
    work (a large request's) also waits for the one heavy lane: however many large requests
    arrive, they hold one thread, and the event loop competes for the GIL with one of them."""
    limiter: anyio.CapacityLimiter = _of(_limiter, lambda: anyio.CapacityLimiter(max(1, cores())))
    async with _of(_lane, anyio.Lock) if heavy else contextlib.nullcontext():
        return await anyio.to_thread.run_sync(fn, *args, limiter=limiter)
