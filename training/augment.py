"""Data augmentation of training windows (numpy): left/right mirroring and speed changes.

Both work on a window's raw frames (local rotations, local positions, world positions) before
it is canonicalised, so that the canonical window of an augmented clip is built by the same
code as every other window.

**Mirroring.** The world is reflected across a vertical plane (z -> -z) and every ``_L`` joint
trades places with its ``_R`` partner. Canonicalisation commutes with that reflection (the
facing of the reflected pose is the reflected facing), so the result is the canonical window
reflected across the character's sagittal plane: the lateral axis of the canonical frame is Z
(the character faces +X, Y up), and every lateral coordinate changes sign.

Local rotations need more than a sign change: a rig's joint frames need not be mirror images of
each other (the Bandai rig's bones run along +X on the left and -X on the right, its hips'
lateral axis is Y and its chest's Z). Each joint j gets a reflection A_j, one of the four
improper diagonal matrices, with A_{swap(j)} = A_j; then the mirrored clip has global
rotations M G_j A_j (M the world reflection), that is local rotations A_parent R_j A_j and
local positions A_parent p_j, which is exact for any choice of the A's. A_j is chosen so that
the mirrored clip lies on the model's own skeleton (A_j maps each child's offset onto its
partner's) and, where the offsets cannot tell (a leaf, a bone along one axis), so that the
mirrored rotations look like the partner's (the mean rotation matrix over sample frames). As
A = -B with B a half turn (or the identity), A_p R A_j = B_p R B_j: quaternion products.

**Speed.** A window of ``need`` frames at speed f reads ``(need - 1) * f + 1`` frames of the
clip, resampled by SLERP (rotations) and LERP (positions) at steps of f frames; world
positions are recomputed by FK.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
from dmin.motion import quat
from dmin.motion.fk_levels import fk
from dmin.motion.resample import resample

Array = np.ndarray

# The half turns B (as quaternions) of the four improper diagonal reflections A = -B:
# diag(-1, 1, 1), diag(1, -1, 1), diag(1, 1, -1), -I.
_B = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0]])
_A = np.array([[-1.0, 1.0, 1.0], [1.0, -1.0, 1.0], [1.0, 1.0, -1.0], [-1.0, -1.0, -1.0]])
WORLD = 2  # the world reflection z -> -z (index into _A / _B)

_SIDES = [
    (re.compile(r"(.*)_L$"), r"\1_R"), (re.compile(r"(.*)_R$"), r"\1_L"),
    (re.compile(r"(.*)\.L$"), r"\1.R"), (re.compile(r"(.*)\.R$"), r"\1.L"),
    (re.compile(r"^Left(.*)"), r"Right\1"), (re.compile(r"^Right(.*)"), r"Left\1"),
    (re.compile(r"^l(?=[A-Z_])(.*)"), r"r\1"), (re.compile(r"^r(?=[A-Z_])(.*)"), r"l\1"),
]  # fmt: skip


def mirror_pairs(names: list[str], parents: list[int] | Array) -> Array:
    """(J,) the index of each joint's left/right partner (itself for the middle joints).

    Raises ValueError when the pairing does not preserve the hierarchy (a partner's parent must
    be the partner of the parent)."""
    index = {n: i for i, n in enumerate(names)}
    swap = np.arange(len(names))
    for i, n in enumerate(names):
        for pat, rep in _SIDES:
            if pat.match(n):
                other = pat.sub(rep, n)
                if other in index:
                    swap[i] = index[other]
                break
    parents = np.asarray(parents)
    for j in range(len(names)):
        p, ps = parents[j], parents[swap[j]]
        if (p < 0) != (ps < 0) or (p >= 0 and swap[p] != ps):
            raise ValueError(f"left/right pairing breaks the hierarchy at {names[j]!r}")
    return swap


@dataclass(frozen=True)
class Mirror:
    """The mirroring of one skeleton: swap (J,) partner indices, refl (J,) the index of each
    joint's reflection A_j (module docstring)."""

    swap: Array
    refl: Array
    parents: Array

    @classmethod
    def fit(cls, names: list[str], parents: list[int] | Array, offsets: Array, lrot: Array, root: int) -> Mirror:
        """Choose the reflections from the skeleton's offsets (J, 3) and sample local rotations
        lrot (F, J, 4) (a few thousand frames of training data). ``root`` is the trajectory
        joint, whose "offset" is wherever the clip stood and says nothing about its frame."""
        parents = np.asarray(parents)
        swap = mirror_pairs(names, parents)
        J = len(names)
        offsets = np.asarray(offsets, dtype=np.float64)
        mats = quat.to_matrix(np.asarray(lrot, dtype=np.float64))  # (F, J, 3, 3)
        mean = mats.mean(axis=0)
        refl = np.full(J, -1)
        for j in range(J):  # parents come first
            if refl[j] >= 0:
                continue
            kids = [c for c in np.flatnonzero(parents == j) if c != root and np.linalg.norm(offsets[c]) > 1e-6]
            a_p = _A[WORLD] if parents[j] < 0 else _A[refl[parents[j]]]
            costs = []
            for k in range(4):
                a = _A[k]
                # Children's offsets must land on their partners' (the mirrored clip keeps the
                # model's bone vectors), up to the few per cent by which a captured skeleton is
                # not symmetric; 1e3 makes a real mismatch outweigh the rotations.
                off = sum(
                    max(0.0, float(np.linalg.norm(a * offsets[c] - offsets[swap[c]])) / (float(np.linalg.norm(offsets[c])) + 1e-9) - 0.05)
                    for c in kids
                )
                rot = float(np.abs(a_p[:, None] * mean[j] * a[None, :] - mean[swap[j]]).sum())
                costs.append(1e3 * off + rot)
            refl[j] = refl[swap[j]] = int(np.argmin(costs))
        return cls(swap, refl, parents)

    def apply(self, lrot: Array, lpos: Array, gpos: Array | None = None) -> tuple[Array, Array, Array | None]:
        """The mirrored frames: lrot (..., J, 4), lpos (..., J, 3), gpos (..., J, 3) world
        positions (optional) -> the same shapes, joints swapped."""
        b = _B[self.refl]  # (J, 4)
        bp = np.where((self.parents < 0)[:, None], _B[WORLD], _B[self.refl[np.maximum(self.parents, 0)]])
        a_p = np.where((self.parents < 0)[:, None], _A[WORLD], _A[self.refl[np.maximum(self.parents, 0)]])
        q = quat.mul(quat.mul(bp, np.asarray(lrot, dtype=np.float64)), b)
        p = a_p * np.asarray(lpos, dtype=np.float64)
        g = None if gpos is None else (_A[WORLD] * np.asarray(gpos, dtype=np.float64))[..., self.swap, :]
        return q[..., self.swap, :], p[..., self.swap, :], g


def speed_window(lrot: Array, lpos: Array, parents: list[int] | Array, need: int, speed: float) -> tuple[Array, Array, Array]:
    """``need`` frames of a clip played at ``speed`` from its first frame: lrot (F, J, 4),
    lpos (F, J, 3) with F >= span(need, speed) -> (lrot, lpos, gpos) of ``need`` frames."""
    r, p = resample(np.asarray(lrot, dtype=np.float64), np.asarray(lpos, dtype=np.float64), np.arange(need) * speed)
    return r, p, fk(r, p, parents)[1]


def span(need: int, speed: float) -> int:
    """Frames of the clip that ``need`` frames at ``speed`` read."""
    return int(np.ceil((need - 1) * speed - 1e-9)) + 1
