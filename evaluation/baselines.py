"""Non-learned in-betweening baselines, batched over windows, for any skeleton.

A *method* (see :data:`evaluation.benchmark.Method`) maps a batch of windows and the gap slice
to the frames that fill the gap::

    method(lrot (B, F, J, 4), lpos (B, F, J, 3), gap: slice) -> (lrot (B, n, J, 4), lpos (B, n, J, 3))

with ``n = gap.stop - gap.start``. A method may read only the frames outside ``gap`` (the
benchmark overwrites the gap frames before calling it, so a method that peeks sees garbage).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from dmin.motion.interp import check_gap, hermite, interp, interp_weights

__all__ = ["BASELINES", "hermite_method", "interp", "interp_weights", "zero_velocity"]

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


def hermite_method(k: float) -> Callable[[Array, Array, slice], tuple[Array, Array]]:
    """The generator's base without the network (:func:`dmin.motion.interp.hermite` with
    ``tangent_frames`` k) as a method: from the two frames on each side of the gap."""

    def method(lrot: Array, lpos: Array, gap: slice) -> tuple[Array, Array]:
        s, e = check_gap(lrot.shape[-3], gap)
        if s < 2 or e + 1 >= lrot.shape[-3]:
            raise ValueError(f"gap {gap} needs two frames on each side")
        idx = [s - 2, s - 1, e, e + 1]
        rows = [hermite((r[idx], p[idx]), e - s, k) for r, p in zip(lrot, lpos, strict=True)]
        return np.stack([r for r, _ in rows]), np.stack([p for _, p in rows])

    return method


BASELINES = {"zero-velocity": zero_velocity, "Interp": interp}
