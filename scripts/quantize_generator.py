"""int8 variants of the generator (onnxruntime.quantization), and their speed against fp32.

    python -m scripts.quantize_generator --out /tmp/dmin-int8            # every variant
    python -m scripts.quantize_generator --out /tmp/dmin-int8 --variants static,dynamic
    python -m scripts.quantize_generator --out /tmp/dmin-int8 --bench    # + the timing below
    python -m scripts.quantize_generator --model A.onnx --variants "" --no-quantize --bench --compare B.onnx
                                                                         # two fp32 generators side by side

Variants (each written as ``<out>/dmin-generator-<variant>.onnx``, with the fp32 model's
``metadata_props`` copied over and ``dmin.quantization`` added, so that the service's
``Engine`` loads it as it is):

- ``static``: ``quantize_static``, QDQ, every Conv, per-channel int8 weights, uint8 activations
  calibrated (MinMax) on real canvases: ``--calib`` windows of the cache's training split, cut
  and canonicalised as ``dmin evaluate`` does (``evaluation.benchmark.extract_windows``), each
  given a gap drawn from 5..45 frames and turned into the canvas by ``motion.image.make_window``,
  the function the service uses;
- ``static-inner``: the same without the first convolutions (the two that read the raw 118-wide
  canvas + mask) and the last one (``/out/Conv``, which writes the motion image);
- ``dynamic``: ``quantize_dynamic`` of the Conv ops (ConvInteger, uint8 weights: the CPU
  kernel has no int8 weights for it), activations quantised per call;
- ``weights``: weights only: each Conv weight stored as per-channel int8 with a
  DequantizeLinear in front; the arithmetic stays fp32 (a 4x smaller file, the same kernels).

``--bench``: the forward pass at batch 1 and 32 on real canvases, one intra-op and one inter-op
thread, spinning off (the service's session settings), fp32 and every variant in the same
process, interleaved: each round runs ``--runs`` forward passes of each model in turn, and the
median over ``--rounds`` rounds of each model's per-call median is reported, with its ratio to
fp32, so that a shared, loaded machine slows every model alike. The quality of a variant is
measured with ``dmin evaluate --model <variant>.onnx --ik`` (docs/model-card.md).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from dmin.evaluation.benchmark import TRAIN, extract_windows, find_roles
from dmin.evaluation.models import check_skeleton, layout_of
from dmin.motion.image import Layout, make_window
from dmin.service.engine import session as _service_session

ROOT = Path(__file__).resolve().parent.parent
GENERATOR = ROOT / "service" / "models" / "dmin-generator.onnx"
VARIANTS = ("static", "static-inner", "dynamic", "weights")
GAPS = (5, 45)  # calibration gaps drawn from this range (inclusive): the benchmark's 5..45


# --------------------------------------------------------------------------------------------
# Calibration canvases


def canvases(cache_path: str, layout: Layout, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` canvases (n, T, D) and masks (n, T, 3) from the training windows of a cache."""
    from dmin.motion.dataset import load_cache

    cache = load_cache(cache_path)
    check_skeleton(layout, cache.names, cache.parents)
    wins = extract_windows(cache, TRAIN, find_roles(cache.names), max_windows=n)
    rng = np.random.default_rng(seed)
    c = layout.context
    hi = min(GAPS[1], wins.lrot.shape[1] - 2 * c, layout.max_gap)
    canv, mask = [], []
    for b in range(len(wins)):
        g = int(rng.integers(GAPS[0], hi + 1))
        w = make_window(
            wins.lrot[b, :c],
            wins.lpos[b, :c],
            wins.lrot[b, c + g : 2 * c + g],
            wins.lpos[b, c + g : 2 * c + g],
            g,
            layout,
        )
        canv.append(w.canvas)
        mask.append(w.mask)
    return np.stack(canv).astype(np.float32), np.stack(mask).astype(np.float32)


class Reader:
    """A ``CalibrationDataReader`` over canvases, ``batch`` at a time."""

    def __init__(self, canvas: np.ndarray, mask: np.ndarray, batch: int = 16) -> None:
        self.canvas, self.mask, self.batch = canvas, mask, batch
        self.rewind()

    def rewind(self) -> None:
        self._it: Iterator[dict[str, np.ndarray]] = (
            {"motion": self.canvas[i : i + self.batch], "mask": self.mask[i : i + self.batch]}
            for i in range(0, len(self.canvas), self.batch)
        )

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._it, None)


# --------------------------------------------------------------------------------------------
# Quantisation


def _convs(model: onnx.ModelProto) -> list[onnx.NodeProto]:
    return [n for n in model.graph.node if n.op_type == "Conv"]


