"""The leg fix for a generated transition (paper section 3.4): the upper body keeps the
generator's rotations; each leg is re-solved with CCD so that its foot and toes reach the
generator's predicted positions, with feet that are planted at a seam held where the context
left them.

Targets, per leg and per foot joint (foot, then toes), over the n transition frames:

* contacts (height + horizontal speed, :mod:`ik.contacts`) are computed on the context frames
  before, the predicted positions and the context frames after, as one sequence, so that the
  speeds at the seams see both sides;
* if the joint is in contact at the last frame before the gap, it stays at that frame's position
  for the leading run of transition frames in which the *predicted* joint is in contact;
  likewise, at the first frame after, for the trailing run;
* after a leading run (before a trailing one) the target is the prediction shifted by the offset
  between the plant and the run's last (first) predicted frame, an offset that eases to zero
  over ``blend`` frames (smoothstep): the foot lifts off with the predicted motion instead of
  popping, and without being dragged back toward the plant while the prediction moves fast;
* a joint in contact over the whole transition slides from the before-seam position to the
  after-seam one if both seams are in contact, and otherwise is released over the last (first)
  ``blend`` frames, so that the transition still meets the context (it stays planted if there
  is no context on the other side);
* easing never runs past the far seam: a short transition compresses it;
* elsewhere the target is the prediction.

"The prediction" is a weighted mean of the generator's two estimates of each foot and toe
joint: the leg positions it draws in the motion image (weight ``prediction_weight``), and
forward kinematics of the rotations it draws. Both come from one network with partly
independent errors, so the mean lies nearer the truth than either (docs/benchmarks.md, "The
IK's targets", where the weight was chosen on the validation clips).

Then :func:`ik.ccd.ccd` on both legs at once, knees as hinges: hip and knee bring the foot to
its target, the foot turns the toes to theirs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np
from dmin.ik.ccd import ccd
from dmin.ik.contacts import CONTACT_SPEED, FOOT_HEIGHT, LEG_LENGTH, TOE_HEIGHT, contacts
from dmin.motion.fk_levels import joint_positions as joint_positions  # re-exported: fix_legs's seam targets
from dmin.motion.skeleton import leg_length

Array = np.ndarray

BANDAI_LEGS = (
    ("UpperLeg_L", "LowerLeg_L", "Foot_L", "Toes_L"),
    ("UpperLeg_R", "LowerLeg_R", "Foot_R", "Toes_R"),
)

BLEND = 4
"""Frames over which a target eases between a planted position and the prediction (133 ms at
30 fps): long enough to hide the switch, short enough to keep the predicted lift-off timing."""

PREDICTION_WEIGHT = 0.7
"""Weight of the image's predicted leg positions in the IK's targets; the rest is forward
kinematics of the predicted rotations. 1: the paper's targets (the positions alone); 0: the
rotations' own feet, where the IK only plants contacts."""

TOLERANCE = 0.01
"""cm on the Bandai skeleton (scaled like the contact thresholds): CCD stops once every foot
and toe is this close to its target."""


