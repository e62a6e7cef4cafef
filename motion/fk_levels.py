"""Forward kinematics one depth level at a time: a speed trick for :func:`dmin.motion.kinematics.fk`.

``kinematics.fk`` loops over joints; here the joints of one depth in the hierarchy (both upper
legs and the spine, then both knees and the chest, ...) go through one numpy call, so a 100-joint
rig costs as many calls as its hierarchy is deep, and the products are 3x3 matrices
(:mod:`dmin.motion.rotmat`: one call each). Same arguments, the same rotations and positions
(tested against ``kinematics.fk`` to float precision); the world quaternions come back with
w >= 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import numpy as np
from dmin.motion import fast_rig, jit, rotmat
from dmin.motion.kinematics import subset_parents, with_ancestors

Array = np.ndarray


@lru_cache(maxsize=128)
def _levels(parents: tuple[int, ...]) -> tuple[tuple[Array, Array], ...]:
    depth = [0] * len(parents)
    for j, p in enumerate(parents):
        depth[j] = depth[p] + 1 if p >= 0 else 0
    out = []
    for d in range(1, max(depth, default=0) + 1):
        idx = np.array([j for j in range(len(parents)) if depth[j] == d], dtype=np.int64)
        out.append((idx, np.array([parents[j] for j in idx], dtype=np.int64)))
    return tuple(out)


def levels(parents: Array | Sequence[int]) -> tuple[tuple[Array, Array], ...]:
    """(joints, their parents) per depth level below the roots, top first (memoised)."""
    return _levels(tuple(int(p) for p in parents))


def roots(parents: Array | Sequence[int]) -> Array:
    return np.flatnonzero(np.asarray(parents) < 0)


def fk(lrot: Array, lpos: Array, parents: Array | Sequence[int]) -> tuple[Array, Array]:
    """Local -> global: lrot (..., J, 4), lpos (..., J, 3) -> grot (..., J, 4) (w >= 0),
    gpos (..., J, 3). With the compiled kernels on (:mod:`dmin.motion.jit`), one loop over
    frames and joints (:func:`dmin.motion.fast_rig.fk`)."""
    if jit.ENABLED:
        r = jit.arg(np.asarray(lrot).reshape(-1, *lrot.shape[-2:]))
        p = jit.arg(np.asarray(lpos).reshape(-1, *lpos.shape[-2:]))
        grot, gpos = fast_rig.fk(r, p, jit.arg(parents, np.int64))
        return grot.reshape(lrot.shape), gpos.reshape(lpos.shape)
    gm, gpos = fk_matrices(lrot, lpos, parents)
    return rotmat.to_quat(gm), gpos


def fk_matrices(lrot: Array, lpos: Array, parents: Array | Sequence[int]) -> tuple[Array, Array]:
    """:func:`fk` with the world rotations as matrices (..., J, 3, 3): for callers that only
    need positions, or that go on with matrices."""
    m = rotmat.from_quat(np.asarray(lrot, dtype=np.float64))
    gm = np.empty_like(m)
    gpos = np.empty(lpos.shape, dtype=np.result_type(lpos, np.float64))
    r = roots(parents)
    gm[..., r, :, :] = m[..., r, :, :]
    gpos[..., r, :] = lpos[..., r, :]
    for idx, par in levels(parents):
        gp = gm[..., par, :, :]
        gpos[..., idx, :] = rotmat.apply(gp, lpos[..., idx, :]) + gpos[..., par, :]
        gm[..., idx, :, :] = gp @ m[..., idx, :, :]
    return gm, gpos


def joint_positions(lrot: Array, lpos: Array, parents: Array | Sequence[int], joints: Sequence[int]) -> Array:
    """World positions (..., len(joints), 3) of some joints, through their ancestors only:
    lrot (..., J, 4), lpos (..., J, 3) or broadcastable to it. With the compiled kernels on,
    through :func:`fk`'s kernel (the level loop's numpy calls cost more than the arithmetic on
    a few leg chains)."""
    lrot = np.asarray(lrot, dtype=np.float64)
    need, sub_parents, cols = _chains(tuple(int(p) for p in parents), tuple(int(j) for j in joints))
    sub_pos = np.broadcast_to(np.asarray(lpos, dtype=np.float64)[..., need, :], lrot.shape[:-2] + (len(need), 3))
    if jit.ENABLED:
        _, gpos = fk(lrot[..., need, :], sub_pos, sub_parents)
    else:
        _, gpos = fk_matrices(lrot[..., need, :], sub_pos, sub_parents)
    return gpos[..., cols, :]


@lru_cache(maxsize=128)
def _chains(parents: tuple[int, ...], joints: tuple[int, ...]) -> tuple[Array, Array, Array]:
    """The joints with their ancestors, that subset's parents, and where each of ``joints`` is
    in it (memoised: :func:`joint_positions` runs several times per request)."""
    need = with_ancestors(parents, list(joints))
    col = {j: k for k, j in enumerate(need)}
    out = np.asarray(need, dtype=np.int64), subset_parents(parents, need), np.array([col[j] for j in joints], dtype=np.int64)
    for a in out:
        a.setflags(write=False)
    return out


def fk_rot(lrot: Array, parents: Array | Sequence[int]) -> Array:
    """Global rotations only: lrot (..., J, 4) -> grot (..., J, 4) (w >= 0)."""
    m = rotmat.from_quat(np.asarray(lrot, dtype=np.float64))
    gm = np.empty_like(m)
    r = roots(parents)
    gm[..., r, :, :] = m[..., r, :, :]
    for idx, par in levels(parents):
        gm[..., idx, :, :] = gm[..., par, :, :] @ m[..., idx, :, :]
    return rotmat.to_quat(gm)