def _edge_convs(model: onnx.ModelProto) -> list[str]:
    """The convolutions that read the raw canvas + mask (their weights take as many channels
    as the graph's two inputs together: the encoder's and the AdaIN embedding's first) and the
    last one (the output)."""
    inputs = {i.name: i.type.tensor_type.shape.dim[-1].dim_value for i in model.graph.input}
    inits = {i.name: i for i in model.graph.initializer}
    convs = _convs(model)
    width = inputs["motion"] + inputs["mask"]
    first = [n.name for n in convs if n.input[1] in inits and inits[n.input[1]].dims[1] == width]
    return first + [convs[-1].name]


def _copy_metadata(src: onnx.ModelProto, path: Path, note: str) -> None:
    m = onnx.load(str(path))
    del m.metadata_props[:]
    for p in src.metadata_props:
        m.metadata_props.add(key=p.key, value=p.value)
    m.metadata_props.add(key="dmin.quantization", value=note)
    onnx.save(m, str(path))


def _weights_only(model: onnx.ModelProto) -> onnx.ModelProto:
    """Each Conv weight -> int8 (symmetric, per output channel) + DequantizeLinear (axis 0)."""
    from onnx import helper, numpy_helper

    m = onnx.ModelProto()
    m.CopyFrom(model)
    inits = {i.name: i for i in m.graph.initializer}
    nodes: list[onnx.NodeProto] = []
    for n in m.graph.node:
        if n.op_type == "Conv" and n.input[1] in inits:
            name = n.input[1]
            w = numpy_helper.to_array(inits[name]).astype(np.float32)
            scale = np.abs(w).reshape(len(w), -1).max(axis=1) / 127.0
            scale = np.where(scale > 0, scale, 1.0).astype(np.float32)
            q = np.clip(np.round(w / scale.reshape(-1, *([1] * (w.ndim - 1)))), -127, 127).astype(np.int8)
            m.graph.initializer.remove(inits.pop(name))
            m.graph.initializer.extend(
                [
                    numpy_helper.from_array(q, name + "_q"),
                    numpy_helper.from_array(scale, name + "_scale"),
                    numpy_helper.from_array(np.zeros(len(w), np.int8), name + "_zp"),
                ]
            )
            nodes.append(
                helper.make_node(
                    "DequantizeLinear", [name + "_q", name + "_scale", name + "_zp"], [name], axis=0
                )
            )
        nodes.append(n)
    del m.graph.node[:]
    m.graph.node.extend(nodes)
    return m