@dataclass(frozen=True)
class LegChains:
    """Leg chains as joint indices: each (upper leg, lower leg, foot, toes), left leg first.

    ``joints`` (all chains' joints in order, 8 for two legs) is also the order of the leg-joint
    positions of the motion image and of the ``targets_gpos`` of :func:`fix_legs`.
    """

    chains: tuple[tuple[int, int, int, int], ...]
    names: tuple[str, ...] = ("left", "right")

    def __post_init__(self) -> None:
        chains = tuple(tuple(int(j) for j in c) for c in self.chains)
        if not chains or any(len(c) != 4 for c in chains):
            raise ValueError("each leg chain is (upper leg, lower leg, foot, toes)")
        if len(self.names) != len(chains):
            raise ValueError("one name per leg chain")
        object.__setattr__(self, "chains", chains)
        object.__setattr__(self, "names", tuple(self.names))

    @classmethod
    def from_names(cls, joint_names: Sequence[str], legs: Sequence[Sequence[str]] = BANDAI_LEGS) -> LegChains:
        """Look the chains up by joint name (Bandai names by default)."""
        names = list(joint_names)
        try:
            chains = tuple(tuple(names.index(n) for n in leg) for leg in legs)
        except ValueError as e:
            raise ValueError(f"leg joint not in the skeleton: {e}") from None
        return cls(cast("tuple[tuple[int, int, int, int], ...]", chains), ("left", "right")[: len(chains)] if len(chains) <= 2 else tuple(map(str, range(len(chains)))))

    @classmethod
    def coerce(cls, legs: LegChains | Sequence[Sequence[int]]) -> LegChains:
        """A LegChains, or plain chains such as ``Layout.legs`` ((4 ints), (4 ints))."""
        if isinstance(legs, LegChains):
            return legs
        chains = tuple(tuple(int(j) for j in c) for c in legs)
        names = ("left", "right") if len(chains) == 2 else tuple(str(i) for i in range(len(chains)))
        return cls(cast("tuple[tuple[int, int, int, int], ...]", chains), names)

    @property
    def joints(self) -> tuple[int, ...]:
        return tuple(j for c in self.chains for j in c)

    @property
    def knees(self) -> tuple[int, ...]:
        return tuple(c[1] for c in self.chains)

    @property
    def feet(self) -> tuple[int, ...]:
        return tuple(c[2] for c in self.chains)

    @property
    def toes(self) -> tuple[int, ...]:
        return tuple(c[3] for c in self.chains)


