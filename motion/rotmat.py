"""Rotation matrices: small kernels for the loops that run on a few dozen rotations at a time.

Where an array holds a few dozen rotations (frames x joints of one level, frames x leg chains),
numpy's per-call overhead dominates the arithmetic: a 3x3 ``matmul`` is one call where a
quaternion product is about forty. The IK solver (:mod:`dmin.ik.ccd`) and the depth-level FK
(:mod:`dmin.motion.fk_levels`) run their loops on matrices and convert from and to quaternions
(:mod:`dmin.motion.quat`, (w, x, y, z)) once. Matrices act on column vectors:
``apply(R, v) = R v``.
"""

from __future__ import annotations

import numpy as np

Array = np.ndarray

_EPS = 1e-12

# _SKEW[m] is the cross-product matrix of the basis vector e_m, flattened: (v @ _SKEW) reshaped
# to (..., 3, 3) is [v]x, one matmul instead of nine element assignments.
_SKEW = np.zeros((3, 9))
_SKEW[0, 7], _SKEW[0, 5] = 1.0, -1.0  # [e_x]x: (2,1) = 1, (1,2) = -1
_SKEW[1, 2], _SKEW[1, 6] = 1.0, -1.0  # [e_y]x: (0,2) = 1, (2,0) = -1
_SKEW[2, 3], _SKEW[2, 1] = 1.0, -1.0  # [e_z]x: (1,0) = 1, (0,1) = -1

EYE = np.eye(3)

if hasattr(np, "vecdot"):  # numpy >= 2.0: one call instead of a multiply and a reduction

    def dot(a: Array, b: Array) -> Array:
        """Dot products over the last axis, (..., 3) x (..., 3) -> (...,)."""
        return np.vecdot(a, b)

else:  # pragma: no cover - numpy 1.26

    def dot(a: Array, b: Array) -> Array:
        """Dot products over the last axis, (..., 3) x (..., 3) -> (...,)."""
        return (a * b).sum(-1)


def norm(v: Array) -> Array:
    return np.sqrt(dot(v, v))


def skew(v: Array) -> Array:
    """Cross-product matrices [v]x (..., 3, 3) of v (..., 3): skew(u) @ v = u x v."""
    return (v @ _SKEW).reshape(v.shape[:-1] + (3, 3))


def apply(m: Array, v: Array) -> Array:
    """m (..., 3, 3) @ v (..., 3) -> (..., 3)."""
    # einsum, not m @ v[..., None]: matmul's per-matrix overhead makes it slower from a few
    # hundred matrices on (a batch of transitions), and no faster for one (docs/benchmarks.md).
    return np.einsum("...ij,...j->...i", m, v)


def apply_t(m: Array, v: Array) -> Array:
    """m^T @ v (the inverse rotation of v)."""
    return (v[..., None, :] @ m)[..., 0, :]


def t(m: Array) -> Array:
    return np.swapaxes(m, -1, -2)


def _quadratic_form() -> Array:
    """(16, 9): rotation-matrix entries as quadratic forms of a unit quaternion, so that
    from_quat is one outer product and one matmul: m_ij = sum_km q_k q_m B[4k + m, 3i + j]."""
    w, x, y, z = range(4)
    terms = {
        (0, 0): {(w, w): 1, (x, x): 1, (y, y): -1, (z, z): -1},
        (0, 1): {(x, y): 2, (w, z): -2},
        (0, 2): {(x, z): 2, (w, y): 2},
        (1, 0): {(x, y): 2, (w, z): 2},
        (1, 1): {(w, w): 1, (x, x): -1, (y, y): 1, (z, z): -1},
        (1, 2): {(y, z): 2, (w, x): -2},
        (2, 0): {(x, z): 2, (w, y): -2},
        (2, 1): {(y, z): 2, (w, x): 2},
        (2, 2): {(w, w): 1, (x, x): -1, (y, y): -1, (z, z): 1},
    }
    b = np.zeros((16, 9))
    for (i, j), coefs in terms.items():
        for (k, m), c in coefs.items():
            b[4 * k + m, 3 * i + j] = c
    return b


