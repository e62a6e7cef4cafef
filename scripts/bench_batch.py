"""Bulk throughput of ``dmin batch``: transitions per second for 1 and 2 local processes and a
local Ray instance with 2 workers, on pairs of the shipped example clips and the test fixtures.

    python scripts/bench_batch.py                       # 200 pairs, 30 frames, IK on, 3 runs each
    python scripts/bench_batch.py --pairs 200 --repeat 3 --out runs/bench/batch.json

The pairs: every ordered pair of two different clips that share a skeleton (the bundled walk and
wave with the Bandai fixtures; the CMU fixtures between themselves, through the rig mapping),
repeated in turn up to --pairs rows. Each run writes into a fresh temporary folder (nothing is
resumed). ``wall`` is the whole job, worker start and model load included (Ray itself is started
before the clock: a cluster is up before a job is sent to it); ``steady`` counts from the first
chunk's results to the last. Efficiency: the 2-worker rate over twice the 1-process rate (of
wall and of steady). The
median of --repeat runs is reported, as a markdown table. Needs the cluster extra for the Ray
row (skipped with a note without it). Run it on an idle machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import tempfile
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from dmin.motion.bvh import read_bvh
from dmin.service.bulk import Outcome, Row, Task, worker_settings
from dmin.service.bulk_job import Backend, local_backend, run_job
from dmin.service.settings import EXAMPLES_DIR, Settings

FIXTURES = Path(__file__).resolve().parent.parent / "tests" / "fixtures"


def clip_pairs() -> list[tuple[Path, Path]]:
    """Ordered pairs of different clips with the same skeleton (names and parents) and rate."""
    clips = sorted(EXAMPLES_DIR.glob("*.bvh")) + sorted(FIXTURES.glob("*/*.bvh"))
    groups: dict[tuple, list[Path]] = {}
    for p in clips:
        m = read_bvh(p)
        groups.setdefault((tuple(m.names), tuple(int(x) for x in m.parents), round(m.fps, 3)), []).append(p)
    return [(a, b) for g in groups.values() for a in g for b in g if a != b]


def make_rows(n: int, frames: int) -> list[Row]:
    pairs = clip_pairs()
    out = []
    for i in range(n):
        a, b = pairs[i % len(pairs)]
        out.append(Row(i, a, b, frames, {}, f"{i:06d}-{a.stem}-{b.stem}.bvh"))
    return out


class Clocked:
    """A backend wrapper that notes when each chunk's results arrive (for the steady rate)."""

    def __init__(self, inner: Backend) -> None:
        self.inner = inner
        self.arrivals: list[tuple[float, int]] = []

    def __call__(self, chunks: Iterable[list[Task]]) -> Iterator[list[Outcome]]:
        for outcomes in self.inner(chunks):
            self.arrivals.append((time.perf_counter(), len(outcomes)))
            yield outcomes


def one_run(rows: list[Row], backend: Backend, chunk: int) -> dict[str, float]:
    clocked = Clocked(backend)
    out = Path(tempfile.mkdtemp(prefix="dmin-bench-batch-"))
    try:
        s = run_job(rows, out, clocked, chunk, progress=False)
    finally:
        shutil.rmtree(out, ignore_errors=True)
    if s.failed:
        raise SystemExit(f"bench_batch: {s.failed} rows failed")
    (t_first, _), (t_last, _) = clocked.arrivals[0], clocked.arrivals[-1]
    after_first = sum(n for _, n in clocked.arrivals[1:])
    steady = after_first / (t_last - t_first) if t_last > t_first else float("nan")
    return {"seconds": s.seconds, "per_second": s.per_second, "steady_per_second": steady}


def median_of(runs: list[dict[str, float]]) -> dict[str, float]:
    return {k: statistics.median(r[k] for r in runs) for k in runs[0]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=200, help="rows (transitions) per run")
    ap.add_argument("--frames", type=int, default=30, help="transition length")
    ap.add_argument("--chunk-size", type=int, default=32)
    ap.add_argument("--repeat", type=int, default=3, help="runs per configuration (the median is reported)")
    ap.add_argument("--generator", type=Path, default=None)
    ap.add_argument("--ain", type=Path, default=None)
    ap.add_argument("--no-ray", action="store_true", help="local processes only")
    ap.add_argument("--out", type=Path, default=None, help="also write the numbers as JSON")
    args = ap.parse_args()

    over = {k: v for k, v in (("generator_path", args.generator), ("ain_path", args.ain)) if v is not None}
    settings = Settings(**over)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    rows = make_rows(args.pairs, args.frames)

    configs: list[tuple[str, int, Any]] = [
        # As `dmin batch -j N` sizes them: the cores a process does not need run its forward passes.
        ("local processes", 1, lambda: local_backend(worker_settings(settings, max(1, cores // 1)), 1)),
        ("local processes", 2, lambda: local_backend(worker_settings(settings, max(1, cores // 2)), 2)),
    ]
    ray: Any = None
    if not args.no_ray:
        try:
            import ray
        except ImportError:
            print("(no Ray row: pip install -e '.[cluster]')")
    if ray is not None:
        from dmin.service.bulk_ray import ray_backend

        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        configs.append(
            ("Ray, local instance", 2, lambda: ray_backend("auto", worker_settings(settings, 1), 2))
        )

    results: list[dict[str, Any]] = []
    try:
        for name, workers, make in configs:
            runs = [one_run(rows, make(), args.chunk_size) for _ in range(args.repeat)]
            results.append({"backend": name, "workers": workers, **median_of(runs), "runs": runs})
    finally:
        if ray is not None:
            ray.shutdown()

    base, base_steady = results[0]["per_second"], results[0]["steady_per_second"]
    import onnxruntime

    print(
        f"{args.pairs} transitions ({args.frames} frames, IK on, BVH out), chunks of {args.chunk_size}, "
        f"median of {args.repeat} runs; {cores} cores, {platform.processor() or platform.machine()}, "
        f"Python {platform.python_version()}, onnxruntime {onnxruntime.__version__}, model {settings.generator_path.name}\n"
    )
    print(
        "| backend | workers | wall (s) | transitions/s | steady transitions/s "
        "| scaling efficiency (wall / steady) |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for r in results:
        r["efficiency"] = r["per_second"] / (r["workers"] * base) if base else float("nan")
        r["steady_efficiency"] = (
            r["steady_per_second"] / (r["workers"] * base_steady) if base_steady else float("nan")
        )
        print(
            f"| {r['backend']} | {r['workers']} | {r['seconds']:.2f} | {r['per_second']:.1f} | "
            f"{r['steady_per_second']:.1f} | {100 * r['efficiency']:.0f} % / {100 * r['steady_efficiency']:.0f} % |"
        )
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(
            json.dumps({"pairs": args.pairs, "frames": args.frames, "results": results}, indent=2)
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
