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

import numpy as np
import onnxruntime as ort
from dmin.evaluation import benchmark as bm
from dmin.evaluation.baselines import hermite_method, interp
from dmin.evaluation.models import layout_of, make_generator_method, read_metadata
from dmin.motion.dataset import load_cache
from dmin.motion.kinematics import fk

Array = np.ndarray


def positions(lrot: Array, lpos: Array, parents: Array, joints: list[int]) -> Array:
    """World positions (B, n, len(joints), 3)."""
    return fk(lrot, lpos, parents)[1][..., joints, :]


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
    k = float(json.loads(read_metadata(sess)["dmin.config"])["model"].get("tangent_frames", 0.0))
    methods = (make_generator_method(sess, layout), hermite_method(k), interp)  # generator, base, interpolation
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
                truth = positions(lr[:, s:e], lp[:, s:e], parents, joints)
                fills = [f(lr, lp, slice(s, e)) for f in methods]
                # the joints' error norms (cm), mean over joints and frames
                errs.append(np.stack([np.linalg.norm(positions(r, p, parents, joints) - truth, axis=-1).mean(axis=(-1, -2)) for r, p in fills]))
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
