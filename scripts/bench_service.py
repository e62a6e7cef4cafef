"""Service speed: the generator alone, then the real server over loopback.

Starts ``dmin serve`` on a free 127.0.0.1 port (the bundled model, or DMIN_GENERATOR_PATH /
DMIN_AIN_PATH), then measures, with bounded loops that stop by themselves:

1. generator forward time at batch 1 for several gap lengths, and at batch 32 (in-process);
2. POST /interpolate, BVH in and out, 30-frame gap, IK on: latency at concurrency 1, and
   throughput and latency at concurrency 16 (a minimal asyncio HTTP/1.1 keep-alive client, so
   that the load generator costs little CPU beside the server);
3. POST /interpolate/batch with 32 items against one item: 32 copies of the pair (the items
   share their clips, which the route parses once), and 32 distinct pairs (each clip text
   differs in one number, so that nothing is shared);
4. start-to-ready time and the server's RSS after the runs (every process with --workers).

Run from the repository root: ``python -m scripts.bench_service [--out results.json]``. With
``--http-only``, only the second item, printed as one JSON line: short enough to alternate two
checkouts (each with its own venv) on one machine, one server start per line::

    for tree in ../base .; do (cd $tree && .venv/bin/python -m scripts.bench_service --http-only \
        --tag $tree --load 3000 --max-seconds 20 --before ... --after ... --frames 60); done

Prints a Markdown table and writes the numbers as JSON (--out). Only 127.0.0.1 is contacted.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

from tests.localserver import descendants, free_port, rss_mb, start, stop, wait_ready

ROOT = Path(__file__).resolve().parent.parent

EXAMPLES = ROOT / "service" / "examples"


def pct(values: list[float]) -> dict[str, float]:
    a = np.asarray(values)
    return {
        "p50": float(np.percentile(a, 50)),
        "p95": float(np.percentile(a, 95)),
        "p99": float(np.percentile(a, 99)),
        "n": len(values),
    }


def generator_bench(gen: Path, ain: Path, runs: int, threads: int) -> dict:
    from dmin.motion.bvh import read_bvh
    from dmin.motion.image import make_window
    from dmin.service.engine import Engine

    a, b = read_bvh(EXAMPLES / "walk.bvh"), read_bvh(EXAMPLES / "wave.bvh")
    out: dict[str, dict] = {}
    with Engine(gen, ain, intra_threads=threads) as e:
        e.warm_up()
        for n in (5, 15, 30, 60, 90):
            w = make_window(a.lrot, a.lpos, b.lrot, b.lpos, n, e.layout)
            for batch in (1, 32):
                canvas, mask = np.repeat(w.canvas[None], batch, 0), np.repeat(w.mask[None], batch, 0)
                e.generate(canvas, mask)
                ts = []
                for _ in range(runs if batch == 1 else max(5, runs // 10)):
                    t = time.perf_counter()
                    e.generate(canvas, mask)
                    ts.append(1000 * (time.perf_counter() - t))
                out[f"gap{n}_batch{batch}"] = pct(ts)
    return out


def pipeline_cpu(gen: Path, ain: Path, runs: int) -> dict:
    """CPU time (this thread) of the whole pipeline, BVH in and out, IK on, 30-frame gap: one
    transition, and per transition in a batch of 32. Thread CPU time is what a call costs on a
    free core, whatever else the machine runs."""
    from dmin.service.engine import Engine
    from dmin.service.pipeline import Pipeline
    from dmin.service.schemas import BVHClip, InterpolateRequest

    engine = Engine(gen, ain)
    p = Pipeline(engine)
    before, after = (EXAMPLES / "walk.bvh").read_text(), (EXAMPLES / "wave.bvh").read_text()
    req = InterpolateRequest(
        before=BVHClip(bvh=before), after=BVHClip(bvh=after), frames=30, ik=True, output="bvh"
    )
    out = {}
    for batch in (1, 32):
        reqs = [req] * batch
        p.interpolate_batch(reqs)
        ts = []
        for _ in range(runs if batch == 1 else max(5, runs // 20)):
            t = time.thread_time()
            p.interpolate_batch(reqs)
            ts.append(1000 * (time.thread_time() - t))
        out[f"batch{batch}"] = pct(ts)
    engine.close()
    return out


class Conn:
    """One keep-alive HTTP/1.1 connection; requests are pre-encoded bytes."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port

    async def open(self) -> None:
        self.r, self.w = await asyncio.open_connection(self.host, self.port)

    async def send(self, raw: bytes) -> tuple[int, bytes]:
        self.w.write(raw)
        head = await self.r.readuntil(b"\r\n\r\n")
        status = int(head.split(b" ", 2)[1])
        length = 0
        for line in head.split(b"\r\n"):
            if line.lower().startswith(b"content-length:"):
                length = int(line.split(b":", 1)[1])
        body = await self.r.readexactly(length)
        return status, body

    def close(self) -> None:
        self.w.close()


