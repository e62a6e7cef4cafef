"""Transitions between two clips that stand still keep their feet where they stand.

A generator trained mostly on locomotion invents steps between two standing poses: the feet
slide where the character stood still. When the root barely moves, in both contexts and from key
to key, the legs and the root of the generated frames are blended towards the interpolation
between the two key frames (which keeps a planted foot planted), while the upper body stays the
generator's. The blend weight ``alpha`` (1: the generator, 0: the interpolation) rises linearly
from the still speed to the moving speed, so that walking and running are untouched.
"""

from __future__ import annotations

import numpy as np
from dmin.motion import quat
from dmin.motion.image import Layout
from dmin.motion.interp import interp_weights
from dmin.service.window import subset_positions

Array = np.ndarray

# Root speeds on the ground, in the model's units per second (centimetres on the Bandai skeleton):
# standing, waving and idle clips stay under the first; walking is far above the second.
STILL = 10.0
MOVING = 30.0


def alpha(root: Array, n: Array, fps: float, still: float = STILL, moving: float = MOVING) -> Array:
    """Blend weights (B,) from the root's world positions in the contexts, root (B, 2C, 3) (C
    frames before the gap, C after, Y up), and the gap lengths n (B,) in frames at ``fps``."""
    c = root.shape[1] // 2
    flat = root[..., [0, 2]]
    span = (c - 1) / fps
    v_before = np.linalg.norm(flat[:, c - 1] - flat[:, 0], axis=-1) / span
    v_after = np.linalg.norm(flat[:, -1] - flat[:, c], axis=-1) / span
    v_gap = np.linalg.norm(flat[:, c] - flat[:, c - 1], axis=-1) / ((np.asarray(n) + 1) / fps)
    v = np.maximum(np.maximum(v_before, v_after), v_gap)
    return np.clip((v - still) / (moving - still), 0.0, 1.0)


def lower_body(layout: Layout) -> list[int]:
    """The root, the joints above it and the leg chains."""
    out = set(layout.leg_joints)
    j = layout.root
    while j >= 0:
        out.add(j)
        j = layout.parents[j]
    return sorted(out)


def blend(
    lrot: Array, lpos: Array, legs: Array, key0: tuple[Array, Array], key1: tuple[Array, Array], a: float, layout: Layout
) -> tuple[Array, Array, Array]:
    """One transition lrot (n, J, 4), lpos (n, J, 3) and its predicted leg positions legs (n, 8, 3)
    with the lower body blended towards the interpolation of key0 -> key1 ((J, 4), (J, 3)) by
    ``1 - a``. The IK's targets (legs) follow the blended pose."""
    if a >= 1.0:
        return lrot, lpos, legs
    n = len(lrot)
    t = interp_weights(n)[:, None, None]
    r_i = quat.align(quat.slerp(key0[0][None], key1[0][None], t), key0[0][None])
    p_i = key0[1][None] * (1.0 - t) + key1[1][None] * t
    low = lower_body(layout)
    out_r, out_p = lrot.copy(), lpos.copy()
    out_r[:, low] = quat.slerp(r_i[:, low], lrot[:, low], a)
    out_p[:, low] = p_i[:, low] * (1.0 - a) + lpos[:, low] * a
    target = subset_positions(out_r, out_p, list(layout.parents), list(layout.leg_joints))
    return out_r, out_p, target * (1.0 - a) + legs * a
