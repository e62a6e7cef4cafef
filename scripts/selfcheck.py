"""An experiment, not a service feature: would a self-check inside the client's clips tell when to
trust the network?

For each window of a cache, the gap a request would ask for is filled three ways: the generator,
its own base (the Hermite curve of ``GeneratorConfig.tangent_frames``, :func:`motion.interp.hermite`)
and the interpolation. The same is done on two stretches the clips themselves hold, where the
truth is known: a gap of ``--check`` frames (default: the gap's length) ending at the request's
before-context, and one starting at its after-context. Each window then takes the method that
did best on its two checks (``pick3``; ``net|interp`` between the generator and the
interpolation only). Printed per group and gap, as ratios to the interpolation's error on the
gap (world positions of the group's joints, cm, mean over frames and windows): the generator,
the base, the choices, and the oracle that knows the gap's truth.

    python -m scripts.selfcheck --cache data/multi.npz --model service/models/dmin-generator.onnx --split validation
    python -m scripts.selfcheck --cache data/multi-heldout.npz --model MODEL --split test --check 10

A window needs 2 C + check frames of clip before its gap's before-context and after its
after-context (C: the model's context), so only long clips take part.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np
import onnxruntime as ort
from dmin.evaluation import benchmark as bm
from dmin.evaluation.models import layout_of, run_windows
from dmin.motion import quat
from dmin.motion.dataset import load_cache
from dmin.motion.image import make_window
from dmin.motion.interp import fill, hermite
from dmin.motion.kinematics import fk

Array = np.ndarray
Pose = tuple[Array, Array]


def fills(sess: Any, layout: Any, k: float, lrot: Array, lpos: Array, s: int, e: int) -> tuple[Pose, Pose, Pose]:
    """The generator's, the base's and the interpolation's fill of the gap [s, e) of windows
    lrot (B, F, J, 4), lpos (B, F, J, 3): each (B, n, J, 4), (B, n, J, 3)."""
    c, n = layout.context, e - s
    wins = [make_window(lrot[b, s - c : s], lpos[b, s - c : s], lrot[b, e : e + c], lpos[b, e : e + c], n, layout) for b in range(len(lrot))]
    r, p, _ = run_windows(sess, wins, layout, lrot[:, s - 1], 64)
    br, bp = [], []
    for b in range(len(lrot)):
        edges = (lrot[b, [s - 2, s - 1, e, e + 1]], lpos[b, [s - 2, s - 1, e, e + 1]])
        x, y = hermite(edges, n, k)
        br.append(quat.align(x, lrot[b, s - 1]))
        bp.append(y)
    ir, ip = fill((lrot[:, s - 1 : s], lpos[:, s - 1 : s]), (lrot[:, e : e + 1], lpos[:, e : e + 1]), n)
    return (r, p), (np.stack(br), np.stack(bp)), (ir, ip)


def error(pred: Pose, truth: Pose, parents: Array, joints: list[int]) -> Array:
    """Mean world-position error (B,) over frames of the ``joints``."""
    _, g = fk(pred[0], pred[1], parents)
    _, t = fk(truth[0], truth[1], parents)
    return np.sqrt(((g[..., joints, :] - t[..., joints, :]) ** 2).sum(-1)).mean(axis=(-1, -2))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", required=True)
    ap.add_argument("--model", required=True, help="generator ONNX")
    ap.add_argument("--split", default="validation", choices=("validation", "test"))
    ap.add_argument("--check", type=int, default=0, help="the checks' gap in frames (0: the gap's own length)")
    ap.add_argument("--gaps", default="15,30,45")
    ap.add_argument("--max-windows", type=int, default=300, help="per group and gap")
    args = ap.parse_args()

    cache = load_cache(args.cache)
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(args.model, so, providers=["CPUExecutionProvider"])
    layout = layout_of(sess)
    meta = dict(sess.get_modelmeta().custom_metadata_map)
    k = float(json.loads(meta["dmin.config"])["model"].get("tangent_frames", 0.0))
    c, parents = layout.context, np.asarray(layout.parents)
    roles = bm.find_roles(cache.names)
    which = bm.TEST if args.split == "test" else bm.VALIDATION
    main_group, groups = bm.eval_groups(cache, which)
    for grp in [main_group, *groups]:
        for n in (int(g) for g in args.gaps.split(",")):
            m = args.check or n
            length = 4 * c + 2 * m + n
            clips, starts = bm.window_index(np.asarray(cache.clip_len), np.asarray(cache.split), which, length, bm.STRIDE, grp.select)
            if len(clips) == 0:
                continue
            keep = bm.spread(len(clips), args.max_windows)
            w = bm.gather_windows(cache, clips[keep], starts[keep], length, roles, frame=2 * c + m - 1)
            lr, lp, joints = w.lrot, w.lpos, grp.joints
            s0 = 2 * c + m  # the gap; the checks: one ending at its before-context, one after its after-context
            spans = [(s0, s0 + n), (c, c + m), (s0 + n + c, s0 + n + c + m)]
            errs = []  # per span: (generator, base, interpolation) errors (B,)
            for s, e in spans:
                truth = (lr[:, s:e], lp[:, s:e])
                errs.append(np.stack([error(f, truth, parents, joints) for f in fills(sess, layout, k, lr, lp, s, e)]))
            gap, check = errs[0], errs[1] + errs[2]
            ref = gap[2].mean()
            cols = np.arange(gap.shape[1])
            pick3 = gap[np.argmin(check, axis=0), cols].mean() / ref
            two = np.array([0, 2])
            pick2 = gap[two[np.argmin(check[two], axis=0)], cols].mean() / ref
            print(
                f"{grp.name:34s} gap {n:2d} check {m:2d} windows {gap.shape[1]:3d} | generator {gap[0].mean() / ref:.3f} "
                f"base {gap[1].mean() / ref:.3f} | pick3 {pick3:.3f} net|interp {pick2:.3f} | oracle3 {gap.min(axis=0).mean() / ref:.3f}",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
