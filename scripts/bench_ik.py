"""Time ``ik.fix.fix_legs`` on a generated-transition-sized problem (default 30 frames, 22 joints).

The "generated" transition is a real Bandai walk clip (or, without the dataset or with
--synthetic, a procedural walk on a 22-joint skeleton with Bandai-like bone lengths) with its leg
rotations perturbed, as a generator's are; the "predicted" leg positions are the clip's true ones
plus noise, and the two context frames on each side are the clip's own. So the feet that are
planted at a seam must be pulled back onto it, and the rest must follow the prediction.

    python scripts/bench_ik.py                      # Bandai walk clip, 30 frames
    python scripts/bench_ik.py --synthetic --frames 60 --batch 8
    python scripts/bench_ik.py --jit                # the compiled kernels (the jit extra), as the service runs
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from dmin.ik import LegChains, ccd, fix_legs, joint_positions
from dmin.ik.fix import PREDICTION_WEIGHT
from dmin.motion import jit, quat

DEFAULT_BVH = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "bandai", "dataset-2_walk_normal_010.bvh")

# A Y-up, 22-joint skeleton with the Bandai hierarchy and bone lengths (cm).
SYN_NAMES = [
    "joint_Root", "Hips", "Spine", "Chest", "Neck", "Head",
    "Shoulder_L", "UpperArm_L", "LowerArm_L", "Hand_L", "Shoulder_R", "UpperArm_R", "LowerArm_R", "Hand_R",
    "UpperLeg_L", "LowerLeg_L", "Foot_L", "Toes_L", "UpperLeg_R", "LowerLeg_R", "Foot_R", "Toes_R",
]  # fmt: skip
SYN_PARENTS = [-1, 0, 1, 2, 3, 4, 3, 6, 7, 8, 3, 10, 11, 12, 1, 14, 15, 16, 1, 18, 19, 20]
SYN_OFFSETS = np.array(
    [
        (0, 0, 0), (0, 92.5, 0), (0, 15.7, 0), (0, 9.0, 0), (0, 16.4, 0), (0, 6.5, 0),
        (5.0, 13.0, 0), (5.3, 0, 0), (24.3, 0, 0), (22.3, 0, 0),
        (-5.0, 13.0, 0), (-5.3, 0, 0), (-24.3, 0, 0), (-22.3, 0, 0),
        (6.5, -2.2, 0), (0, -39.1, 0), (0, -41.0, 0), (0, -7.5, 9.0),
        (-6.5, -2.2, 0), (0, -39.1, 0), (0, -41.0, 0), (0, -7.5, 9.0),
    ]
)  # fmt: skip


def synthetic_walk(frames: int) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """A procedural walk (1 s stride at 30 fps): names, parents, lrot (F, 22, 4), lpos (F, 22, 3)."""
    f = np.arange(frames)
    phase = 2 * np.pi * f / 30.0
    x = np.broadcast_to(np.array([1.0, 0.0, 0.0]), (frames, 3))
    lrot = quat.eye((frames, 22))
    lpos = np.broadcast_to(SYN_OFFSETS, (frames, 22, 3)).copy()
    lpos[:, 1, 2] = 4.0 * f  # forward 4 cm/frame
    for hip, knee, foot, shift in ((14, 15, 16, 0.0), (18, 19, 20, np.pi)):
        swing = np.sin(phase + shift)
        lrot[:, hip] = quat.from_angle_axis(-0.45 * swing, x)
        bend = 0.15 + 0.55 * np.clip(np.sin(phase + shift - 1.2), 0.0, None)  # bent in swing
        lrot[:, knee] = quat.from_angle_axis(bend, x)
        lrot[:, foot] = quat.from_angle_axis(0.45 * swing - bend, x)  # roughly level
    return SYN_NAMES, np.array(SYN_PARENTS), lrot, lpos


def load(args: argparse.Namespace) -> tuple[str, list[str], np.ndarray, np.ndarray, np.ndarray]:
    if not args.synthetic and os.path.exists(args.bvh):
        from dmin.motion.bvh import read_bvh

        m = read_bvh(args.bvh)
        return os.path.basename(args.bvh), m.names, m.parents, m.lrot, m.lpos
    names, parents, lrot, lpos = synthetic_walk(args.start + args.frames + 10)
    return "synthetic walk", names, parents, lrot, lpos


def timed(fn, repeat: int) -> tuple[float, float, float]:
    """min and median wall time, min thread CPU time (ms) per call over ``repeat`` calls."""
    for _ in range(min(20, repeat)):
        fn()
    wall, cpu = [], []
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.thread_time()
        fn()
        wall.append(time.perf_counter() - w0)
        cpu.append(time.thread_time() - c0)
    return 1e3 * min(wall), 1e3 * float(np.median(wall)), 1e3 * min(cpu)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bvh", default=DEFAULT_BVH)
    p.add_argument("--synthetic", action="store_true", help="use the procedural 22-joint walk")
    p.add_argument("--frames", type=int, default=30, help="transition length n")
    p.add_argument("--start", type=int, default=40, help="first transition frame in the clip")
    p.add_argument("--batch", type=int, default=1, help="transitions solved in one call")
    p.add_argument("--repeat", type=int, default=300)
    p.add_argument("--noise", type=float, default=0.5, help="cm of noise on the predicted positions")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--prediction-weight", type=float, default=None,
        help="fix_legs's weight of the predicted positions (default: ik.fix.PREDICTION_WEIGHT)",
    )  # fmt: skip
    p.add_argument("--jit", action="store_true", help="the compiled kernels (dmin.motion.jit; the jit extra)")
    args = p.parse_args()
    if args.jit and not jit.enable():
        p.error("--jit needs numba (the jit extra)")

    source, names, parents, lrot, lpos = load(args)
    legs = LegChains.from_names(names)
    s, e = args.start, args.start + args.frames
    if s < 2 or e + 2 > len(lrot):
        p.error(f"the clip has {len(lrot)} frames; need start >= 2 and start + frames + 2 <= that")
    rng = np.random.default_rng(args.seed)
    gl = joint_positions(lrot, lpos, parents, legs.joints)  # (F, 8, 3)
    b = (args.batch,) if args.batch > 1 else ()
    gen = np.broadcast_to(lrot[s:e], b + lrot[s:e].shape).copy()
    moved = [j for ch in legs.chains for j in ch[:3]]
    noise = quat.from_angle_axis(rng.uniform(0.05, 0.2, size=b + (e - s, len(moved))), rng.normal(size=b + (e - s, len(moved), 3)))
    gen[..., moved, :] = quat.mul(gen[..., moved, :], noise)
    pred = gl[s:e] + rng.normal(0.0, args.noise, size=b + gl[s:e].shape)
    before, after = gl[s - 2 : s], gl[e : e + 2]
    tlpos = lpos[s:e]

    weight = PREDICTION_WEIGHT if args.prediction_weight is None else args.prediction_weight

    def run():
        return fix_legs(gen, tlpos, parents, legs, pred, before, after, prediction_weight=weight)

    _, info = run()
    tg = info["targets"]
    targets = {j: tg[..., i, k, :] for i, ch in enumerate(legs.chains) for k, j in enumerate(ch[2:])}
    chains = [list(ch) for ch in legs.chains]

    t_fix = timed(run, args.repeat)
    t_ccd = timed(lambda: ccd(gen, tlpos, parents, chains, targets, hinges=legs.knees), args.repeat)
    t_ctx = timed(lambda: joint_positions(lrot[s - 2 : s], lpos[s - 2 : s], parents, legs.joints), args.repeat)

    print(f"source: {source}; {len(names)} joints; transition {args.frames} frames; batch {args.batch}")
    print(f"numpy {np.__version__}; {os.cpu_count()} CPUs; load average {os.getloadavg()[0]:.2f}; compiled kernels {jit.ENABLED}")
    for label, t in (("fix_legs", t_fix), ("ccd (both legs)", t_ccd), ("context leg positions", t_ctx)):
        print(f"{label:>22}: min {t[0]:.3f} ms, median {t[1]:.3f} ms, min CPU {t[2]:.3f} ms")
    print(
        f"foot/toe error: before IK mean {info['mean_error_before']:.2f} cm (max {info['max_error_before']:.2f}), "
        f"after mean {info['mean_error']:.3f} cm (max {info['max_error']:.2f}); planted {info['planted_frames']} "
        f"joint-frames, error {info['planted_error']:.3f} cm; CCD sweeps {info['iterations']}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
