"""Forward-pass time of generator files side by side: batch 1 and 32, the service's session
settings (one intra-op and one inter-op thread), real canvases of the Bandai training split,
every model interleaved round by round (scripts.quantize_generator's timing).

    python -m scripts.bench_forward service/models/dmin-generator.onnx runs/models-gen-4.0/dmin-generator.onnx

Run it on an idle machine; the first file is the reference of the ratios.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dmin.evaluation.models import layout_of

from scripts.quantize_generator import ROOT, bench, canvases, session


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+", type=Path)
    ap.add_argument("--cache", default=str(ROOT / "data" / "bandai.npz"))
    ap.add_argument("--windows", type=int, default=200)
    ap.add_argument("--batches", default="1,32")
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--runs", type=int, default=20)
    a = ap.parse_args(argv)
    names = [f"{k}: {p}" for k, p in enumerate(a.models)]
    sessions = {n: session(p) for n, p in zip(names, a.models, strict=True)}
    canvas, mask = canvases(a.cache, layout_of(sessions[names[0]]), a.windows)
    batches = [int(b) for b in a.batches.split(",")]
    t = bench(sessions, canvas, mask, batches, a.rounds, a.runs)
    print(f"forward ms, median of {a.rounds} rounds x {a.runs} runs, interleaved, 1 intra-op thread")
    print("| model | " + " | ".join(f"b{b} ms | b{b} / first" for b in batches) + " |")
    print("| --- |" + " ---: | ---: |" * len(batches))
    for n in names:
        print(f"| {n} | " + " | ".join(f"{t[b][n]:.2f} | {t[b][n] / t[b][names[0]]:.2f}" for b in batches) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
