"""Non-learned in-betweening baselines, batched over windows, for any skeleton.

A *method* (see :data:`evaluation.benchmark.Method`) maps a batch of windows and the gap slice
to the frames that fill the gap::

    method(lrot (B, F, J, 4), lpos (B, F, J, 3), gap: slice) -> (lrot (B, n, J, 4), lpos (B, n, J, 3))

with ``n = gap.stop - gap.start``. A method may read only the frames outside ``gap`` (the
benchmark overwrites the gap frames before calling it, so a method that peeks sees garbage).
"""

from __future__ import annotations

import numpy as np
from dmin.motion.interp import check_gap, interp, interp_weights

__all__ = ["BASELINES", "interp", "interp_weights", "zero_velocity"]

Array = np.ndarray


def zero_velocity(lrot: Array, lpos: Array, gap: slice) -> tuple[Array, Array]:
    """Hold the last frame before the gap.

    lrot (B, F, J, 4), lpos (B, F, J, 3), gap -> lrot (B, n, J, 4), lpos (B, n, J, 3).
    """
    s, e = check_gap(lrot.shape[-3], gap)
    n = e - s
    r = np.repeat(lrot[..., s - 1 : s, :, :], n, axis=-3)
    p = np.repeat(lpos[..., s - 1 : s, :, :], n, axis=-3)
    return r, p


BASELINES = {"zero-velocity": zero_velocity, "Interp": interp}
