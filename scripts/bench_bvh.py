"""Benchmark the BVH reader: a 273-frame Bandai clip and a ~4 MB BVH (the same clip's frames tiled).

    python scripts/bench_bvh.py [--clip PATH] [--runs 50] [--mb 4]

Times ``motion.bvh.read_bvh`` on the text already in memory (``time.perf_counter``, median and
best of ``--runs`` runs after one warm-up, plus the median process CPU time, which is what a run
costs when other jobs share the cores), and ``write_bvh`` on the same clip. The
default clip is ``dataset-2_walk_normal_001.bvh`` (273 frames) from the Bandai data folder when
it exists, else the committed fixture ``dataset-2_walk_normal_010.bvh`` (240 frames).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

from dmin.motion.bvh import parse_bvh, write_bvh

ROOT = Path(__file__).resolve().parents[1]
DATA = Path("/work/data/Bandai-Namco-Research-Motiondataset-2/data/dataset-2_walk_normal_001.bvh")
FIXTURE = ROOT / "tests" / "fixtures" / "bandai" / "dataset-2_walk_normal_010.bvh"


def tiled(text: str, target_bytes: int) -> str:
    """The clip with its frame lines repeated (cyclically, whole lines) until the file is about
    ``target_bytes`` long."""
    i = text.index("Frame Time")
    i = text.index("\n", i) + 1
    header, block = text[:i], text[i:]
    lines = block.splitlines(keepends=True)
    out: list[str] = []
    size = len(header)
    while size < target_bytes:
        line = lines[len(out) % len(lines)]
        out.append(line)
        size += len(line)
    start = header.index("Frames:")
    header = header[:start] + f"Frames:\t{len(out)}" + header[header.index("\n", start) :]
    return header + "".join(out)


def bench(fn, runs: int) -> tuple[float, float, float]:
    """(median wall ms, best wall ms, median CPU ms). The CPU time of this process
    (``time.process_time``) shows what a run costs when other jobs share the cores."""
    fn()  # warm-up: imports, caches
    wall, cpu = [], []
    for _ in range(runs):
        c0 = time.process_time()
        t0 = time.perf_counter()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall) * 1e3, min(wall) * 1e3, statistics.median(cpu) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clip", type=Path, default=DATA if DATA.exists() else FIXTURE)
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--mb", type=float, default=4.0, help="size of the large BVH in MB (10^6 bytes)")
    args = ap.parse_args()

    text = args.clip.read_text()
    m = parse_bvh(text)
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}, {os.cpu_count()} CPUs")
    med, best, cpu = bench(lambda: parse_bvh(text), args.runs)
    print(f"read  {args.clip.name}: {m.num_frames} frames, {len(text) / 1e6:.2f} MB: "
          f"median {med:.2f} ms, best {best:.2f} ms, median CPU {cpu:.2f} ms")

    big = tiled(text, int(args.mb * 1e6))
    mb = parse_bvh(big)
    med, best, cpu = bench(lambda: parse_bvh(big), max(5, args.runs // 5))
    print(f"read  tiled: {mb.num_frames} frames, {len(big) / 1e6:.2f} MB: "
          f"median {med:.2f} ms, best {best:.2f} ms, median CPU {cpu:.2f} ms")

    med, best, cpu = bench(lambda: write_bvh(m), max(5, args.runs // 5))
    print(f"write {args.clip.name}: median {med:.2f} ms, best {best:.2f} ms, median CPU {cpu:.2f} ms")
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