def quantize(
    src: Path, out_dir: Path, variants: Iterable[str], canvas: np.ndarray, mask: np.ndarray
) -> dict[str, Path]:
    """Write the variants; -> {variant: path}. ``canvas``/``mask``: the calibration inputs."""
    from onnxruntime.quantization import (
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_dynamic,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    out_dir.mkdir(parents=True, exist_ok=True)
    model = onnx.load(str(src))
    pre = out_dir / "dmin-generator-pre.onnx"
    # onnx shape inference and onnxruntime's basic (provider-independent) folding, so that the
    # quantiser sees every tensor's shape and type; the symbolic shape inference gives up on
    # this graph (its in-graph interpolation), and the onnx one is enough for Conv.
    quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
    pre_model = onnx.load(str(pre))
    written: dict[str, Path] = {}
    for v in variants:
        path = out_dir / f"dmin-generator-{v}.onnx"
        if v in ("static", "static-inner"):
            exclude = _edge_convs(pre_model) if v == "static-inner" else []
            quantize_static(
                str(pre),
                str(path),
                Reader(canvas, mask),
                quant_format=QuantFormat.QDQ,
                op_types_to_quantize=["Conv"],
                per_channel=True,
                activation_type=QuantType.QUInt8,
                weight_type=QuantType.QInt8,
                nodes_to_exclude=exclude,
                calibrate_method=CalibrationMethod.MinMax,
            )
            note = f"int8 static QDQ (onnxruntime {_ort_version()}): Conv, per-channel int8 weights, uint8 activations, MinMax over {len(canvas)} training canvases"
            if exclude:
                note += f"; fp32: {', '.join(exclude)}"
        elif v == "dynamic":
            quantize_dynamic(str(pre), str(path), op_types_to_quantize=["Conv"], weight_type=QuantType.QUInt8)
            note = f"int8 dynamic (onnxruntime {_ort_version()}): Conv -> ConvInteger, uint8 weights"
        elif v == "weights":
            onnx.save(_weights_only(model), str(path))
            note = "int8 weights only: per-channel symmetric int8 Conv weights + DequantizeLinear, fp32 arithmetic"
        else:
            raise ValueError(f"unknown variant {v!r}; one of {', '.join(VARIANTS)}")
        _copy_metadata(model, path, note)
        written[v] = path
    pre.unlink(missing_ok=True)
    return written


def _ort_version() -> str:
    import onnxruntime as ort

    return ort.__version__


# --------------------------------------------------------------------------------------------
# Timing


def session(path: Path) -> Any:
    """A session with the service's settings (service/engine.py): one intra-op and one
    inter-op thread."""
    return _service_session(path, 1, 1)


def bench(
    sessions: dict[str, Any],
    canvas: np.ndarray,
    mask: np.ndarray,
    batches: Iterable[int],
    rounds: int,
    runs: int,
) -> dict[int, dict[str, float]]:
    """-> {batch: {model: median ms per forward pass}}, every model interleaved round by round."""
    out: dict[int, dict[str, float]] = {}
    for b in batches:
        feed = {"motion": canvas[:b], "mask": mask[:b]}
        for s in sessions.values():  # warm-up
            for _ in range(3):
                s.run(None, feed)
        per: dict[str, list[float]] = {k: [] for k in sessions}
        for r in range(rounds):
            order = list(sessions) if r % 2 == 0 else list(sessions)[::-1]
            for k in order:
                s, times = sessions[k], []
                for _ in range(runs):
                    t0 = time.perf_counter()
                    s.run(None, feed)
                    times.append(time.perf_counter() - t0)
                per[k].append(1000 * statistics.median(times))
        out[b] = {k: statistics.median(v) for k, v in per.items()}
    return out


def agreement(sessions: dict[str, Any], canvas: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """Mean absolute difference of each model's gap rows from the first model's (fp32)."""
    res, ref = {}, None
    gap = mask[..., 0] > 0.5
    for k, s in sessions.items():
        out = np.concatenate(
            [
                s.run(None, {"motion": canvas[i : i + 32], "mask": mask[i : i + 32]})[0]
                for i in range(0, len(canvas), 32)
            ]
        )
        if ref is None:
            ref = out
        res[k] = float(np.abs(out - ref)[gap].mean())
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=str(GENERATOR), help="the fp32 generator")
    ap.add_argument(
        "--cache",
        default=str(ROOT / "data" / "bandai.npz"),
        help="dataset cache (its training split calibrates)",
    )
    ap.add_argument("--out", default="/tmp/dmin-int8", help="folder for the int8 files")
    ap.add_argument(
        "--variants", default=",".join(VARIANTS), help=f"comma-separated, of {', '.join(VARIANTS)}"
    )
    ap.add_argument("--calib", type=int, default=400, help="calibration windows")
    ap.add_argument("--bench", action="store_true", help="also time fp32 and the variants (interleaved)")
    ap.add_argument("--no-quantize", action="store_true", help="use the files already in --out (no quantisation)")
    ap.add_argument("--batches", default="1,32")
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--json", help="write sizes, agreement and timings here")
    ap.add_argument("--compare", nargs="*", default=[], help="other generator files to time and compare beside --model, as they are")
    a = ap.parse_args(argv)

    src, out_dir = Path(a.model), Path(a.out)
    variants = [v for v in a.variants.split(",") if v]
    fp32 = session(src)
    canvas, mask = canvases(a.cache, layout_of(fp32), a.calib)
    print(f"{len(canvas)} calibration canvases from the training split of {a.cache}")
    if a.no_quantize:
        written = {v: out_dir / f"dmin-generator-{v}.onnx" for v in variants}
    else:
        written = quantize(src, out_dir, variants, canvas, mask)
    paths = {"fp32": src, **written, **{str(p): Path(p) for p in a.compare}}
    sessions = {"fp32": fp32, **{k: session(p) for k, p in paths.items() if k != "fp32"}}
    report: dict[str, Any] = {"sizes": {k: p.stat().st_size for k, p in paths.items()}}
    report["mean_abs_diff_gap_rows"] = agreement(sessions, canvas, mask)
    print("| model | file size | mean abs diff from fp32 (gap rows) |\n| --- | ---: | ---: |")
    for k in paths:
        print(f"| {k} | {report['sizes'][k] / 1e6:.2f} MB | {report['mean_abs_diff_gap_rows'][k]:.4f} |")
    if a.bench:
        batches = [int(b) for b in a.batches.split(",")]
        t = bench(sessions, canvas, mask, batches, a.rounds, a.runs)
        report["ms"] = t
        print(f"\nforward ms, median of {a.rounds} rounds x {a.runs} runs, interleaved, 1 intra-op thread")
        print("| model | " + " | ".join(f"b{b} ms | b{b} / fp32" for b in batches) + " |")
        print("| --- |" + " ---: | ---: |" * len(batches))
        for k in paths:
            print(
                f"| {k} | "
                + " | ".join(f"{t[b][k]:.2f} | {t[b][k] / t[b]['fp32']:.2f}" for b in batches)
                + " |"
            )
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
