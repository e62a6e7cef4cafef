"""The context images of a batch of transitions: the service's calls into :mod:`dmin.motion.fast_image`.

The service's job here is only the forward kinematics: the world positions of the image joints
through their ancestors only (:func:`dmin.motion.fk_levels.joint_positions`), for the whole
batch at once, which it also keeps as the IK's view of the context.
"""

from __future__ import annotations

import numpy as np
from dmin.motion.canonical import Rigid, apply
from dmin.motion.fast_image import canonical_rows, key_rows
from dmin.motion.fk_levels import joint_positions
from dmin.motion.image import Layout

Array = np.ndarray


def context_images(lrot: Array, lpos: Array, layout: Layout, ref: int) -> tuple[Array, Rigid, Array, Array]:
    """lrot (B, F, J, 4), lpos (B, F, J, 3) in the clip's frame -> the encoded image (B, F, D)
    in the canonical frame of frame ``ref``, the transform clip -> canonical (batched Rigid),
    the canonical local positions of frame ``ref`` (B, J, 3), and the world positions of the
    leg joints in the clip's frame (B, F, 8, 3) (the IK's view of the context)."""
    gpos = joint_positions(lrot, lpos, list(layout.parents), layout.image_joints)  # (B, F, 9, 3)
    img, xf = canonical_rows(lrot, gpos, layout, ref)
    ref_lpos = apply(lrot[:, ref : ref + 1], lpos[:, ref : ref + 1], xf)[1][:, 0]
    return img, xf, ref_lpos, gpos[:, :, 1:]


def encode_rows(lrot: Array, lpos: Array, layout: Layout, xf: Rigid, ref_quats: Array) -> Array:
    """Poses lrot (K, J, 4), lpos (K, J, 3) of the model skeleton in the clip's frame -> image
    rows (K, D) in the canonical frame ``xf`` of a window (one Rigid) that
    :func:`context_images` made, each quaternion in the hemisphere of ``ref_quats`` (J, 4) (the
    window's last context frame before the gap): inner keys of that window."""
    gpos = joint_positions(lrot, lpos, list(layout.parents), layout.image_joints)  # (K, 9, 3)
    return key_rows(lrot, gpos, xf, ref_quats)
