"""Micro-batching of concurrent POST /interpolate requests.

Each request is queued; a worker takes everything that is waiting (up to ``max_batch``) and runs
it through :meth:`Pipeline.interpolate_batch` in a thread. No request waits on a timer: at
concurrency 1 a request starts at once, and under load the requests that arrive while a batch
runs form the next batch, so the numpy and onnxruntime calls are shared by many transitions.
Two workers let one batch's Python work overlap the other's onnxruntime call (which releases
the GIL), where the process has two cores for them (:func:`default_workers`).
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass, field
from typing import Any

from dmin.service import offload
from dmin.service.offload import run_cpu
from dmin.service.pipeline import Pipeline
from dmin.service.respond import Answer
from dmin.service.schemas import InterpolateRequest

log = logging.getLogger(__name__)


def default_workers(processes: int) -> int:
    """Batch workers for one of ``processes`` server processes: two where each has two cores or
    more, else one. The second worker overlaps one batch's Python with the other's forward
    pass, which takes a core of its own; without one it only splits the queue into smaller
    batches, each paying its per-batch costs (docs/benchmarks.md, "Service speed")."""
    return 2 if offload.cores() // max(1, processes) >= 2 else 1


@dataclass
class _Job:
    req: InterpolateRequest
    t0: float
    future: asyncio.Future = field(default_factory=lambda: asyncio.get_running_loop().create_future())


class Batcher:
    def __init__(
        self, pipeline: Pipeline, max_batch: int = 32, workers: int = 2, on_batch: Any = None
    ) -> None:
        self.pipeline = pipeline
        self.on_batch = on_batch  # callable(size), for the metrics
        self.max_batch = max_batch
        self.workers = workers
        self._queue: asyncio.Queue[_Job] | None = None
        self._tasks: list[asyncio.Task] = []
        self.batches = 0
        self.items = 0

    def start(self) -> None:
        self._queue = asyncio.Queue()
        self._tasks = [
            asyncio.create_task(self._work(), name=f"dmin-batcher-{i}") for i in range(self.workers)
        ]

    async def stop(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            try:
                await t
            except asyncio.CancelledError:
                pass
        self._tasks = []

    async def submit(self, req: InterpolateRequest, heavy: bool = False) -> Answer | Exception:
        """The response, or the item's exception (APIError / InternalError) as a value. A
        ``heavy`` request (a large body) gains nothing from a micro-batch: it runs alone, in the
        heavy lane (service.offload)."""
        if heavy or self._queue is None:  # or not started (e.g. a bare pipeline in tests)
            return (await run_cpu(self.pipeline.interpolate_batch, [req], heavy=heavy))[0]
        job = _Job(req, time.perf_counter())
        await self._queue.put(job)
        return await job.future

    async def _work(self) -> None:
        assert self._queue is not None
        q = self._queue
        while True:
            jobs = [await q.get()]
            while len(jobs) < self.max_batch and not q.empty():
                jobs.append(q.get_nowait())
            live = [j for j in jobs if not j.future.cancelled()]  # clients that went away
            if not live:
                continue
            try:
                # Each item's total includes its time in the queue.
                results = await run_cpu(
                    self.pipeline.interpolate_batch, [j.req for j in live], [j.t0 for j in live]
                )
            except Exception as exc:  # interpolate_batch reports per item; this is a bug
                log.exception("batch failed")
                results = [exc] * len(live)
            self.batches += 1
            self.items += len(live)
            if self.on_batch is not None:
                self.on_batch(len(live))
            for j, r in zip(live, results, strict=True):
                if not j.future.done():
                    j.future.set_result(r)
            # Not kept while waiting for the next batch: a large request and its response would
            # stay in memory as long as this worker is idle.
            del jobs, live, results, j, r
