"""Runs the pipeline's batched stages: times each stage per item and fails items one by one.

A stage is a function from a list of records (each carrying its :class:`Job`) to one result per
record, the next stage's record or the exception that failed that item. The runner keeps the
survivors, records the failures on their jobs and adds the stage's wall time to each item's
timings, which become the response's ``timing_ms`` and the per-stage metrics.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol, TypeVar

from dmin.service.errors import APIError

log = logging.getLogger(__name__)


class NonFiniteOutput(RuntimeError):
    """A model returned NaN or infinity: a server fault (500), never a 200 with bad numbers."""


class InternalError(Exception):
    """An unexpected failure of one item, kept with its traceback for the route to re-raise."""

    def __init__(self, exc: BaseException) -> None:
        super().__init__(repr(exc))
        self.original = exc


@dataclass(eq=False)
class Job:
    """One transition's passage through the stages: ``index`` in the request list, ``t0`` when
    it arrived, its stage timings (ms) and, once it failed, its error."""

    index: int
    t0: float
    timing: dict[str, float] = field(default_factory=dict)
    error: APIError | InternalError | None = None


class Record(Protocol):
    @property
    def job(self) -> Job: ...


R = TypeVar("R", bound=Record)
S = TypeVar("S")


def fail(job: Job, exc: Exception) -> None:
    """Record an item's error: a client mistake as it is, anything else logged as a fault."""
    if isinstance(exc, (APIError, InternalError)):
        job.error = exc
    else:
        log.error("transition failed: %r", exc, exc_info=exc)
        job.error = InternalError(exc)


def each(fn: Callable[[R], S]) -> Callable[[list[R]], list[S | Exception]]:
    """A per-item function as a stage: one item's exception fails that item only."""

    def run(todo: list[R]) -> list[S | Exception]:
        out: list[S | Exception] = []
        for r in todo:
            try:
                out.append(fn(r))
            except Exception as exc:  # one item's failure must not stop the rest
                out.append(exc)
        return out

    return run


def add_time(job: Job, stage: str, ms: float) -> None:
    job.timing[stage] = round(job.timing.get(stage, 0.0) + ms, 3)


def stage(name: str, todo: Sequence[R], fn: Callable[[list[R]], Sequence[S | Exception]]) -> list[S]:
    """Run ``fn`` on the live records of ``todo``, timed as stage ``name``: the results that
    are not exceptions, in order. A stage that raises fails all its items."""
    live = [r for r in todo if r.job.error is None]
    if not live:
        return []
    t = time.perf_counter()
    try:
        out = fn(live)
    except Exception as exc:  # a failed batched step fails its items only
        out = [exc] * len(live)
    ms = 1000.0 * (time.perf_counter() - t)
    kept: list[S] = []
    for r, o in zip(live, out, strict=True):
        add_time(r.job, name, ms)
        if isinstance(o, Exception):
            if r.job.error is None:
                fail(r.job, o)
        elif r.job.error is None:
            kept.append(o)
    return kept
