"""Interpolation between two key frames: the Interp baseline, and the service's slerp method.

LERP of local positions and SLERP of local rotations (w, x, y, z) between the last frame before
a gap and the first frame after it; shapes have the batch axes first.
"""

from __future__ import annotations

import numpy as np
from dmin.motion import quat

Array = np.ndarray


def check_gap(num_frames: int, gap: slice) -> tuple[int, int]:
    s, e = gap.start, gap.stop
    if s is None or e is None or not (1 <= s < e < num_frames):
        raise ValueError(f"gap {gap} needs a frame before and after it inside {num_frames} frames")
    return s, e


def interp_weights(n: int) -> Array:
    """Blend weights of the n gap frames between key A (t=0, last before) and key B (t=1, first
    after): (n,) = (1..n) / (n + 1), so that the filled frames are evenly spaced in time."""
    return np.arange(1, n + 1, dtype=np.float64) / (n + 1)


def interp(lrot: Array, lpos: Array, gap: slice) -> tuple[Array, Array]:
    """LERP of local positions and SLERP of every local quaternion between the last frame before
    the gap and the first frame after it.

    All local positions are lerped: only joints whose position channels move (the trajectory
    joint) change, the others are constant offsets and stay put.

    lrot (B, F, J, 4), lpos (B, F, J, 3), gap -> lrot (B, n, J, 4), lpos (B, n, J, 3).
    """
    s, e = check_gap(lrot.shape[-3], gap)
    t = interp_weights(e - s)
    a_r = lrot[..., s - 1 : s, :, :].astype(np.float64)
    b_r = lrot[..., e : e + 1, :, :].astype(np.float64)
    a_p = lpos[..., s - 1 : s, :, :].astype(np.float64)
    b_p = lpos[..., e : e + 1, :, :].astype(np.float64)
    # t over the frame axis; the trailing 1 broadcasts over the quaternion/vector components.
    tr = t[:, None, None]
    r = quat.slerp(a_r, b_r, tr)
    # slerp takes the short arc, so the result may sit in the other hemisphere from key A;
    # keeping it next to A makes the filled track sign-continuous with the context.
    r = quat.align(r, a_r)
    p = quat.lerp(a_p, b_p, tr)
    return r, p


def interpolate_keys(key0: tuple[Array, Array], key1: tuple[Array, Array], u: Array) -> tuple[Array, Array]:
    """Local transforms between two key frames ((J, 4), (J, 3) each) at ``u`` (F,) in [0, 1]:
    rotations by SLERP, positions by LERP -> (F, J, 4), (F, J, 3)."""
    t = np.asarray(u, dtype=np.float64)[:, None, None]
    return quat.slerp(key0[0][None], key1[0][None], t), key0[1][None] * (1.0 - t) + key1[1][None] * t
