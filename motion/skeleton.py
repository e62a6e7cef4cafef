"""The size of a skeleton: its legs' length, by which clips are scaled to the model and the IK's
thresholds to the clip."""

from __future__ import annotations

import numpy as np

Array = np.ndarray


def leg_length(bones: Array) -> Array:
    """Mean over the legs of thigh plus shin length (toes are too short to matter).

    bones (..., L, 2, 3): each leg's hip -> knee and knee -> foot vectors (the knee's and the
    foot's local positions, or differences of world positions) -> (...,).
    """
    bones = np.asarray(bones, dtype=np.float64)
    norms = np.sqrt(np.sum(bones * bones, axis=-1))  # (..., L, 2)
    return norms.reshape(*norms.shape[:-2], -1).sum(-1) / norms.shape[-2]