def fix_legs(
    lrot: Array,
    lpos: Array,
    parents: Array | Sequence[int],
    legs: LegChains | Sequence[Sequence[int]],
    targets_gpos: Array,
    before_gpos: Array | None = None,
    after_gpos: Array | None = None,
    *,
    foot_height: float | None = None,
    toe_height: float | None = None,
    speed: float | None = None,
    up: int = 1,
    blend: int = BLEND,
    iterations: int = 10,
    tolerance: float | None = None,
    lock_interior: bool = True,
    prediction_weight: float = PREDICTION_WEIGHT,
) -> tuple[Array, dict]:
    """Re-solve the legs of a generated transition toward the predicted foot and toe positions.

    lrot: (..., n, J, 4), lpos: (..., n, J, 3): the generated transition frames (any leading
        batch axes; lpos broadcastable).
    parents: (J,). legs: :class:`LegChains` or plain chains ((hip, knee, foot, toes), ...).
    targets_gpos: (..., n, 4 L, 3): the generator's predicted world positions of the leg joints
        in ``legs.joints`` order (the motion image's leg columns); only the feet and toes are
        used. The same world frame as forward kinematics of lrot/lpos.
        ``prediction_weight`` of them and the rest forward kinematics of lrot/lpos make the
        targets (:data:`PREDICTION_WEIGHT`).
    before_gpos: (..., kb, 4 L, 3): world positions of the leg joints in the last kb >= 1
        context frames before the gap (two or more give the seam a real speed), or None: no
        planting at the start. after_gpos: (..., ka, 4 L, 3): the first ka context frames after
        the gap, or None. :func:`joint_positions` computes them from context frames.
    foot_height, toe_height, speed, up: contact thresholds (:mod:`ik.contacts`), in lpos units;
        None (the default): the Bandai value scaled by the skeleton's leg length over Bandai's
        (:func:`dmin.motion.skeleton.leg_length`, mean over the frames, per batch entry), so
        that a clip in metres, inches or centimetres gets the same contacts and the same solve.
    blend: frames of easing at the ends of a planted run.
    iterations, tolerance: for :func:`ik.ccd.ccd` (tolerance in lpos units; None:
        :data:`TOLERANCE` scaled like the thresholds).
    lock_interior: also hold still the feet of contact runs inside the transition (not touching
        a seam): their horizontal target is the run's mean position, eased in and out over
        ``blend`` frames, so a predicted step does not slide.

    Returns (lrot_new (..., n, J, 4), info) with info:
        ``mean_error``, ``max_error``: foot and toe distance to target after IK (lpos units), over all
        frames, legs and batch; ``mean_error_before``, ``max_error_before``: the same before;
        ``planted_error``: mean foot/toe error over the fully planted frames (0 if none),
        ``planted_frames``: how many (joint, frame) pairs were fully planted;
        ``iterations``: CCD sweeps used; ``targets`` (..., n, L, 2, 3) the foot and toe targets;
        ``planted`` (..., n, L, 2) in [0, 1], the weight of the planted position in each target;
        ``contacts`` (..., n, L, 2) the predicted contacts; ``ccd``: the :func:`ik.ccd.ccd` info.
    """
    legs = LegChains.coerce(legs)
    nl = len(legs.chains)
    lrot = np.asarray(lrot, dtype=np.float64)
    n = lrot.shape[-3]
    pred = np.asarray(targets_gpos, dtype=np.float64)
    if pred.shape[-3:] != (n, 4 * nl, 3):
        raise ValueError(f"targets_gpos must be (..., {n}, {4 * nl}, 3), got {pred.shape}")
    batch = np.broadcast_shapes(lrot.shape[:-3], pred.shape[:-3])
    if not 0.0 <= prediction_weight <= 1.0:
        raise ValueError(f"prediction_weight must lie in [0, 1], got {prediction_weight}")
    if prediction_weight < 1.0:
        own = joint_positions(lrot, lpos, parents, legs.joints)  # (..., n, 4 L, 3)
        pred = prediction_weight * pred + (1.0 - prediction_weight) * own

    def feet_of(x: Array | None) -> Array:
        # (..., k, 4 L, 3) -> the foot and toe joints as (..., L, 2, k, 3), frames next to last.
        if x is None:
            return np.zeros(batch + (nl, 2, 0, 3))
        x = np.asarray(x, dtype=np.float64)
        if x.ndim < 3 or x.shape[-2:] != (4 * nl, 3):
            raise ValueError(f"context positions must be (..., k, {4 * nl}, 3), got {x.shape}")
        x = x.reshape(x.shape[:-2] + (nl, 4, 3))[..., 2:, :]
        x = np.moveaxis(x, -4, -2)
        return np.broadcast_to(x, batch + x.shape[-4:])

    p_pred, p_before, p_after = feet_of(pred), feet_of(before_gpos), feet_of(after_gpos)
    kb, ka = p_before.shape[-2], p_after.shape[-2]
    seq = np.concatenate([p_before, p_pred, p_after], axis=-2)
    # The skeleton's size per batch entry, (...,): Bandai's lengths times it are this clip's.
    bones = np.broadcast_to(lpos, lrot.shape[:-1] + (3,))[..., np.asarray(legs.chains)[:, 1:3], :]  # (..., n, L, 2, 3)
    size = np.broadcast_to(leg_length(bones).mean(axis=-1) / LEG_LENGTH, batch)

    def length(given: float | None, bandai: float) -> Array:
        # (..., 1, 1, 1): broadcasts against the (..., L, 2, frames) contact sequences
        v = np.asarray(given, dtype=np.float64) if given is not None else bandai * size
        return np.broadcast_to(v, batch)[..., None, None, None]

    thresholds = np.concatenate([length(foot_height, FOOT_HEIGHT), length(toe_height, TOE_HEIGHT)], axis=-2)
    c = contacts(seq, thresholds, length(speed, CONTACT_SPEED), up)  # (..., L, 2, kb + n + ka)
    c_pred = c[..., kb : kb + n]
    # Both seams on a leading "side" axis (0: before, 1: after); runs and run ends are counted
    # away from their seam (the after side reversed), so one code path serves both.
    no = np.zeros(c.shape[:-1], dtype=bool)
    seam = np.stack([c[..., kb - 1] if kb else no, c[..., kb + n] if ka else no])  # (2, ..., L, 2)
    run = np.cumprod(np.stack([c_pred, c_pred[..., ::-1]]), axis=-1).sum(axis=-1)  # contact runs
    w = np.stack(
        [
            _plant_weights(run[0], seam[0], seam[1], ka > 0, n, blend),
            _plant_weights(run[1], seam[1], seam[0], kb > 0, n, blend)[..., ::-1],
        ]
    )  # (2, ..., L, 2, n)
    total = w.sum(axis=0)
    over = np.maximum(total, 1.0)  # overlapping easing zones of a short gap: share the weight
    w, total = w / over, total / over
    zero = np.zeros(p_pred.shape[:-2] + (1, 3))
    plants = np.stack([p_before[..., -1:, :] if kb else zero, p_after[..., :1, :] if ka else zero])
    ends = _at_run_end(np.stack([p_pred, p_pred[..., ::-1, :]]), run)
    offsets = plants - np.stack([ends[0], ends[1, ..., ::-1, :]])  # (2, ..., L, 2, n, 3)
    tgt = p_pred + np.sum(w[..., None] * offsets, axis=0)
    if lock_interior:
        tgt = _lock_interior(tgt, c_pred & (total <= 0.0), blend, up)
    tgt = np.moveaxis(tgt, -2, -4)  # (..., n, L, 2, 3)

    chains = [list(ch) for ch in legs.chains]
    targets = {}
    for i, ch in enumerate(legs.chains):
        targets[ch[2]] = tgt[..., i, 0, :]
        targets[ch[3]] = tgt[..., i, 1, :]
    tol = length(tolerance, TOLERANCE)[..., 0, 0, 0]  # (...,): per batch entry
    out, cinfo = ccd(lrot, lpos, parents, chains, targets, iterations, tol, hinges=legs.knees)

    err = np.stack([np.stack([cinfo["error"][ch[2]], cinfo["error"][ch[3]]], -1) for ch in legs.chains], -2)
    planted = np.moveaxis(total, -1, -3)  # (..., n, L, 2)
    full = planted >= 1.0 - 1e-9
    feet = [j for ch in legs.chains for j in ch[2:]]
    info = {
        "mean_error": float(np.mean(err)) if err.size else 0.0,
        "max_error": float(np.max(err)) if err.size else 0.0,
        "mean_error_before": float(np.mean([cinfo["mean_before"][j] for j in feet])),
        "max_error_before": float(np.max([cinfo["max_before"][j] for j in feet])),
        "planted_error": float(err[np.broadcast_to(full, err.shape)].mean()) if np.any(full) else 0.0,
        "planted_frames": int(np.sum(full)),
        "iterations": cinfo["iterations"],
        "targets": tgt,
        "planted": planted,
        "contacts": np.moveaxis(c_pred, -1, -3),
        "ccd": cinfo,
    }
    return out, info


