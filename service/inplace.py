"""Transitions between clips that stand still keep still.

A generator trained mostly on locomotion invents steps between two standing poses: the feet
slide where the character stood still, and between two idle clips it makes motion that neither
side shows. Two label-free confidences, read from the contexts, blend the generated frames
towards the generator's own base between the two key frames (the interpolation, or the Hermite
curve that keeps the contexts' velocities for a model that starts from it: nearly the same for a
still pair, and it keeps a planted foot planted):

* ``alpha`` of the root's travel on the ground (both contexts, and key to key): the legs and the
  root follow it, the upper body does not (a wave in place keeps its generated arms);
* ``body_alpha`` of how fast the joints turn in the contexts: the whole body follows it, so a
  pair of idle clips gets the interpolation and a dance or a wave the generator.

Each weight (1: the generator, 0: the interpolation) rises linearly from a still to a moving
speed, so that walking, running and gestures are untouched. The IK's change to the legs is taken
in the same share as the legs' generated motion (:func:`partial`): legs that follow the base
between the two key poses have no generated step for the IK to correct, and pinning their feet
to the context's would move them from where the keys put them.
"""

from __future__ import annotations

import numpy as np
from dmin.motion import quat
from dmin.motion.fk_levels import joint_positions
from dmin.motion.image import Layout
from dmin.motion.interp import hermite
from dmin.motion.kinematics import ancestors

Array = np.ndarray

# Root speeds on the ground, in the model's units per second (centimetres on the Bandai skeleton):
# standing, waving and idle clips stay under the first; walking is far above the second.
STILL = 10.0
MOVING = 30.0
# The joints' mean turning speed in a context, degrees per second: idle clips stay under the
# first, gestures, locomotion and dance are far above the second.
TURN_STILL = 5.0
TURN_MOVING = 15.0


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


def body_alpha(quats: Array, joints: list[int], fps: float, still: float = TURN_STILL, moving: float = TURN_MOVING) -> Array:
    """Blend weights (B,) from the local rotations of the contexts, quats (B, 2C, J, 4): the mean
    over ``joints`` of the angle each turns through within a context, per second, the larger of
    the two contexts."""
    c = quats.shape[1] // 2
    q = quats[:, :, joints]
    span = (c - 1) / fps
    turn = []
    for a, b in ((0, c - 1), (c, 2 * c - 1)):
        d = np.clip(np.abs(quat.dot(quat.normalize(q[:, a]), quat.normalize(q[:, b]))), 0.0, 1.0)
        turn.append(np.degrees(2.0 * np.arccos(d)).mean(axis=-1) / span)
    v = np.maximum(turn[0], turn[1])
    return np.clip((v - still) / (moving - still), 0.0, 1.0)


def lower_body(layout: Layout) -> list[int]:
    """The root, the joints above it and the leg chains."""
    return sorted(set(layout.leg_joints) | set(ancestors(layout.parents, layout.root)))


def blend(
    lrot: Array,
    lpos: Array,
    legs: Array,
    edges: tuple[Array, Array],
    a: float,
    layout: Layout,
    a_body: float = 1.0,
    tangent_frames: float = 0.0,
) -> tuple[Array, Array, Array]:
    """One transition lrot (n, J, 4), lpos (n, J, 3) and its predicted leg positions legs (n, 8, 3)
    blended towards the generator's base between the keys (edges: the two frames on each side
    of the gap, (4, J, 4), (4, J, 3); :func:`dmin.motion.interp.hermite` with the model's
    ``tangent_frames``, the linear interpolation for 0): the lower body by
    ``1 - min(a, a_body)``, the rest by ``1 - a_body``. The IK's targets (legs) follow."""
    low_a = min(a, a_body)
    if low_a >= 1.0 and a_body >= 1.0:
        return lrot, lpos, legs
    n = len(lrot)
    r_i, p_i = hermite(edges, n, tangent_frames)
    w = np.full(lrot.shape[1], a_body)
    w[lower_body(layout)] = low_a
    keep = w[None, :, None] >= 1.0  # the generator's own frames, to the bit
    out_r = np.where(keep, lrot, quat.slerp(r_i, lrot, w[None, :, None]))
    out_p = np.where(keep, lpos, p_i * (1.0 - w[None, :, None]) + lpos * w[None, :, None])
    target = joint_positions(out_r, out_p, list(layout.parents), list(layout.leg_joints))
    return out_r, out_p, target * (1.0 - low_a) + legs * low_a


def partial(lrot: Array, fixed: Array, w: float) -> Array:
    """Rotations (n, J, 4) a share ``w`` in [0, 1] of the way from ``lrot`` to ``fixed`` (the IK's
    answer for them): joints the IK left as they were stay so to the bit."""
    if w <= 0.0 or w >= 1.0:
        return lrot if w <= 0.0 else fixed
    same = (lrot == fixed).all(axis=-1, keepdims=True)
    return np.where(same, lrot, quat.slerp(lrot, fixed, w))  # slerp takes the shorter arc
