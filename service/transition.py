"""The transition maths as array functions: context windows, decoding the generator's canvas,
the Interp baseline, the in-place gate, leg IK and the response arrays. Batched functions take a
leading batch axis B; :func:`group_by` makes the batches (items of equal shape)."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Hashable, Iterable
from typing import TypeVar

import numpy as np
from dmin.motion.canonical import Rigid
from dmin.motion.clip import Motion
from dmin.motion.fk_levels import joint_positions
from dmin.motion.image import Layout, decode, from_canonical
from dmin.motion.interp import fill
from dmin.motion.kinematics import ancestors
from dmin.service import conditions, inplace

Array = np.ndarray
T = TypeVar("T")
K = TypeVar("K", bound=Hashable)

# JSON output precision: 1e-6 is far below what a joint angle or a millimetre needs, and shorter
# numbers make a smaller, faster response.
DECIMALS = 6
# Position channels closer than this to their OFFSET are left out of transition.joint_positions
# (Bandai's non-root joints differ from theirs by ~1e-5 cm).
POSITION_TOL = 1e-4


def group_by(items: Iterable[T], key: Callable[[T], K]) -> dict[K, list[T]]:
    """Items by key, each group in the items' order: the numpy stages run once per group of
    items whose arrays stack (the per-call overhead, not arithmetic, is what one item costs)."""
    groups: dict[K, list[T]] = defaultdict(list)
    for it in items:
        groups[key(it)].append(it)
    return groups


def pad_context(lrot: Array, lpos: Array, c: int, at_start: bool) -> tuple[Array, Array]:
    """Clips shorter than the model's context repeat their edge frame (documented):
    (F, J, 4), (F, J, 3) -> (max(F, c), J, 4), (max(F, c), J, 3)."""
    k = c - len(lrot)
    if k <= 0:
        return lrot, lpos
    if at_start:
        return np.concatenate([np.repeat(lrot[:1], k, 0), lrot]), np.concatenate([np.repeat(lpos[:1], k, 0), lpos])
    return np.concatenate([lrot, np.repeat(lrot[-1:], k, 0)]), np.concatenate([lpos, np.repeat(lpos[-1:], k, 0)])


def context_pose(b: Motion, a: Motion, order: Array, scale: float, c: int) -> tuple[Array, Array]:
    """The last c frames of ``b`` and the first c of ``a`` in the model's joint order and units:
    lrot (2C, J, 4), lpos (2C, J, 3)."""
    b_r, b_p = pad_context(b.lrot[-c:, order], b.lpos[-c:, order] * scale, c, at_start=True)
    a_r, a_p = pad_context(a.lrot[:c, order], a.lpos[:c, order] * scale, c, at_start=False)
    return np.concatenate([b_r, a_r]), np.concatenate([b_p, a_p])


def decode_batch(images: Array, layout: Layout, ref_lpos: Array, xf: Rigid, scale: Array) -> tuple[Array, Array, Array]:
    """Generated rows (B, n, D) of windows made in canonical frames ``xf`` (batched Rigid) with
    reference local positions (B, J, 3) -> lrot (B, n, J, 4) unrolled in time, lpos (B, n, J, 3)
    and the predicted leg positions (B, n, 8, 3), in the clip's frame and size (``scale`` (B,)
    took the clip to the model's)."""
    lrot, lpos, legs = from_canonical(*decode(images, layout, ref_lpos), xf)
    s = scale[:, None, None, None]
    return lrot, lpos / s, legs / s


def slerp(key0: tuple[Array, Array], key1: tuple[Array, Array], n: int) -> tuple[Array, Array]:
    """The Interp baseline between the key poses (J, 4), (J, 3): (n, J, 4), (n, J, 3)."""
    return fill((key0[0].astype(np.float64), key0[1].astype(np.float64)), (key1[0].astype(np.float64), key1[1].astype(np.float64)), n)


def slerp_conditioned(b: Motion, a: Motion, cond: conditions.Conditions, n: int, root: int) -> tuple[Array, Array]:
    """The Interp baseline through inner keys, then along a root path for joint ``root``:
    (n, J, 4), (n, J, 3) in the clip's skeleton."""
    lrot, lpos = conditions.through_keys((b.lrot[-1], b.lpos[-1]), (a.lrot[0], a.lpos[0]), cond, n)
    if cond.has_path:
        carrier = next((k for k in ancestors(b.parents, root) if b.has_positions(k)), 0)
        lpos = conditions.follow_path(lrot, lpos, b.parents, root, carrier, cond.path_frames, cond.path, cond.weight)
    conditions.pin(lrot, lpos, cond)
    return lrot, lpos


def gate_weights(ctx: Array, n: Array, layout: Layout, fps: float) -> tuple[Array, Array]:
    """service.inplace's weights of the generated motion for context images (B, 2C, D) and gap
    lengths (B,): (B,) from the root's travel, (B,) from the upper body's turning."""
    ctx = ctx.astype(np.float64)
    b, f = ctx.shape[:2]
    lo, hi = layout.columns["root"]
    weights = inplace.alpha(ctx[..., lo:hi], n, fps)
    quats = ctx[..., slice(*layout.columns["quat"])].reshape(b, f, layout.num_joints, 4)
    low = set(inplace.lower_body(layout))
    turning = inplace.body_alpha(quats, [j for j in range(layout.num_joints) if j not in low], fps)
    return weights, turning


def fix_legs(lrot: Array, lpos: Array, legs: Array, context_legs: Array, layout: Layout) -> Array:
    """CCD on the legs of transitions lrot (B, n, J, 4), lpos (B, n, J, 3) towards the
    predicted leg positions (B, n, 8, 3); the context's own (B, 2C, 8, 3) keep the feet that
    are planted at a seam. The fixed lrot (B, n, J, 4)."""
    from dmin.ik.fix import fix_legs as ccd

    c = layout.context
    fixed, _ = ccd(lrot, lpos, np.asarray(layout.parents), layout.legs, legs, context_legs[:, :c], context_legs[:, c:])
    return fixed


def trajectory_joint(m: Motion) -> int:
    """The first joint whose position channels move (design.md's ``root``), else joint 0."""
    if m.num_frames > 1:
        hits = np.flatnonzero(np.ptp(m.lpos, axis=0).max(axis=-1) > 1e-6)
        if len(hits):
            return int(hits[0])
    return 0


def response_arrays(lrot: Array, lpos: Array, parents: Array, root: int) -> tuple[Array, Array, Array]:
    """Transitions (B, n, J, 4), (B, n, J, 3) -> the rounded rotations, positions and the
    world trajectory of joint ``root`` (B, n, 3) (elementwise: the same as item by item)."""
    traj = np.round(joint_positions(lrot, lpos, parents, [root])[..., 0, :], DECIMALS)
    return np.round(lrot, DECIMALS), np.round(lpos, DECIMALS), traj


def moving_joints(lpos: Array, m: Motion) -> list[int]:
    """The clip form's "moving" rule: the non-root joints of ``m`` with position channels
    whose positions in lpos (n, J, 3) differ from their OFFSET."""
    off = np.abs(lpos[:, 1:] - m.offsets[None, 1:]).max(axis=(0, 2))
    return [int(j) + 1 for j in np.flatnonzero(off > POSITION_TOL) if m.has_positions(int(j) + 1)]
