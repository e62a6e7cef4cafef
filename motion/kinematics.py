"""Forward kinematics over a ``parents`` array.

Joints are ordered so that every parent precedes its children (``parents[0] == -1``). The loops
run over joints only; frames and batches are vectorised. Names: ``lrot``/``lpos`` local
rotations (..., J, 4) in (w, x, y, z) and local positions (..., J, 3) (offsets, or position
channels where a joint has them); ``grot``/``gpos`` the same in world space.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from dmin.motion import quat

Array = np.ndarray


def fk(lrot: Array, lpos: Array, parents: Array | Sequence[int]) -> tuple[Array, Array]:
    """Local -> global. lrot (..., J, 4), lpos (..., J, 3) -> grot (..., J, 4), gpos (..., J, 3)."""
    grot = [lrot[..., 0, :]]
    gpos = [lpos[..., 0, :]]
    for j in range(1, len(parents)):
        p = parents[j]
        gpos.append(quat.mul_vec(grot[p], lpos[..., j, :]) + gpos[p])
        grot.append(quat.mul(grot[p], lrot[..., j, :]))
    return np.stack(grot, axis=-2), np.stack(gpos, axis=-2)


def fk_rot(lrot: Array, parents: Array | Sequence[int]) -> Array:
    """Global rotations only: lrot (..., J, 4) -> grot (..., J, 4)."""
    grot = [lrot[..., 0, :]]
    for j in range(1, len(parents)):
        grot.append(quat.mul(grot[parents[j]], lrot[..., j, :]))
    return np.stack(grot, axis=-2)


def ik_rot(grot: Array, parents: Array | Sequence[int]) -> Array:
    """Global -> local rotations: grot (..., J, 4) -> lrot (..., J, 4)."""
    lrot = grot.copy()
    for j in range(1, len(parents)):
        lrot[..., j, :] = quat.inv_mul(grot[..., parents[j], :], grot[..., j, :])
    return lrot


def ancestors(parents: Array | Sequence[int], j: int) -> list[int]:
    """``j`` and its ancestors, ``j`` first."""
    out = []
    while j >= 0:
        out.append(int(j))
        j = int(parents[j])
    return out


def with_ancestors(parents: Array | Sequence[int], joints: Sequence[int]) -> list[int]:
    """``joints`` and all their ancestors, parents first: the joints an FK of ``joints`` needs."""
    keep: set[int] = set()
    for j in joints:
        while j >= 0 and j not in keep:
            keep.add(int(j))
            j = int(parents[j])
    return sorted(keep)


def subset_parents(parents: Array | Sequence[int], keep: Sequence[int]) -> Array:
    """The ``parents`` array of the skeleton made of ``keep`` (a :func:`with_ancestors` list)."""
    col = {j: k for k, j in enumerate(keep)}
    return np.array([col[int(parents[j])] if parents[j] >= 0 else -1 for j in keep], dtype=np.int64)


def children_of(parents: Array | Sequence[int], j: int) -> list[int]:
    return [i for i, p in enumerate(parents) if p == j]
