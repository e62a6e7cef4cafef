"""Evaluation of the adaptive inpainting network (AIN), which predicts the gap length.

For each class g (frames) and every stride-40 position of a test clip where 10 + g + 10 frames
fit, one window: 10 frames before the gap, g hidden frames, 10 after, canonicalised at the last
frame before. The AIN sees only the 20 context frames (a (20, D) motion image) and picks a
class; a heuristic that needs no network is scored beside it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
from dmin.evaluation.benchmark import (
    CONTEXT,
    STRIDE,
    TEST,
    CacheLike,
    Roles,
    gather_windows,
    spread,
    window_index,
)
from dmin.motion.kinematics import fk

Array = np.ndarray
# A gap-length predictor: context frames lrot (B, 2C, J, 4), lpos (B, 2C, J, 3) (C before the
# gap, C after, canonicalised at frame C - 1) -> predicted class indices (B,).
Predictor = Callable[[Array, Array], Array]

@dataclass
class AinSet:
    """Context frames of every AIN test window: lrot (N, 2C, J, 4), lpos (N, 2C, J, 3), label
    (N,) the index of the true class."""

    lrot: Array
    lpos: Array
    label: Array


def extract_ain_windows(
    cache: CacheLike,
    classes: list[int],
    roles: Roles,
    which: int = TEST,
    stride: int = STRIDE,
    context: int = CONTEXT,
    max_per_class: int | None = None,
    select: Array | None = None,
) -> AinSet:
    """Windows of context + g + context frames for each class g, reduced to their contexts
    (of the clips of split ``which``, or of those ``select`` (C,) bool picks)."""
    rs, ps, labels = [], [], []
    for k, g in enumerate(classes):
        length = 2 * context + g
        clips, starts = window_index(
            np.asarray(cache.clip_len), np.asarray(cache.split), which, length, stride, select
        )
        keep = spread(len(clips), max_per_class)
        if len(keep) == 0:
            continue
        w = gather_windows(cache, clips[keep], starts[keep], length, roles, frame=context - 1)
        ctx = np.r_[0:context, context + g : length]
        rs.append(w.lrot[:, ctx])
        ps.append(w.lpos[:, ctx])
        labels.append(np.full(len(keep), k, dtype=np.int64))
    if not rs:
        raise ValueError("no clip is long enough for any AIN class")
    return AinSet(np.concatenate(rs), np.concatenate(ps), np.concatenate(labels))


def snap(frames: Array, classes: list[int]) -> Array:
    """Frame counts (B,) -> index of the nearest class (B,)."""
    c = np.asarray(classes, dtype=np.float64)
    return np.argmin(np.abs(np.asarray(frames, dtype=np.float64)[:, None] - c[None, :]), axis=1)


def heuristic_frames(lrot: Array, lpos: Array, parents: Array, context: int = CONTEXT) -> Array:
    """Gap length guessed from distance over speed: (B,) frames.

    The mean over joints of the world-position distance between the last frame before the gap
    and the first after it, divided by the mean per-frame joint speed inside both contexts, is
    the number of frame steps between those two frames; the gap is one less.
    """
    _, g = fk(lrot, lpos, parents)
    dist = np.mean(np.linalg.norm(g[:, context] - g[:, context - 1], axis=-1), axis=-1)
    steps = np.concatenate([np.diff(g[:, :context], axis=1), np.diff(g[:, context:], axis=1)], axis=1)
    speed = np.mean(np.linalg.norm(steps, axis=-1), axis=(1, 2))
    return dist / np.maximum(speed, 1e-6) - 1.0


def heuristic_predictor(parents: Array, classes: list[int], context: int = CONTEXT) -> Predictor:
    def predict(lrot: Array, lpos: Array) -> Array:
        return snap(heuristic_frames(lrot, lpos, parents, context), classes)

    return predict


def onnx_predictor(
    session: object, layout: object, batch_size: int = 256, context: int = CONTEXT
) -> Predictor:
    """The AIN (an onnxruntime session) as a predictor. Its input is the motion image of the
    context frames, (B, 2C, D), built per window by ``motion.image.make_window`` and
    ``context_image`` exactly as the service builds it."""
    from dmin.motion.image import Layout, context_image, make_window

    lay = cast(Layout, layout)

    def predict(lrot: Array, lpos: Array) -> Array:
        c = context
        # The gap length only places the block on the canvas; the context rows do not depend
        # on it (the AIN is not told the gap), so any n that fits will do.
        img = np.stack(
            [
                context_image(
                    make_window(lrot[b, :c], lpos[b, :c], lrot[b, c:], lpos[b, c:], 1, lay), lay
                )
                for b in range(len(lrot))
            ]
        ).astype(np.float32)
        out = []
        for i in range(0, len(img), batch_size):
            (p,) = session.run(["probabilities"], {"context": img[i : i + batch_size]})  # type: ignore[attr-defined]
            out.append(np.argmax(p, axis=-1))
        return np.concatenate(out)

    return predict


def _batches(n: int, size: int) -> Iterator[slice]:
    for i in range(0, n, size):
        yield slice(i, min(i + size, n))


def score(pred: Array, label: Array, classes: list[int]) -> dict[str, object]:
    """Accuracy, MAE in frames (|predicted class frames - true frames|) and the confusion matrix
    (rows: true class, columns: predicted class)."""
    c = np.asarray(classes)
    k = len(classes)
    conf = np.zeros((k, k), dtype=np.int64)
    np.add.at(conf, (label, pred), 1)
    return {
        "accuracy": float(np.mean(pred == label)),
        "mae_frames": float(np.mean(np.abs(c[pred] - c[label]))),
        "confusion": conf.tolist(),
        "n": int(len(label)),
    }


def evaluate_ain(
    data: AinSet, predictors: dict[str, Predictor], classes: list[int], batch_size: int = 512
) -> dict[str, dict[str, object]]:
    """Score each predictor on the AIN windows: {name: score}."""
    out = {}
    for name, predict in predictors.items():
        pred = np.concatenate(
            [predict(data.lrot[sl], data.lpos[sl]) for sl in _batches(len(data.label), batch_size)]
        )
        out[name] = score(pred, data.label, classes)
    return out


def ain_markdown(results: dict[str, dict[str, object]], classes: list[int]) -> str:
    """Accuracy / MAE table and one confusion matrix per predictor."""
    lines = ["| predictor | windows | accuracy | MAE (frames) |", "| --- | ---: | ---: | ---: |"]
    for name, r in results.items():
        lines.append(f"| {name} | {r['n']} | {r['accuracy']:.3f} | {r['mae_frames']:.2f} |")
    lines.append("")
    for name, r in results.items():
        lines.append(f"Confusion matrix, {name} (rows: true gap, columns: predicted gap)")
        lines.append("")
        lines.append("| true \\ pred | " + " | ".join(str(c) for c in classes) + " |")
        lines.append("| --- |" + " ---: |" * len(classes))
        for c, row in zip(classes, cast(Any, r["confusion"]), strict=True):
            lines.append(f"| {c} | " + " | ".join(str(v) for v in row) + " |")
        lines.append("")
    return "\n".join(lines)