def _smoothstep(x: Array) -> Array:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _at_run_end(pred: Array, run: Array) -> Array:
    """pred (..., n, 3) at frame min(k, run - 1) for every frame k (frames counted from the
    seam): inside the run the plant replaces the prediction frame by frame; after it, the
    offset between the plant and the run's last predicted frame is what eases off."""
    k = np.arange(pred.shape[-2])
    idx = np.minimum(k, np.maximum(run[..., None] - 1, 0))
    return np.take_along_axis(pred, idx[..., None], axis=-2)


def _plant_weights(run: Array, seam: Array, other_seam: Array, other_known: bool, n: int, blend: int) -> Array:
    """Weight (..., n) of a seam's planted position in the targets, counting frames away from
    that seam (index 0 is next to it).

    run (...,): the predicted contact run length from the seam; seam (...,): in contact at the
    seam; other_seam (...,): in contact at the opposite seam, other_known: whether there is
    an opposite context at all (both only matter when the run spans all n frames).

    The easing after a run ends by the opposite seam at the latest: the context frame there is
    where the weight reaches 0, so a short transition never hands the context a shifted foot.
    """
    k = np.arange(n)
    r = run[..., None]
    ease = np.clip(n - r, 0, blend) + 1.0  # frames to zero weight, counting the first free one
    partial = np.where(k < r, 1.0, 1.0 - _smoothstep((k - r + 1) / ease))
    # A run over the whole transition: slide to the other seam's plant, or let go toward the
    # other context (which is not in contact), or, with no other context, stay planted.
    slide = 1.0 - _smoothstep((k + 1) / (n + 1.0))
    b = min(blend, n)
    release = 1.0 - _smoothstep((k - (n - b) + 1) / (b + 1.0)) if other_known else np.ones(n)
    full = np.where(other_seam[..., None], slide, release)
    w = np.where(r >= n, full, partial)
    return np.where((seam & (run > 0))[..., None], w, 0.0)