def request_bytes(path: str, body: bytes, port: int) -> bytes:
    return (
        f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(body)}\r\n\r\n"
    ).encode() + body


async def run_load(port: int, raw: bytes, concurrency: int, total: int, max_s: float) -> dict:
    conns = [Conn("127.0.0.1", port) for _ in range(concurrency)]
    for c in conns:
        await c.open()
    lat: list[float] = []
    errors = 0
    sent = 0
    deadline = time.perf_counter() + max_s

    async def worker(c: Conn) -> None:
        nonlocal sent, errors
        while sent < total and time.perf_counter() < deadline:
            sent += 1
            t = time.perf_counter()
            status, _ = await c.send(raw)
            lat.append(1000 * (time.perf_counter() - t))
            if status != 200:
                errors += 1

    t0 = time.perf_counter()
    await asyncio.gather(*(worker(c) for c in conns))
    wall = time.perf_counter() - t0
    for c in conns:
        c.close()
    return {
        "concurrency": concurrency,
        "requests": len(lat),
        "errors": errors,
        "wall_s": wall,
        "rps": len(lat) / wall,
        **pct(lat),
    }




def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process and its descendants (threads included)."""
    total = 0.0
    for p in descendants(pid):
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


def distinct_items(item: dict, n: int) -> list[dict]:
    """n copies of a BVH item whose clip texts all differ (the first frame's first number is
    nudged by k * 1e-4 cm), at the same size, so that no item can share another's parse."""

    def nudge(text: str, k: int) -> str:
        head, motion = text.split("Frame Time:", 1)
        time_line, first, rest = motion.split("\n", 2)
        vals = first.split()
        vals[0] = f"{float(vals[0]) + k * 1e-4:.6f}"
        return f"{head}Frame Time:{time_line}\n{' '.join(vals)}\n{rest}"

    return [
        {**item, "before": {"bvh": nudge(item["before"]["bvh"], k)}, "after": {"bvh": nudge(item["after"]["bvh"], k)}}
        for k in range(n)
    ]