def _linear_forms() -> tuple[Array, Array]:
    """(9, 16) and (16,): Shepperd's four quaternion forms as affine functions of the matrix
    entries, so that to_quat needs one matmul. Row r of the (4, 4) result is 4 q_r q."""
    e = {(i, j): 3 * i + j for i in range(3) for j in range(3)}
    rows = [
        [(1, {(0, 0): 1, (1, 1): 1, (2, 2): 1}), (0, {(2, 1): 1, (1, 2): -1}), (0, {(0, 2): 1, (2, 0): -1}), (0, {(1, 0): 1, (0, 1): -1})],
        [(0, {(2, 1): 1, (1, 2): -1}), (1, {(0, 0): 1, (1, 1): -1, (2, 2): -1}), (0, {(0, 1): 1, (1, 0): 1}), (0, {(0, 2): 1, (2, 0): 1})],
        [(0, {(0, 2): 1, (2, 0): -1}), (0, {(0, 1): 1, (1, 0): 1}), (1, {(0, 0): -1, (1, 1): 1, (2, 2): -1}), (0, {(1, 2): 1, (2, 1): 1})],
        [(0, {(1, 0): 1, (0, 1): -1}), (0, {(0, 2): 1, (2, 0): 1}), (0, {(1, 2): 1, (2, 1): 1}), (1, {(0, 0): -1, (1, 1): -1, (2, 2): 1})],
    ]
    a = np.zeros((9, 16))
    c = np.zeros(16)
    for r, row in enumerate(rows):
        for s, (const, coefs) in enumerate(row):
            c[4 * r + s] = const
            for ij, v in coefs.items():
                a[e[ij], 4 * r + s] = v
    return a, c


_Q2M = _quadratic_form()
_M2Q, _M2Q_CONST = _linear_forms()


def from_quat(q: Array) -> Array:
    """Unit quaternions (..., 4) (w, x, y, z) -> rotation matrices (..., 3, 3)."""
    outer = (q[..., :, None] * q[..., None, :]).reshape(q.shape[:-1] + (16,))
    return (outer @ _Q2M).reshape(q.shape[:-1] + (3, 3))


def to_quat(m: Array) -> Array:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4), w >= 0.

    Each of Shepperd's four forms is 4 q_r q for one component r; the one with the largest
    |q_r| (the largest diagonal entry) is the well-conditioned choice, also for the half-turns
    that leg joints' local rotations often are. Normalising absorbs the tiny non-orthogonality
    the solver's matrix products accumulate.
    """
    forms = (m.reshape(m.shape[:-2] + (9,)) @ _M2Q + _M2Q_CONST).reshape(m.shape[:-2] + (4, 4))
    best = np.argmax(np.diagonal(forms, axis1=-2, axis2=-1), axis=-1)
    pick = (best[..., None] == np.arange(4)).astype(forms.dtype)  # one-hot: a matmul, not a gather
    q = (pick[..., None, :] @ forms)[..., 0, :]
    q = q / norm(q)[..., None]
    return np.where(q[..., :1] < 0.0, -q, q)


def from_axis_angle(axis: Array, angle: Array) -> Array:
    """Unit axes (..., 3), angles (...,) -> (..., 3, 3) (Rodrigues)."""
    s = np.sin(angle)[..., None, None]
    c = np.cos(angle)[..., None, None]
    return c * EYE + s * skew(axis) + (1.0 - c) * (axis[..., :, None] * axis[..., None, :])


def between(u: Array, v: Array, weight: float | None = None) -> Array:
    """Shortest-arc rotation matrices (..., 3, 3) turning direction u (..., 3) toward v (..., 3).

    ``weight`` scales the angle (None: all the way). A zero-length u or v gives the identity
    (nothing to aim); exactly opposite directions turn about an axis orthogonal to u.
    """
    nu, nv = norm(u), norm(v)
    ok = (nu > _EPS) & (nv > _EPS)
    u = u / np.where(ok, nu, 1.0)[..., None]
    v = v / np.where(ok, nv, 1.0)[..., None]
    c = apply(skew(u), v)  # sin(angle) * axis
    d = np.where(ok, dot(u, v), 1.0)  # cos(angle); 1 where there is nothing to aim
    flip = d < -1.0 + 1e-12
    if np.any(flip):
        # No cross product to give the axis: any axis orthogonal to u does (rare: measure zero).
        ortho = np.cross(u, np.array([1.0, 0.0, 0.0]))
        weak = norm(ortho) < 1e-6
        ortho = np.where(weak[..., None], np.cross(u, np.array([0.0, 1.0, 0.0])), ortho)
        ortho = ortho / norm(ortho)[..., None]
        angle = np.where(flip, np.pi, np.arctan2(norm(c), d))
        axis = np.where(flip[..., None], ortho, c / np.maximum(norm(c), _EPS)[..., None])
        return from_axis_angle(axis, angle * (1.0 if weight is None else weight))
    if weight is None:
        # R = cos I + [sin axis]x + (1 - cos) axis axis^T, with (1 - cos)/sin^2 = 1/(1 + cos).
        return d[..., None, None] * EYE + skew(c) + (c[..., :, None] * c[..., None, :]) / (1.0 + d)[..., None, None]
    sin = norm(c)
    axis = c / np.maximum(sin, _EPS)[..., None]
    return from_axis_angle(axis, np.arctan2(sin, d) * weight)
