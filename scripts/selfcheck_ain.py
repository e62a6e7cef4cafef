"""An experiment, not a service feature: the gap length's self-check inside the client's clips.

For each AIN test window of a cache (C + g + C frames for each class g), the AIN and the
distance/speed heuristic are also scored on known gaps inside the same clips: for every class g',
a gap of g' frames ending at the window's before-context and one starting at its after-context.
The window then takes the predictor whose class guesses erred less there (summed absolute
frames; the AIN on a tie). Printed per group: accuracy / MAE (frames) of the AIN, the heuristic
and the choice. A window needs 2 C + max(classes) frames of clip on each side of its gap, so
only long clips take part (few Bandai clips are).

    python -m scripts.selfcheck_ain --cache data/multi-heldout.npz --ain MODEL --split test
"""

from __future__ import annotations

import argparse

import numpy as np
import onnxruntime as ort
from dmin.evaluation import benchmark as bm
from dmin.evaluation.ain import heuristic_predictor, onnx_predictor
from dmin.evaluation.models import ain_classes, layout_of
from dmin.motion.dataset import load_cache
from dmin.motion.image import CONTEXT

Array = np.ndarray


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", required=True)
    ap.add_argument("--ain", required=True, help="AIN ONNX")
    ap.add_argument("--split", default="validation", choices=("validation", "test"))
    ap.add_argument("--max-windows", type=int, default=80, help="per group and class")
    args = ap.parse_args()

    cache = load_cache(args.cache)
    sess = ort.InferenceSession(args.ain, providers=["CPUExecutionProvider"])
    layout = layout_of(sess)
    classes = ain_classes(sess)
    frames = np.asarray(classes)
    c, far = CONTEXT, max(classes)
    roles = bm.find_roles(cache.names)
    ain, heu = onnx_predictor(sess, layout), heuristic_predictor(np.asarray(cache.parents), classes)
    which = bm.TEST if args.split == "test" else bm.VALIDATION
    main_group, groups = bm.eval_groups(cache, which)

    def contexts(lr: Array, lp: Array, s: int, e: int) -> tuple[Array, Array]:
        idx = np.r_[s - c : s, e : e + c]
        return lr[:, idx], lp[:, idx]

    for grp in [main_group, *groups]:
        got: dict[str, list[Array]] = {"AIN": [], "heuristic": [], "choice": [], "label": []}
        for k, g in enumerate(classes):
            length = 2 * (2 * c + far) + g
            clips, starts = bm.window_index(np.asarray(cache.clip_len), np.asarray(cache.split), which, length, bm.STRIDE, grp.select)
            if len(clips) == 0:
                continue
            keep = bm.spread(len(clips), args.max_windows)
            w = bm.gather_windows(cache, clips[keep], starts[keep], length, roles, frame=2 * c + far - 1)
            s = 2 * c + far
            e = s + g
            pa, ph = ain(*contexts(w.lrot, w.lpos, s, e)), heu(*contexts(w.lrot, w.lpos, s, e))
            err_a, err_h = np.zeros(len(pa)), np.zeros(len(pa))
            for g2 in classes:
                for cs, ce in ((s - c - g2, s - c), (e + c, e + c + g2)):
                    err_a += np.abs(frames[ain(*contexts(w.lrot, w.lpos, cs, ce))] - g2)
                    err_h += np.abs(frames[heu(*contexts(w.lrot, w.lpos, cs, ce))] - g2)
            got["AIN"].append(pa)
            got["heuristic"].append(ph)
            got["choice"].append(np.where(err_a <= err_h, pa, ph))
            got["label"].append(np.full(len(pa), k))
        if not got["label"]:
            print(f"{grp.name:34s} no clip long enough")
            continue
        label = np.concatenate(got["label"])
        cols = []
        for name in ("AIN", "heuristic", "choice"):
            p = np.concatenate(got[name])
            cols.append(f"{name} {np.mean(p == label):.3f} / {np.mean(np.abs(frames[p] - frames[label])):.1f}")
        print(f"{grp.name:34s} windows {len(label):4d} | " + " | ".join(cols), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
