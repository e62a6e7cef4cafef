"""The self-check: does the generator beat the interpolation on this pair of clips?

A request usually sends more of each clip than the model reads. Where a clip is long enough, it
holds a stretch of the request's gap length whose truth is known: in the before clip one ending
where its context begins (so that the request's before-context is the stretch's
after-context), in the after clip one starting right after its context. The pipeline makes
them exactly as it makes the request's own transition (the rig step, the generator, the
still-pair blend, the IK, the way back onto the client's rig and rate) and interpolates them
too. The request keeps the generator's transition unless the interpolation erred less on the
stretches (one or two) together: on a kind of motion the network never learnt, the clips
themselves say so (docs/benchmarks.md, "Held-out contents and data set").

For a still pair (one whose legs the still-pair blend gave a share of the base,
service.inplace), the generator's base between the keys is a third candidate: on standing idle
it is what the network's answer was blended towards, and the interpolation is further from the
capture than either.

The error is the mean distance of the mapped joints' world positions to the truth on the
client's skeleton (its units), over the stretch's frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from dmin.motion.clip import Motion
from dmin.motion.fk_levels import joint_positions
from dmin.service.intake import Clip
from dmin.service.prepare import Fitted, Sized

Array = np.ndarray


@dataclass(frozen=True)
class Stretch:
    """One known gap inside the clips: its own clips (each ``context`` frames) and its truth."""

    before: Clip
    after: Clip
    truth: Motion


@dataclass(eq=False)
class Check:
    """A stretch on its way through the pipeline: ``sized`` its transition."""

    stretch: Stretch
    sized: Sized


@dataclass(frozen=True)
class Verdict:
    """The self-check's choice and each candidate's mean error over the stretches (the
    client's units)."""

    method: str  # "dmin", "slerp" or "base"
    dmin_error: float
    slerp_error: float
    base_error: float | None  # None: not a candidate (a pair that moves)
    stretches: int


def needed(context: int, n: int) -> int:
    """Frames a clip must hold for its stretch of ``n`` frames with contexts of ``context``."""
    return 2 * context + n


def stretches(before: Clip, after: Clip, context: int, n: int) -> list[Stretch]:
    """The stretches of ``n`` frames (clip frames, contexts of ``context`` frames) that the clips
    hold: the one ending at the before clip's context where ``before`` has :func:`needed`
    frames (its last, as :meth:`Intake.extend` reads them), the one starting after the after
    clip's context where ``after`` has them (its first); none, one or both."""
    k = needed(context, n)
    b, a = before.motion, after.motion
    out = []
    if b.num_frames >= k:
        e = b.num_frames
        out.append(Stretch(_clip(b.slice(e - k, e - context - n)), _clip(b.slice(e - context, e)), b.slice(e - context - n, e - context)))
    if a.num_frames >= k:
        out.append(Stretch(_clip(a.slice(0, context)), _clip(a.slice(context + n, k)), a.slice(context, context + n)))
    return out


def _clip(m: Motion) -> Clip:
    return Clip(m, m.num_frames)


def body_joints(f: Fitted) -> Array:
    """The clip joints the model maps (the rest are carried and interpolated by both methods)."""
    clip_of = np.asarray(f.rig.plan.rig.clip_of if f.rig is not None else f.match.order)
    return np.unique(clip_of[clip_of >= 0])


def errors(candidates: list[tuple[Array, Array]], truth: Motion, joints: Array) -> Array:
    """Mean world-position distance of ``joints`` to ``truth`` of each candidate transition
    (n, J, 4), (n, J, 3), all on the truth's skeleton: (len(candidates),). One FK for all."""
    lrot = np.stack([truth.lrot, *(r for r, _ in candidates)])
    lpos = np.stack([truth.lpos, *(p for _, p in candidates)])
    g = joint_positions(lrot, lpos, truth.parents, [int(j) for j in joints])  # (1 + K, n, len(joints), 3)
    return np.linalg.norm(g[1:] - g[0], axis=-1).mean(axis=(-1, -2))


def verdict(dmin: list[float], slerp: list[float], base: list[float] | None = None) -> Verdict:
    """The candidate with the smallest mean error over the stretches; on a tie the generator,
    then its base."""
    d, s = float(np.mean(dmin)), float(np.mean(slerp))
    b = float(np.mean(base)) if base is not None else None
    errs = [("dmin", d), ("base", b if b is not None else np.inf), ("slerp", s)]
    method = min(errs, key=lambda e: e[1])[0]  # min keeps the first of equal ones
    return Verdict(method, d, s, b, len(dmin))
