"""Load test: the real server over loopback, mixed routes, fixed concurrency, fixed duration.

    python -m scripts.load_test                       # 60 s at concurrency 32
    python -m scripts.load_test --seconds 20 --concurrency 8 --out load.json

Starts ``dmin serve`` on a free 127.0.0.1 port (the bundled model, or DMIN_GENERATOR_PATH /
DMIN_AIN_PATH) and runs ``--concurrency`` client threads, each with a keep-alive connection,
cycling through a mix of routes: /interpolate with BVH in JSON, with the JSON clip form, with
multipart files, with output bvh; /interpolate/batch (4 items); /predict-length; /health;
/model. Every request must succeed (2xx, the expected body); anything else is an error.

The server's RSS is read from /proc after a short warm-up (start) and at the end; the run stops
by itself after --seconds (each request has a timeout; the server is terminated at the end).
Prints a summary and writes JSON (--out). Only 127.0.0.1 is contacted.

``--heavy`` measures the work budgets' other side instead: after --warmup seconds of the mix
above at concurrency 2 (the warm RSS), ``--concurrency`` clients send the heaviest requests the
default budgets accept (two 512-joint clips filling the body limit; the same with the clips
echoed in BVH; a batch of 512-joint items up to DMIN_MAX_OUTPUT), pre-encoded, while one more
client, in a process of its own, asks ``/health`` every 10 ms. It prints the /health p50/p99/max
during the load (target: p99 <= 50 ms) and the RSS every half second for 10 s after the last
heavy request (target: back within 20% of the warm RSS by then):

    python -m scripts.load_test --heavy --seconds 30 --concurrency 8 --out heavy.json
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

from tests.localserver import free_port, rss_mb, start, stop, wait_ready

ROOT = Path(__file__).resolve().parent.parent

EXAMPLES = ROOT / "service" / "examples"


def requests_mix() -> list[tuple[str, str, dict[str, Any]]]:
    from dmin.motion.bvh import parse_bvh
    from dmin.motion.clipjson import motion_to_clip

    walk, wave = (EXAMPLES / "walk.bvh").read_text(), (EXAMPLES / "wave.bvh").read_text()
    body = {"before": {"bvh": walk}, "after": {"bvh": wave}, "frames": 30}
    clips = {"before": motion_to_clip(parse_bvh(walk)), "after": motion_to_clip(parse_bvh(wave)), "frames": 15}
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


def chain_bvh(joints: int, frames: int, seed: int) -> str:
    """A chain of ``joints`` joints (a root with six channels, the rest three), ``frames``
    frames of one-digit angles: the most joint-frames a body of a given size can hold."""
    lines = ["HIERARCHY", "ROOT j0", "{", "  OFFSET 0 0 0", "  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"]
    for j in range(1, joints):
        lines += [f"JOINT j{j}", "{", "  OFFSET 0 1 0", "  CHANNELS 3 Zrotation Xrotation Yrotation"]
    lines += ["End Site", "{", "  OFFSET 0 1 0", "}"] + ["}"] * joints
    values = np.random.default_rng(seed).integers(0, 10, (frames, 6 + 3 * (joints - 1)))
    rows = [" ".join(map(str, r)) for r in values.tolist()]
    return "\n".join([*lines, "MOTION", f"Frames: {frames}", "Frame Time: 0.0333333", *rows]) + "\n"


def heavy_mix() -> list[tuple[str, str, bytes]]:
    """(name, path, JSON body) of the heaviest requests the default settings accept."""
    from dmin.service.settings import Settings

    s = Settings()
    joints, gap = s.max_joints, 90
    per_frame = 2 * (6 + 3 * (joints - 1)) + 1  # one digit and a space per channel, "\n" as two
    # Two clips within the body limit and the work budget (read + the gap written).
    big = min((s.max_body_bytes - 200 * joints) // (2 * per_frame), (s.max_work - joints * gap) // (2 * joints))
    # Echoed in BVH, the clips count twice.
    echo = min(big, (s.max_work - joints * gap) // (4 * joints))
    items = s.max_output // (joints * gap)
    one = chain_bvh(joints, 1, 2)

    def body(obj: dict[str, Any]) -> bytes:
        return json.dumps(obj).encode()

    pair = {"before": {"bvh": chain_bvh(joints, big, 0)}, "after": {"bvh": chain_bvh(joints, big, 1)}}
    ctx = {"before": {"bvh": chain_bvh(joints, echo, 0)}, "after": {"bvh": chain_bvh(joints, echo, 1)}}
    item = {"before": {"bvh": one}, "after": {"bvh": one}, "frames": gap, "method": "slerp"}
    return [
        ("heavy-pair", "/interpolate", body({**pair, "frames": gap, "method": "slerp"})),
        ("heavy-echo", "/interpolate", body({**ctx, "frames": gap, "method": "slerp", "output": "bvh", "include_context": True})),
        ("heavy-batch", "/interpolate/batch", body({"items": [item] * items})),
    ]


def heavy_phase(base: str, pid: int, args: argparse.Namespace) -> dict[str, Any]:
    """Warm RSS, then the heavy mix at --concurrency with /health probed, then 10 s of RSS."""
    mix = requests_mix()
    heavy = heavy_mix()
    stop_at = {"warm": False, "heavy": False}
    lat: dict[str, list[float]] = {name: [] for name, _, _ in heavy}
    errors: list[str] = []
    lock = threading.Lock()

    def light(i: int) -> None:
        order = itertools.cycle(mix[i:] + mix[:i])
        with httpx.Client(base_url=base, timeout=60) as c:
            while not stop_at["warm"]:
                name, path, kw = next(order)
                r = c.post(path, **kw) if kw else c.get(path)
                if not ok(name, r):
                    with lock:
                        errors.append(f"{name}: {r.status_code} {r.text[:200]}")

    def worker(i: int) -> None:
        order = itertools.cycle(heavy[i % len(heavy) :] + heavy[: i % len(heavy)])
        headers = {"content-type": "application/json"}
        with httpx.Client(base_url=base, timeout=120) as c:
            while not stop_at["heavy"]:
                name, path, content = next(order)
                t0 = time.perf_counter()
                try:
                    r = c.post(path, content=content, headers=headers)
                    good = r.status_code == 200 and b'"error"' not in r.content
                    why = f"{name}: {r.status_code} {r.text[:200]}"
                except Exception as exc:
                    good, why = False, f"{name}: {exc!r}"
                with lock:
                    (lat[name].append(time.perf_counter() - t0) if good else errors.append(why))

    warm = [threading.Thread(target=light, args=(i,), daemon=True) for i in range(2)]
    for t in warm:
        t.start()
    time.sleep(args.warmup)
    stop_at["warm"] = True
    for t in warm:
        t.join(70)
    time.sleep(1.0)
    rss_warm = rss_mb(pid)

    # The probe runs in its own process: in this one it would wait for the GIL behind the
    # clients' threads, and its numbers would be the client's, not the server's. It probes
    # until its stdin closes, after the last heavy response.
    prober = subprocess.Popen(
        [sys.executable, "-m", "scripts.load_test", "--probe", base],
        cwd=ROOT,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
    )
    try:
        threads = [threading.Thread(target=worker, args=(i,), daemon=True) for i in range(args.concurrency)]
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        peak = rss_warm
        while time.perf_counter() - t0 < args.seconds:
            time.sleep(0.25)
            peak = max(peak, rss_mb(pid))
        stop_at["heavy"] = True
        for t in threads:
            t.join(130)
        out, _ = prober.communicate(timeout=60)
    finally:
        prober.kill()  # a no-op once it has exited
    health: list[float] = json.loads(out)
    # After the last heavy response: the RSS every half second for 10 s.
    after = []
    t1 = time.perf_counter()
    while (dt := time.perf_counter() - t1) <= 10.0:
        after.append((round(dt, 1), round(rss_mb(pid), 1)))
        time.sleep(0.5)
    ms = lambda a, q: round(1000 * float(np.percentile(a, q)), 1) if a else None  # noqa: E731
    rss_10s = after[-1][1]
    return {
        "concurrency": args.concurrency,
        "seconds": args.seconds,
        "requests": {k: {"n": len(v), "p50_ms": ms(v, 50), "max_ms": ms(v, 100)} for k, v in lat.items()},
        "errors": len(errors),
        "first_errors": errors[:5],
        "health": {"n": len(health), "p50_ms": ms(health, 50), "p99_ms": ms(health, 99), "max_ms": ms(health, 100)},
        "rss_mb": {"warm": round(rss_warm, 1), "peak": round(peak, 1), "after_10s": rss_10s},
        "rss_after_mb": after,
        "rss_after_10s_vs_warm_pct": round(100 * (rss_10s - rss_warm) / rss_warm, 1),
        "cpus": os.cpu_count(),
        "loadavg_1m": round(os.getloadavg()[0], 2),
    }


def probe(base: str) -> list[float]:
    """GET /health every 10 ms until stdin closes: the latencies (s) of the 200s (a failed
    probe is left out, as a non-200 is)."""
    health: list[float] = []
    done = threading.Event()

    def wait_for_eof() -> None:
        sys.stdin.read()
        done.set()

    threading.Thread(target=wait_for_eof, daemon=True).start()
    with httpx.Client(base_url=base, timeout=30) as c:
        while not done.is_set():
            t0 = time.perf_counter()
            try:
                good = c.get("/health").status_code == 200
            except httpx.HTTPError:
                good = False
            dt = time.perf_counter() - t0
            if good:
                health.append(dt)
            time.sleep(max(0.0, 0.01 - dt))
    return health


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
    ap.add_argument("--heavy", action="store_true", help="the heaviest accepted requests, /health and RSS (above)")
    ap.add_argument("--probe", metavar="URL", help=argparse.SUPPRESS)  # --heavy's /health prober process
    args = ap.parse_args(argv)
    if args.probe:
        sys.stdout.write(json.dumps(probe(args.probe)))
        return 0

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
        if args.heavy:
            heavy = heavy_phase(base, proc.pid, args)
            heavy["ready_s"] = round(ready_s, 2)
            sys.stdout.write(json.dumps(heavy, indent=2) + "\n")
            if args.out:
                args.out.write_text(json.dumps(heavy, indent=2) + "\n")
            good = heavy["errors"] == 0 and (heavy["health"]["p99_ms"] or 0) <= 50
            return 0 if good and heavy["rss_after_10s_vs_warm_pct"] <= 20 else 1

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
                    except Exception as exc:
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
