"""Load test: the real server over loopback, mixed routes, fixed concurrency, fixed duration.

    python scripts/load_test.py                       # 60 s at concurrency 32
    python scripts/load_test.py --seconds 20 --concurrency 8 --out load.json

Starts ``dmin serve`` on a free 127.0.0.1 port (the bundled model, or DMIN_GENERATOR_PATH /
DMIN_AIN_PATH) and runs ``--concurrency`` client threads, each with a keep-alive connection,
cycling through a mix of routes: /interpolate with BVH in JSON, with the JSON clip form, with
multipart files, with output bvh; /interpolate/batch (4 items); /predict-length; /health;
/model. Every request must succeed (2xx, the expected body); anything else is an error.

The server's RSS is read from /proc after a short warm-up (start) and at the end; the run stops
by itself after --seconds (each request has a timeout; the server is terminated at the end).
Prints a summary and writes JSON (--out). Only 127.0.0.1 is contacted.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from dmin.service.localserver import free_port, rss_mb, start, stop, wait_ready

ROOT = Path(__file__).resolve().parent.parent

EXAMPLES = ROOT / "service" / "examples"


def requests_mix() -> list[tuple[str, str, dict[str, Any]]]:
    from dmin.motion.bvh import read_bvh
    from dmin.motion.clipjson import motion_to_clip

    walk, wave = (EXAMPLES / "walk.bvh").read_text(), (EXAMPLES / "wave.bvh").read_text()
    body = {"before": {"bvh": walk}, "after": {"bvh": wave}, "frames": 30}
    clips = {"before": motion_to_clip(read_bvh(walk)), "after": motion_to_clip(read_bvh(wave)), "frames": 15}
    return [
        ("interpolate-bvh", "/interpolate", {"json": body}),
        ("interpolate-clip", "/interpolate", {"json": clips}),
        (
            "interpolate-multipart",
            "/interpolate",
            {"files": {"before": ("a.bvh", walk), "after": ("b.bvh", wave)}, "data": {"output": "bvh"}},
        ),
        ("interpolate-ain-slerp", "/interpolate", {"json": {**body, "frames": None, "method": "slerp"}}),
        ("batch-4", "/interpolate/batch", {"json": {"items": [body, clips, body, clips]}}),
        ("predict-length", "/predict-length", {"json": {"before": body["before"], "after": body["after"]}}),
        ("health", "/health", {}),
        ("model", "/model", {}),
    ]


def ok(name: str, r: httpx.Response) -> bool:
    if r.status_code != 200:
        return False
    d = r.json()
    if name.startswith("interpolate"):
        return d["frames"] >= 1 and len(d["transition"]["rotations"]) == d["frames"]
    if name.startswith("batch"):
        return all("error" not in x for x in d["results"])
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--concurrency", type=int, default=32)
    ap.add_argument("--warmup", type=float, default=5.0, help="seconds of load before the start RSS")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)

    port = free_port()
    base = f"http://127.0.0.1:{port}"
    env = {**os.environ, "DMIN_API_TOKEN": ""}
    t_start = time.perf_counter()
    proc = start(port, env, subprocess.DEVNULL)
    try:
        try:
            wait_ready(base, proc, 120)
        except RuntimeError:
            sys.stderr.write("load_test: the server did not become ready\n")
            return 2
        ready_s = time.perf_counter() - t_start
        rss_ready = rss_mb(proc.pid)

        mix = requests_mix()
        lock = threading.Lock()
        lat: dict[str, list[float]] = {name: [] for name, _, _ in mix}
        errors: list[str] = []
        phase = {"measure": False, "stop": False}

        def worker(i: int) -> None:
            order = itertools.cycle(mix[i % len(mix) :] + mix[: i % len(mix)])
            with httpx.Client(base_url=base, timeout=60) as c:
                while not phase["stop"]:
                    name, path, kw = next(order)
                    t0 = time.perf_counter()
                    try:
                        r = c.post(path, **kw) if kw else c.get(path)
                        good = ok(name, r)
                        why = f"{name}: {r.status_code} {r.text[:200]}"
                    except Exception as exc:  # noqa: BLE001 - counted as an error
                        good, why = False, f"{name}: {exc!r}"
                    dt = time.perf_counter() - t0
                    if phase["measure"]:
                        with lock:
                            if good:
                                lat[name].append(dt)
                            else:
                                errors.append(why)

        threads = [threading.Thread(target=worker, args=(i,), daemon=True) for i in range(args.concurrency)]
        for t in threads:
            t.start()
        time.sleep(args.warmup)
        rss_start = rss_mb(proc.pid)
        phase["measure"] = True
        t0 = time.perf_counter()
        series = [round(rss_start, 1)]
        while (left := args.seconds - (time.perf_counter() - t0)) > 0:
            time.sleep(min(10.0, left))
            series.append(round(rss_mb(proc.pid), 1))  # every 10 s: a leak climbs, a warm-up flattens
        phase["measure"] = False
        wall = time.perf_counter() - t0
        rss_end = rss_mb(proc.pid)
        phase["stop"] = True
        for t in threads:
            t.join(70)

        every = [x for v in lat.values() for x in v]
        ms = lambda a, q: round(1000 * float(np.percentile(a, q)), 1) if a else None  # noqa: E731
        result = {
            "seconds": round(wall, 1),
            "concurrency": args.concurrency,
            "requests": len(every) + len(errors),
            "errors": len(errors),
            "first_errors": errors[:5],
            "throughput_rps": round(len(every) / wall, 1),
            "p50_ms": ms(every, 50),
            "p99_ms": ms(every, 99),
            "routes": {k: {"n": len(v), "p50_ms": ms(v, 50), "p99_ms": ms(v, 99)} for k, v in lat.items()},
            "ready_s": round(ready_s, 2),
            "rss_mb": {"ready": round(rss_ready, 1), "start": round(rss_start, 1), "end": round(rss_end, 1)},
            "rss_series_mb": series,
            "rss_growth_pct": round(100 * (rss_end - rss_start) / rss_start, 1),
            "cpus": os.cpu_count(),
            "loadavg_1m": round(os.getloadavg()[0], 2),
        }
    finally:
        stop(proc, 15)

    sys.stdout.write(json.dumps(result, indent=2) + "\n")
    if args.out:
        args.out.write_text(json.dumps(result, indent=2) + "\n")
    return 0 if result["errors"] == 0 and result["rss_growth_pct"] <= 10 else 1


if __name__ == "__main__":
    raise SystemExit(main())
