"""The context images of a batch of transitions, with forward kinematics only where needed.

:func:`motion.image.make_window` canonicalises a window (full FK of one frame to find the
facing) and then encodes it (full FK of every frame for the root and leg positions). The image
needs only the world positions of the root and the eight leg joints, and canonicalising moves
joint 0 rigidly, so here the positions of those joints (and their ancestors, ten of 22 Bandai
joints) are computed once, in the clip's frame, and the canonical transform is applied to them
afterwards: the same construction as training's ``fast_window``. It equals ``make_window`` to
float32 precision (tests/test_service_pipeline.py), at a fraction of the numpy calls, which is
what a request pays for.
"""

from __future__ import annotations

import numpy as np
from dmin.motion import quat
from dmin.motion.canonical import UP, Rigid
from dmin.motion.fk_levels import joint_positions
from dmin.motion.image import Layout

Array = np.ndarray


def context_images(lrot: Array, lpos: Array, layout: Layout, ref: int) -> tuple[Array, Rigid, Array, Array]:
    """lrot (B, F, J, 4), lpos (B, F, J, 3) in the clip's frame -> the encoded image (B, F, D)
    in the canonical frame of frame ``ref``, the transform clip -> canonical (batched Rigid),
    the canonical local positions of frame ``ref`` (B, J, 3), and the world positions of the
    leg joints in the clip's frame (B, F, 8, 3) (the IK's view of the context)."""
    parents = list(layout.parents)
    cols = [layout.root, *layout.leg_joints]
    gpos = joint_positions(lrot, lpos, parents, cols)  # (B, F, 9, 3)
    g_ref = gpos[:, ref]
    h_l, h_r = 1 + layout.leg_joints.index(layout.hips[0]), 1 + layout.leg_joints.index(layout.hips[1])
    # motion.canonical.reference: facing = cross(left, up) on the ground, turned onto +X.
    forward = np.cross(g_ref[:, h_l] - g_ref[:, h_r], UP)
    forward[..., 1] = 0.0
    angle = np.arctan2(forward[..., 2], forward[..., 0])
    rot = quat.from_angle_axis(angle, np.broadcast_to(UP, forward.shape))
    ground = g_ref[:, 0].copy()
    ground[..., 1] = 0.0
    xf = Rigid(rot, -quat.mul_vec(rot, ground))

    q = lrot.copy()
    q[..., 0, :] = quat.mul(rot[:, None, :], lrot[..., 0, :])
    # motion.image.encode: unrolled along time, w >= 0 at the reference frame.
    q = quat.unroll(q, axis=1)
    q = q * np.where(q[:, ref : ref + 1, :, :1] < 0.0, -1.0, 1.0)
    pos = quat.mul_vec(rot[:, None, None, :], gpos) + xf.pos[:, None, None, :]
    b, f = lrot.shape[:2]
    img = np.concatenate([q.reshape(b, f, -1), pos.reshape(b, f, -1)], axis=-1).astype(np.float32)
    ref_lpos = lpos[:, ref].copy()
    ref_lpos[:, 0] = quat.mul_vec(rot, ref_lpos[:, 0]) + xf.pos
    return img, xf, ref_lpos, gpos[:, :, 1:]


def encode_rows(lrot: Array, lpos: Array, layout: Layout, xf: Rigid, ref_quats: Array) -> Array:
    """Poses lrot (K, J, 4), lpos (K, J, 3) of the model skeleton in the clip's frame -> image
    rows (K, D) in the canonical frame ``xf`` of a window (one Rigid) that
    :func:`context_images` made, each quaternion in the hemisphere of ``ref_quats`` (J, 4) (the
    window's last context frame before the gap): inner keys of that window."""
    parents = list(layout.parents)
    cols = [layout.root, *layout.leg_joints]
    gpos = joint_positions(lrot, lpos, parents, cols)  # (K, 9, 3)
    q = lrot.copy()
    q[:, 0] = quat.mul(xf.rot[None], lrot[:, 0])
    q = quat.align(q, ref_quats[None])
    pos = quat.mul_vec(xf.rot[None, None], gpos) + xf.pos[None, None]
    k = len(lrot)
    return np.concatenate([q.reshape(k, -1), pos.reshape(k, -1)], axis=-1).astype(np.float32)


def to_canonical(points: Array, xf: Rigid) -> Array:
    """World points (..., 3) of the clip's frame (model units) -> a window's canonical frame."""
    return quat.mul_vec(xf.rot, points) + xf.pos
