"""Time the rig step of one request: what a foreign rig or frame rate adds to a transition.

The rig step is ``service.rigs.plan`` (memoised per skeleton), ``service.rigs.context`` (the
resampling of the context to the model's rate, the fit of the transfer, the context on the
model's skeleton) and ``service.rigs.back`` (the transition onto the client's skeleton and rate).
The clip is a bundled Bandai pair resampled to ``--fps`` and renamed to a Reallusion-CC-like rig
with a pelvis inserted and twist and finger bones added up to ``--joints`` joints.

    python -m scripts.bench_rig                       # 100 joints at 60 fps, 60-frame gap
    python -m scripts.bench_rig --joints 65 --fps 30
    python -m scripts.bench_rig --no-jit              # without numba (the base install)
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from dmin.motion import jit
from dmin.motion.bvh import read_bvh, write_bvh
from dmin.motion.image import Layout
from dmin.motion.resample import frame_count, resample
from dmin.motion.variants import BANDAI, CONVENTIONS, add_leaf, insert_joint
from dmin.service import rigs

ROOT = Path(__file__).resolve().parent.parent


def foreign(path: Path, fps: float, joints: int) -> object:
    m = read_bvh(path)
    at = np.arange(0.0, m.num_frames - 1 + 1e-9, m.fps / fps)
    r, p = resample(m.lrot, m.lpos, at)
    m = replace(m, lrot=r, lpos=p, frame_time=1.0 / fps)
    m = insert_joint(m, "Hips", "Pelvis", ["UpperLeg_L", "UpperLeg_R"])
    rng = np.random.default_rng(0)
    parents = ["Hand_L", "Hand_R", "UpperLeg_L", "UpperLeg_R", "UpperArm_L", "UpperArm_R", "Head"]
    k = 0
    while m.num_joints < joints:
        m = add_leaf(m, parents[k % len(parents)], f"Extra{k:03d}", (2.0, 0.5, 0.0), rng)
        k += 1
    cc = dict(zip(BANDAI, CONVENTIONS["cc"], strict=True))
    return replace(m, names=[cc.get(n, "CC_Base_" + n) for n in m.names])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--joints", type=int, default=100)
    ap.add_argument("--fps", type=float, default=60.0)
    ap.add_argument("--frames", type=int, default=60, help="the gap in the clip's frames")
    ap.add_argument("--runs", type=int, default=300)
    ap.add_argument("--no-jit", action="store_true", help="the plain numpy functions (the base install, without numba)")
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--write", type=Path, default=None, help="also write the before/after clips as BVH into this folder")
    args = ap.parse_args()
    compiled = False if args.no_jit else jit.enable()

    b = foreign(ROOT / "service" / "examples" / "walk.bvh", args.fps, args.joints)
    a = foreign(ROOT / "service" / "examples" / "wave.bvh", args.fps, args.joints)
    if args.write is not None:
        args.write.mkdir(parents=True, exist_ok=True)
        (args.write / "before.bvh").write_text(write_bvh(b))  # type: ignore[arg-type]
        (args.write / "after.bvh").write_text(write_bvh(a))  # type: ignore[arg-type]
    ref = read_bvh(ROOT / "service" / "examples" / "walk.bvh")
    layout = Layout.from_skeleton(ref.names, ref.parents, ref.offsets)
    c = layout.context
    # the frames a request keeps: the context's span at the clip's rate
    k = int(np.ceil((c - 1) * args.fps / 30.0 - 1e-3)) + 1
    b, a = b.slice(b.num_frames - k, b.num_frames), a.slice(0, k)  # type: ignore[attr-defined]
    n_model = frame_count(args.frames, args.fps, 30.0)
    stages: dict[str, list[float]] = {"plan": [], "context": [], "back": []}
    rng = np.random.default_rng(1)
    for _ in range(args.runs):
        t0 = time.perf_counter()
        p = rigs.plan(b, layout, None, None, None)
        t1 = time.perf_counter()
        ctx = rigs.context(p, b, a, c, 30.0)
        t2 = time.perf_counter()
        lrot = ctx.lrot[rng.integers(0, 2 * c, n_model)]
        lpos = ctx.lpos[rng.integers(0, 2 * c, n_model)]
        rigs.back(p, ctx, lrot, lpos, args.frames)
        t3 = time.perf_counter()
        stages["plan"].append(t1 - t0)
        stages["context"].append(t2 - t1)
        stages["back"].append(t3 - t2)
    total = np.sum([stages[s] for s in stages], axis=0)
    out = {
        "joints": b.num_joints, "fps": args.fps, "gap_frames": args.frames, "kind": p.kind, "jit": compiled, "runs": args.runs,
        "p50_ms": {s: round(1000 * float(np.median(v)), 3) for s, v in stages.items()},
        "total_p50_ms": round(1000 * float(np.median(total)), 3),
        "total_p95_ms": round(1000 * float(np.percentile(total, 95)), 3),
        "total_min_ms": round(1000 * float(np.min(total)), 3),
    }  # fmt: skip
    print(json.dumps(out))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
