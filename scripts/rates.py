"""Clips at two frame rates: how far the answer moves when the after clip comes at another rate.

The bundled walk -> wave pair, the walk resampled to the before rate and the wave to the after
rate from the 30 fps clips (service.intake.at_rate, the resampling the service applies to an
after clip), against the same request with the wave at the walk's own rate: only the
interpolation of a resampled context differs. Prints one line per pair of rates: the largest
and the mean angle between the two transitions' local rotations, and the largest difference
of their trajectories.

    python -m scripts.rates                      # the shipped models, gap 1 s
    python -m scripts.rates --pairs 60:24,30:120
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
from dmin.motion import quat
from dmin.motion.bvh import read_bvh, write_bvh
from dmin.service.engine import Engine
from dmin.service.intake import at_rate
from dmin.service.pipeline import Pipeline
from dmin.service.schemas import BVHClip, InterpolateRequest

ROOT = Path(__file__).resolve().parent.parent


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", default="60:24,30:24,60:50,30:120,24:60", help="before:after rates")
    ap.add_argument("--models", type=Path, default=ROOT / "service" / "models")
    args = ap.parse_args()
    walk, wave = read_bvh(ROOT / "service" / "examples" / "walk.bvh"), read_bvh(ROOT / "service" / "examples" / "wave.bvh")
    gen, ain = os.fspath(args.models / "dmin-generator.onnx"), os.fspath(args.models / "dmin-ain.onnx")
    with Engine(gen, ain) as engine:
        pipe = Pipeline(engine)
        for pair in args.pairs.split(","):
            fb, fa = (float(x) for x in pair.split(":"))
            b = BVHClip(bvh=write_bvh(at_rate(walk, 1.0 / fb)))
            frames = int(round(fb))  # a 1 s gap
            ref = pipe.interpolate(InterpolateRequest(before=b, after=BVHClip(bvh=write_bvh(at_rate(wave, 1.0 / fb))), frames=frames))
            got = pipe.interpolate(InterpolateRequest(before=b, after=BVHClip(bvh=write_bvh(at_rate(wave, 1.0 / fa))), frames=frames))
            # the answer's rotations are rounded: unit length first, else a rotation is 0.1-0.2
            # degrees from itself
            r0, r1 = (quat.normalize(np.asarray(r.transition.rotations, dtype=np.float64)) for r in (ref, got))
            ang = np.degrees(2 * np.arccos(np.clip(np.abs((r0 * r1).sum(-1)), 0.0, 1.0)))
            traj = np.abs(np.asarray(ref.transition.trajectory) - np.asarray(got.transition.trajectory)).max()
            line = {"before_fps": fb, "after_fps": fa, "frames": frames, "max_deg": round(float(ang.max()), 3),
                    "mean_deg": round(float(ang.mean()), 4), "trajectory_cm": round(float(traj), 3)}  # fmt: skip
            print(json.dumps(line))  # noqa: T201 (a script's output)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
