"""Image rows from joint positions computed once: a speed trick for :func:`dmin.motion.image.make_window`.

``make_window`` canonicalises a window (FK of one frame to find the facing), then encodes it (FK
of every frame for the root and leg positions). The rows need only the world positions of
``Layout.image_joints`` (the root and the eight leg joints), and canonicalising moves joint 0
rigidly, so here those positions come in, in the clip's frame, and the canonical transform is
applied to them: the service computes them through their ancestors only for a whole batch, the
training sampler once for the whole data set. The same rows as ``make_window`` to float32
precision (tests/test_image.py).
"""

from __future__ import annotations

import numpy as np
from dmin.motion import quat
from dmin.motion.canonical import Rigid, facing
from dmin.motion.image import Layout, rows

Array = np.ndarray


def _turn(lrot: Array, gpos: Array, xf: Rigid) -> tuple[Array, Array]:
    """lrot (..., F, J, 4), gpos (..., F, 9, 3) of the clip's frame -> the same in frame xf
    (Rigid (..., 4), (..., 3)): joint 0's rotation turned, the positions moved."""
    q = np.array(lrot, dtype=np.float64, copy=True)
    q[..., 0, :] = quat.mul(xf.rot[..., None, :], q[..., 0, :])
    pos = Rigid(xf.rot[..., None, None, :], xf.pos[..., None, None, :]).move(gpos)
    return q, pos


def canonical_rows(
    lrot: Array, gpos: Array, layout: Layout, ref: int, gap: tuple[int, int | Array] | None = None, yaw: float | Array = 0.0
) -> tuple[Array, Rigid]:
    """Frames of a window -> image rows in the canonical frame of frame ``ref``.

    lrot (..., F, J, 4) local rotations and gpos (..., F, 9, 3) world positions of
    ``layout.image_joints``, both in the clip's frame -> rows (..., F, D) float32 and the
    transform clip -> canonical (Rigid (..., 4), (..., 3)). Quaternions are unrolled along F
    with w >= 0 at frame ``ref``, as :func:`dmin.motion.image.encode` makes them. ``gap``
    (start, stop): frames of a gap between the contexts (training's ground truth); the frames
    after it keep the signs that ``make_window`` gives them, unrolled straight from frame
    start - 1 (it never sees the gap); stop may be one per window (...,). ``yaw`` (radians,
    scalar or (...,)) turns the canonical frame about the up axis (training's heading jitter).
    """
    cols = layout.image_joints
    g = gpos[..., ref, :, :]
    xf = facing(g[..., 0, :], g[..., cols.index(layout.hips[0]), :], g[..., cols.index(layout.hips[1]), :], yaw)
    q, pos = _turn(lrot, gpos, xf)
    q = quat.unroll(q, axis=-3)
    if gap is not None:
        s, e = gap
        stop = np.broadcast_to(np.asarray(e), q.shape[:-3])[..., None, None, None]
        flip = np.sum(np.take_along_axis(q, stop, axis=-3) * q[..., s - 1 : s, :, :], axis=-1) < 0.0  # (..., 1, J)
        after = np.arange(q.shape[-3])[:, None] >= stop[..., 0]  # (..., F, 1)
        q = q * np.where(after & flip, -1.0, 1.0)[..., None]
    q = q * np.where(q[..., ref : ref + 1, :, :1] < 0.0, -1.0, 1.0)
    return rows(q, pos), xf


def key_rows(lrot: Array, gpos: Array, xf: Rigid, ref_quats: Array) -> Array:
    """Poses inside a window's gap -> image rows in that window's canonical frame (inner keys).

    lrot (K, J, 4), gpos (K, 9, 3) as for :func:`canonical_rows`; xf: the window's transform
    (one Rigid); each quaternion goes into the hemisphere of ``ref_quats`` (J, 4), the window's
    last context row before the gap. -> (K, D) float32.
    """
    q, pos = _turn(lrot, gpos, xf)
    return rows(quat.align(q, ref_quats[None]), pos)
