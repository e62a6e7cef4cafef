"""Timing the pipeline on the bundled clip pair: shared by ``GET /benchmark`` and
scripts/bench_service.py."""

from __future__ import annotations

import time
from functools import lru_cache

import numpy as np
from dmin.service.pipeline import Pipeline
from dmin.service.schemas import BVHClip, InterpolateRequest
from dmin.service.settings import EXAMPLES_DIR

CLIP_PAIR = ("walk.bvh", "wave.bvh")


@lru_cache(maxsize=1)
def example_pair() -> tuple[str, str]:
    return tuple((EXAMPLES_DIR / n).read_text() for n in CLIP_PAIR)  # type: ignore[return-value]


def stats(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    p50, p95, p99 = np.percentile(a, [50, 95, 99])
    return {
        "p50": round(float(p50), 3),
        "p95": round(float(p95), 3),
        "p99": round(float(p99), 3),
        "mean": round(float(a.mean()), 3),
    }


def run_benchmark(
    pipeline: Pipeline, runs: int, frames: list[int], ik: bool = True
) -> dict[str, dict[str, dict[str, float]]]:
    """Per gap length: stats (ms) of each pipeline stage and of the whole call, BVH in and out,
    without the self-check (the bundled clips hold its stretches for short gaps only, which would
    make one gap cost three transitions and the next one)."""
    before, after = example_pair()
    out: dict[str, dict[str, dict[str, float]]] = {}
    for n in frames:
        req = InterpolateRequest(
            before=BVHClip(bvh=before), after=BVHClip(bvh=after), frames=n, ik=ik, output="bvh", self_check=False
        )
        pipeline.interpolate(req)  # not timed: first call at this gap length
        per_stage: dict[str, list[float]] = {}
        for _ in range(runs):
            t0 = time.perf_counter()
            resp = pipeline.interpolate(req)
            wall = 1000.0 * (time.perf_counter() - t0)
            for k, v in resp.timing_ms.items():
                per_stage.setdefault(k, []).append(float(v))
            per_stage.setdefault("pipeline", []).append(wall)
            # Let other threads (live requests) in between runs.
            time.sleep(0)
        out[str(n)] = {k: stats(v) for k, v in per_stage.items()}
    return out