def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=200, help="requests at concurrency 1 (and generator runs)")
    ap.add_argument(
        "--load", type=int, default=2000, help="requests at concurrency 16 (stops after --max-seconds)"
    )
    ap.add_argument("--max-seconds", type=float, default=30.0)
    ap.add_argument("--out", type=Path, default=None, help="write the numbers as JSON")
    ap.add_argument("--workers", type=int, default=1, help="server processes (DMIN_WORKERS)")
    ap.add_argument("--before", type=Path, default=EXAMPLES / "walk.bvh", help="the before clip of the HTTP runs")
    ap.add_argument("--after", type=Path, default=EXAMPLES / "wave.bvh", help="the after clip of the HTTP runs")
    ap.add_argument("--frames", type=int, default=30, help="the gap of the HTTP runs, in the clips' frames")
    ap.add_argument("--keys", type=int, default=0, help="inner keys in the HTTP runs' request (poses of the before clip, spread over the gap)")
    ap.add_argument(
        "--http-only", action="store_true",
        help="only the warm-up and the concurrency 1 and 16 runs (one JSON line): short enough to alternate two checkouts",
    )  # fmt: skip
    ap.add_argument("--tag", default="", help="with --http-only: copied into the JSON line")
    args = ap.parse_args()

    from dmin.service.settings import Settings

    s = Settings()
    gen, ain = s.generator_path, s.ain_path
    res: dict = {
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "platform": platform.platform(),
            "load_avg_before": os.getloadavg(),
        },
        "models": {"generator": str(gen), "ain": str(ain)},
    }
    if not args.http_only:
        res["generator_ms"] = generator_bench(gen, ain, args.runs, s.ort_intra_op_threads)
        res["pipeline_cpu_ms"] = pipeline_cpu(gen, ain, args.runs)

    port = free_port()
    env = {
        **os.environ,
        "DMIN_GENERATOR_PATH": str(gen),
        "DMIN_AIN_PATH": str(ain),
        "DMIN_API_TOKEN": "",
        "DMIN_WORKERS": str(args.workers),
    }
    res["workers"] = args.workers
    log_path = Path(tempfile.mkstemp(prefix="dmin-bench-", suffix=".log")[1])
    t0 = time.perf_counter()
    with open(log_path, "wb") as log_file:
        proc = start(port, env, log_file)
    try:
        base = f"http://127.0.0.1:{port}"
        wait_ready(base, proc, 120, log_path)
        res["start_to_ready_s"] = time.perf_counter() - t0
        wait_ready(base, proc, 120, log_path, workers=args.workers)
        res["start_to_all_ready_s"] = time.perf_counter() - t0
        before, after = args.before.read_text(), args.after.read_text()
        item = {"before": {"bvh": before}, "after": {"bvh": after}, "frames": args.frames, "ik": True, "output": "bvh"}
        if args.keys:
            lines = before.split("Frame Time:", 1)[1].strip().split("\n")[1:]
            step = args.frames / (args.keys + 1)
            item["keys"] = [{"frame": round((k + 1) * step), "bvh": lines[len(lines) // 2 - 3 * k]} for k in range(args.keys)]
        res["keys"] = args.keys
        one = request_bytes("/interpolate", json.dumps(item).encode(), port)
        batch1 = request_bytes("/interpolate/batch", json.dumps({"items": [item]}).encode(), port)
        batch32 = request_bytes("/interpolate/batch", json.dumps({"items": [item] * 32}).encode(), port)
        distinct32 = request_bytes(
            "/interpolate/batch", json.dumps({"items": distinct_items(item, 32)}).encode(), port
        )
        asyncio.run(run_load(port, one, 1, 20, 10))  # warm
        for key, conc, total in (("c1", 1, args.runs), ("c16", 16, args.load)):
            c0 = cpu_s(proc.pid)
            res[key] = asyncio.run(run_load(port, one, conc, total, args.max_seconds))
            # Server CPU per request: much less sensitive to a busy machine than wall time.
            res[key]["server_cpu_ms_per_request"] = (
                1000 * (cpu_s(proc.pid) - c0) / max(res[key]["requests"], 1)
            )
        if args.http_only:
            line = {"tag": args.tag, "workers": args.workers}
            for key in ("c1", "c16"):
                r = res[key]
                line.update({f"{key}_p50_ms": round(r["p50"], 2), f"{key}_rps": round(r["rps"], 1),
                             f"{key}_server_cpu_ms": round(r["server_cpu_ms_per_request"], 2), f"{key}_errors": r["errors"]})  # fmt: skip
            print(json.dumps(line), flush=True)
            return 0
        res["batch1"] = asyncio.run(run_load(port, batch1, 1, 30, args.max_seconds))
        res["batch32"] = asyncio.run(run_load(port, batch32, 1, 30, args.max_seconds))
        res["distinct32"] = asyncio.run(run_load(port, distinct32, 1, 30, args.max_seconds))
        res["batch32_over_1"] = res["batch32"]["p50"] / res["batch1"]["p50"]
        res["distinct32_over_1"] = res["distinct32"]["p50"] / res["batch1"]["p50"]
        procs = descendants(proc.pid)
        res["rss_mb_per_process"] = {str(p): rss_mb(p) for p in procs}
        res["rss_mb"] = max(res["rss_mb_per_process"].values())
        res["rss_mb_total"] = sum(res["rss_mb_per_process"].values())
        with urllib.request.urlopen(base + "/benchmark?runs=50&frames=15,30,60", timeout=120) as r:
            res["benchmark_route"] = json.load(r)["ms"]
    finally:
        stop(proc)
        log_path.unlink(missing_ok=True)
    res["machine"]["load_avg_after"] = os.getloadavg()

    g = res["generator_ms"]
    print(
        f"machine: {res['machine']['cpus']} CPUs, load {res['machine']['load_avg_before'][0]:.2f}; python {res['machine']['python']}"
    )
    print("| measure | p50 ms | p95 ms | p99 ms | other |")
    print("| --- | --- | --- | --- | --- |")
    for n in (5, 15, 30, 60, 90):
        x = g[f"gap{n}_batch1"]
        print(f"| generator forward, batch 1, gap {n} | {x['p50']:.2f} | {x['p95']:.2f} | {x['p99']:.2f} | |")
    x = g["gap30_batch32"]
    print(f"| generator forward, batch 32, gap 30 | {x['p50']:.2f} | {x['p95']:.2f} | {x['p99']:.2f} | |")
    pc = res["pipeline_cpu_ms"]
    one = pc["batch1"]
    print(
        f"| pipeline CPU, 1 transition (in-process) | {one['p50']:.2f} | {one['p95']:.2f} | {one['p99']:.2f} | thread CPU time |"
    )
    b32 = {k: v / 32 for k, v in pc["batch32"].items() if k != "n"}
    print(
        f"| pipeline CPU per transition, batch of 32 | {b32['p50']:.2f} | {b32['p95']:.2f} | {b32['p99']:.2f} | thread CPU / 32 |"
    )
    for k, label in (
        ("c1", "POST /interpolate, concurrency 1"),
        ("c16", "POST /interpolate, concurrency 16"),
    ):
        x = res[k]
        print(
            f"| {label} | {x['p50']:.2f} | {x['p95']:.2f} | {x['p99']:.2f} | {x['rps']:.0f} req/s, "
            f"{x['requests']} requests, {x['errors']} errors, server CPU {x['server_cpu_ms_per_request']:.1f} ms/request |"
        )
    for k, label in (
        ("batch1", "POST /interpolate/batch, 1 item"),
        ("batch32", "POST /interpolate/batch, 32 items (one pair 32 times)"),
        ("distinct32", "POST /interpolate/batch, 32 items (32 distinct pairs)"),
    ):
        x = res[k]
        print(f"| {label} | {x['p50']:.2f} | {x['p95']:.2f} | {x['p99']:.2f} | |")
    print(
        f"\nworkers {args.workers}; batch of 32 / one: {res['batch32_over_1']:.1f}x (distinct pairs "
        f"{res['distinct32_over_1']:.1f}x); start to ready {res['start_to_ready_s']:.2f} s "
        f"(every worker {res['start_to_all_ready_s']:.2f} s); "
        f"RSS largest process {res['rss_mb']:.0f} MB, all processes {res['rss_mb_total']:.0f} MB"
    )
    r30 = res["benchmark_route"]["30"]
    print("GET /benchmark, gap 30 (ms p50): " + ", ".join(f"{k} {v['p50']:.2f}" for k, v in r30.items()))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
