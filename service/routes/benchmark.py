"""GET /benchmark: pipeline latency percentiles on the bundled clip pair."""

from __future__ import annotations

from typing import Annotated

from dmin.service.bench import CLIP_PAIR, run_benchmark
from dmin.service.deps import Authorized, PipelineDep, SettingsDep, State
from dmin.service.errors import APIError, ErrorResponse
from dmin.service.offload import run_cpu
from dmin.service.schemas import BenchmarkResult
from fastapi import APIRouter, Query

router = APIRouter(tags=["model"], dependencies=[Authorized])


@router.get(
    "/benchmark",
    response_model=BenchmarkResult,
    responses={c: {"model": ErrorResponse} for c in (401, 422, 503)},
    summary="p50/p95/p99 per stage and for the whole pipeline (BVH in and out, IK on)",
)
async def benchmark(
    pipeline: PipelineDep,
    settings: SettingsDep,
    state: State,
    runs: Annotated[
        int, Query(ge=1, description="timed runs per gap length (bounded by DMIN_MAX_BENCHMARK_RUNS)")
    ] = 20,
    frames: Annotated[
        str, Query(pattern=r"^[0-9]{1,3}(,[0-9]{1,3}){0,9}$", description="comma-separated gap lengths")
    ] = "15,30,60",
) -> BenchmarkResult:
    """Runs are serialised (one benchmark at a time) and execute in a worker thread, so a
    benchmark cannot starve live traffic of the event loop."""
    if runs > settings.max_benchmark_runs:
        raise APIError(
            422,
            "too_many_runs",
            f"runs={runs} is more than the limit of {settings.max_benchmark_runs}",
            {"runs": runs, "limit": settings.max_benchmark_runs},
        )
    gaps = [int(f) for f in frames.split(",")]
    # The work of one call: runs x gap frames, whatever the split between them.
    work = runs * sum(gaps)
    if work > settings.max_benchmark_work:
        raise APIError(
            422,
            "too_much_work",
            f"runs x the sum of the gaps = {work} frames, more than the limit of {settings.max_benchmark_work}",
            {"work": work, "limit": settings.max_benchmark_work},
        )
    bad = [g for g in gaps if not 1 <= g <= pipeline.max_gap]
    if bad:
        raise APIError(
            422,
            "gap_too_long",
            f"gap lengths must be within 1..{pipeline.max_gap}: {bad}",
            {"frames": bad, "max": pipeline.max_gap},
        )
    async with state.benchmark_lock:
        ms = await run_cpu(run_benchmark, pipeline, runs, gaps)
    return BenchmarkResult(runs=runs, frames=gaps, clip_pair=list(CLIP_PAIR), ms=ms)
