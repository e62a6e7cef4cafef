"""Resampling a motion in time: local rotations by SLERP, local positions by LERP.

One function, used for frame-rate conversion (the service's rig adapter, ``dmin data prepare``)
and for the speed augmentation of training.
"""

from __future__ import annotations

import numpy as np
from dmin.motion import fast_rig, jit, quat

Array = np.ndarray


def resample(lrot: Array, lpos: Array, at: Array) -> tuple[Array, Array]:
    """Frames at fractional indices ``at`` (K,) of lrot (F, J, 4), lpos (F, J, 3).

    Indices are clamped to [0, F - 1]; an integer index returns that frame exactly.
    -> lrot (K, J, 4), lpos (K, J, 3)."""
    if jit.ENABLED and lrot.ndim == 3 and lrot.dtype == np.float64 and lpos.dtype == np.float64:
        return fast_rig.resample(np.ascontiguousarray(lrot), np.ascontiguousarray(lpos), np.asarray(at, dtype=np.float64).reshape(-1))
    f = lrot.shape[0]
    at = np.clip(np.asarray(at, dtype=np.float64), 0.0, f - 1)
    lo = np.floor(at).astype(np.int64)
    hi = np.minimum(lo + 1, f - 1)
    t = (at - lo)[:, None]
    exact = t[:, 0] == 0.0
    if exact.all():  # a whole-number rate ratio (60 or 120 fps to 30) picks frames
        return lrot[lo], lpos[lo]
    r = quat.slerp(lrot[lo], lrot[hi], t[..., None])
    r[exact] = lrot[lo[exact]]
    p = lpos[lo] * (1.0 - t[..., None]) + lpos[hi] * t[..., None]
    p[exact] = lpos[lo[exact]]
    return r, p


def frame_count(n: int, fps_from: float, fps_to: float) -> int:
    """The gap of ``n`` frames at ``fps_from`` (the time between the two key frames is
    (n + 1) / fps_from) in frames at ``fps_to``, at least 1."""
    return max(1, int(round((n + 1) * fps_to / fps_from)) - 1)
