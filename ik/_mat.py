"""Small rotation-matrix kernels for the IK inner loops.

The solver works on arrays of a few dozen rotations (frames x chains), where numpy's per-call
overhead (about a microsecond per operation) dominates the arithmetic. A 3x3 ``matmul`` is one
call where a quaternion product is about forty, so the inner loops run on matrices and convert
from and to quaternions once per solve. Matrices act on column vectors: ``apply(R, v) = R v``.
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
    return (m @ v[..., None])[..., 0]


def apply_t(m: Array, v: Array) -> Array:
    """m^T @ v (the inverse rotation of v)."""
    return (v[..., None, :] @ m)[..., 0, :]


def t(m: Array) -> Array:
    return np.swapaxes(m, -1, -2)


def from_quat(q: Array) -> Array:
    """Unit quaternions (..., 4) (w, x, y, z) -> rotation matrices (..., 3, 3)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = np.stack(
        [
            0.5 - (yy + zz), xy - wz, xz + wy,
            xy + wz, 0.5 - (xx + zz), yz - wx,
            xz - wy, yz + wx, 0.5 - (xx + yy),
        ],
        axis=-1,
    )  # fmt: skip
    return (2.0 * m).reshape(q.shape[:-1] + (3, 3))


def to_quat(m: Array) -> Array:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4), w >= 0.

    Each of the four standard forms is 4 q_i q for one component i; the one with the largest
    |q_i| is the well-conditioned choice (Shepperd). Normalising also absorbs the tiny
    non-orthogonality the solver's matrix products accumulate.
    """
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    a, b, c = m21 - m12, m02 - m20, m10 - m01
    d, e, f = m01 + m10, m02 + m20, m12 + m21
    forms = np.stack(
        [
            1.0 + m00 + m11 + m22, a, b, c,
            a, 1.0 + m00 - m11 - m22, d, e,
            b, d, 1.0 - m00 + m11 - m22, f,
            c, e, f, 1.0 - m00 - m11 + m22,
        ],
        axis=-1,
    ).reshape(m.shape[:-2] + (4, 4))  # fmt: skip
    diag = np.stack([forms[..., 0, 0], forms[..., 1, 1], forms[..., 2, 2], forms[..., 3, 3]], axis=-1)
    best = np.argmax(diag, axis=-1)[..., None, None]
    q = np.take_along_axis(forms, best, axis=-2)[..., 0, :]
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