def _lock_interior(tgt: Array, free: Array, blend: int, up: int) -> Array:
    """Hold each contact run of ``free`` (..., n) at its mean horizontal position.

    tgt (..., n, 3) targets; free: predicted contact frames that no seam plant covers. Runs of
    two or more frames are held at their mean; the offset (mean - prediction) at a run's edge
    frame eases to zero over ``blend`` frames outside it (never into another contact frame);
    where two runs' easing meet, the larger weight wins (the earlier run on a tie). Vectorised
    over tracks and frames: a batch of transitions costs about what one does.
    """
    n = tgt.shape[-2]
    t = np.array(tgt, dtype=np.float64).reshape(-1, n, 3)
    f = np.asarray(free, dtype=bool).reshape(-1, n)
    if n < 2 or not f.any():
        return t.reshape(tgt.shape)
    tracks = len(f)
    idx = np.arange(n)
    edge0 = np.zeros((tracks, 1), dtype=bool)
    starts = f & ~np.concatenate([edge0, f[:, :-1]], axis=1)
    ends = f & ~np.concatenate([f[:, 1:], edge0], axis=1)  # last frame of a run
    # Run bounds [a, b] of the run through each contact frame.
    a = np.maximum.accumulate(np.where(starts, idx, 0), axis=1)
    b = np.minimum.accumulate(np.where(ends, idx, n)[:, ::-1], axis=1)[:, ::-1]
    b = np.minimum(b, n - 1)
    length = b - a + 1
    held = f & (length >= 2)
    horiz = [ax for ax in range(3) if ax != up]
    h = t[..., horiz]  # (tracks, n, 2)
    cs = np.concatenate([np.zeros((tracks, 1, len(horiz))), np.cumsum(h, axis=1)], axis=1)
    mean = (np.take_along_axis(cs, (b + 1)[..., None], 1) - np.take_along_axis(cs, a[..., None], 1)) / length[..., None]
    delta = np.where(held[..., None], mean - h, 0.0)
    # Easing: the nearest held run's edge on each side of a free frame.
    far = n + blend + 1
    left = np.maximum.accumulate(np.where(ends & held, idx, -far), axis=1)
    right = np.minimum.accumulate(np.where(starts & held, idx, n + far)[:, ::-1], axis=1)[:, ::-1]
    ease = 1.0 - _smoothstep(np.arange(blend + 1) / (blend + 1.0))  # by distance 0..blend
    dl, dr = idx - left, right - idx
    wl = np.where((dl >= 1) & (dl <= blend), ease[np.clip(dl, 0, blend)], 0.0)
    wr = np.where((dr >= 1) & (dr <= blend), ease[np.clip(dr, 0, blend)], 0.0)
    from_left = wl >= wr
    edge = np.clip(np.where(from_left, left, right), 0, n - 1)
    weight = np.where(held, 1.0, np.where(f, 0.0, np.where(from_left, wl, wr)))
    shift = np.where(held[..., None], delta, np.take_along_axis(delta, edge[..., None], 1))
    t[..., horiz] = h + weight[..., None] * shift
    return t.reshape(tgt.shape)
