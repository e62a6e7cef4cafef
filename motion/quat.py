"""Quaternion maths as free functions over numpy arrays.

Every quaternion array has shape (..., 4) with components in (w, x, y, z) order; batch axes
come first and broadcast. Vectors have shape (..., 3). Rotations are active: ``mul_vec(q, v)``
rotates ``v`` by ``q``, and ``mul(a, b)`` applies ``b`` first, then ``a``.

Euler angles are intrinsic (the BVH convention) and match
:class:`scipy.spatial.transform.Rotation` to rounding, its ranges and gimbal-lock choices
included (tests/test_quat.py); scipy itself is a test dependency only, so that the service does
not load it.
"""

from __future__ import annotations

import numpy as np
from dmin.motion import fast_euler, jit, rotmat

Array = np.ndarray

_EPS = 1e-8


def eye(shape: tuple[int, ...] = (), dtype: type = np.float64) -> Array:
    """Identity quaternions of shape (*shape, 4)."""
    q: Array = np.zeros((*shape, 4), dtype=dtype)
    q[..., 0] = 1.0
    return q


def normalize(q: Array, eps: float = _EPS) -> Array:
    """Unit quaternions (..., 4); zero-length inputs stay (near) zero instead of dividing by 0."""
    return q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), eps)


def conj(q: Array) -> Array:
    return np.concatenate([q[..., :1], -q[..., 1:]], axis=-1)


def inv(q: Array) -> Array:
    """Inverse of unit quaternions (the conjugate)."""
    return conj(q)


def mul(a: Array, b: Array) -> Array:
    """Hamilton product a * b, shapes (..., 4) broadcast."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def inv_mul(a: Array, b: Array) -> Array:
    """inv(a) * b."""
    return mul(inv(a), b)


def mul_inv(a: Array, b: Array) -> Array:
    """a * inv(b)."""
    return mul(a, inv(b))


def cross(a: Array, b: Array) -> Array:
    """Cross product over the last axis (..., 3); np.cross's axis juggling costs more than the
    maths on the small arrays FK loops over."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def mul_vec(q: Array, v: Array) -> Array:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * cross(u, v)
    return v + w * t + cross(u, t)


def inv_mul_vec(q: Array, v: Array) -> Array:
    """Rotate vectors v by inv(q)."""
    return mul_vec(inv(q), v)


def dot(a: Array, b: Array) -> Array:
    return np.sum(a * b, axis=-1)


def abs(q: Array) -> Array:  # the quaternion-sign canonical form, as in quat.py
    """Quaternions with non-negative w (the same rotation)."""
    return np.where(q[..., :1] < 0.0, -q, q)


def unroll(q: Array, axis: int = 0) -> Array:
    """Sign continuity along ``axis`` (time): flip each quaternion to the hemisphere of its
    predecessor, so that consecutive frames never jump between q and -q.

    Vectorised: flipping frame i flips its dot product with both neighbours, so the sign that
    frame i needs is the running product of the signs of the consecutive dot products (a Python
    loop over frames would cost the BVH reader more than the rest of a frame's work)."""
    q = np.moveaxis(np.array(q, dtype=np.float64, copy=True), axis, 0)
    if len(q) < 2:
        return np.moveaxis(q, 0, axis)
    d = np.einsum("...i,...i->...", q[1:], q[:-1])
    flip = np.logical_xor.accumulate(d < 0.0, axis=0)  # the running parity of sign changes
    np.negative(q[1:], out=q[1:], where=flip[..., None])
    return np.moveaxis(q, 0, axis)


def align(q: Array, ref: Array) -> Array:
    """Flip q (..., 4) into the hemisphere of ref (broadcastable)."""
    return np.where(dot(q, ref)[..., None] < 0.0, -q, q)


def lerp(a: Array, b: Array, t: Array | float) -> Array:
    t = np.asarray(t)
    return a * (1.0 - t) + b * t


def nlerp(a: Array, b: Array, t: Array | float, eps: float = _EPS) -> Array:
    return normalize(lerp(a, align(b, a), t), eps=eps)


def slerp(a: Array, b: Array, t: Array | float, eps: float = 1e-6) -> Array:
    """Spherical interpolation along the shorter arc; t broadcasts against (...,) and may carry
    a trailing axis of 1. Falls back to nlerp where the arc is shorter than ``eps``."""
    t = np.asarray(t, dtype=np.float64)
    b = align(b, a)
    d = np.clip(dot(a, b), -1.0, 1.0)[..., None]
    omega = np.arccos(d)
    s = np.sin(omega)
    small = s < eps
    s_safe = np.where(small, 1.0, s)
    wa = np.where(small, 1.0 - t, np.sin((1.0 - t) * omega) / s_safe)
    wb = np.where(small, t, np.sin(t * omega) / s_safe)
    return normalize(wa * a + wb * b)


def from_angle_axis(angle: Array, axis: Array, eps: float = _EPS) -> Array:
    """angle (...,) radians, axis (..., 3) -> (..., 4)."""
    angle = np.asarray(angle)[..., None]
    axis = axis / np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), eps)
    return np.concatenate([np.cos(angle / 2.0), np.sin(angle / 2.0) * axis], axis=-1)


def to_angle_axis(q: Array, eps: float = _EPS) -> tuple[Array, Array]:
    """(..., 4) -> angle (...,) in [0, pi], axis (..., 3)."""
    q = abs(normalize(q))
    s = np.linalg.norm(q[..., 1:], axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 0])
    axis = q[..., 1:] / np.maximum(s, eps)[..., None]
    return angle, axis


def between(v0: Array, v1: Array, eps: float = _EPS) -> Array:
    """Shortest rotation taking direction v0 (..., 3) onto v1 (..., 3)."""
    v0 = v0 / np.maximum(np.linalg.norm(v0, axis=-1, keepdims=True), eps)
    v1 = v1 / np.maximum(np.linalg.norm(v1, axis=-1, keepdims=True), eps)
    c = cross(v0, v1)
    w = 1.0 + np.sum(v0 * v1, axis=-1, keepdims=True)
    q = np.concatenate([w, c], axis=-1)
    # Opposite vectors: any axis orthogonal to v0 works.
    opposite = w[..., 0] < eps
    if np.any(opposite):
        ortho = np.cross(v0, np.array([1.0, 0.0, 0.0]))
        bad = np.linalg.norm(ortho, axis=-1) < 1e-3
        ortho = np.where(bad[..., None], np.cross(v0, np.array([0.0, 1.0, 0.0])), ortho)
        q = np.where(opposite[..., None], np.concatenate([np.zeros_like(w), ortho], axis=-1), q)
    return normalize(q, eps=eps)


_AXES = {"X": 1, "Y": 2, "Z": 3}


def from_euler(angles: Array, order: str, degrees: bool = True) -> Array:
    """Intrinsic Euler angles (..., len(order)), one angle per letter of ``order`` (e.g. "ZXY",
    the BVH channel order, applied left to right as rotations about the moving axes) -> (..., 4).

    ``order`` has 1 to 3 letters from X, Y, Z (case-insensitive, always intrinsic; repeated
    letters as in "ZXZ" work too). The result equals ``Rotation.from_euler(order.upper(), ...)``
    (tested against scipy), but is composed here as q = q_1 * q_2 * q_3 of single-axis
    quaternions: scipy's ``from_euler`` alone would exceed the BVH reader's time budget
    (docs/benchmarks.md, "BVH parsing").
    """
    angles = np.asarray(angles, dtype=np.float64)
    order = order.upper()
    if not 1 <= len(order) <= 3 or any(c not in _AXES for c in order):
        raise ValueError(f"bad Euler order {order!r}")
    if angles.shape[-1:] != (len(order),):
        raise ValueError(f"angles must have shape (..., {len(order)}), got {angles.shape}")
    if jit.ENABLED:
        flat = np.ascontiguousarray(angles.reshape(-1, len(order)))
        out = np.empty((len(flat), 4))
        fast_euler.from_euler(flat, np.array([_AXES[a] - 1 for a in order], dtype=np.int64), degrees, out)
        return out.reshape(*angles.shape[:-1], 4)
    half = angles * (np.pi / 360.0) if degrees else angles * 0.5
    s = np.sin(half)
    # Where cos >= 0 (half angles within +-90 degrees, every angle of a BVH in the usual ranges)
    # sqrt((1 - s)(1 + s)) keeps c^2 + s^2 == 1 to rounding and is cheaper than np.cos, the bulk
    # of this function (docs/benchmarks.md). Chosen per element, so that a value never depends on
    # its neighbours (clips converted together equal clips converted one by one).
    c = np.sqrt((1.0 - s) * (1.0 + s))
    wide = np.abs(half) > np.pi / 2
    if wide.any():
        c[wide] = np.cos(half[wide])
    w = c[..., 0]
    zero = np.zeros_like(w)
    comps = [w, zero, zero, zero]
    comps[_AXES[order[0]]] = s[..., 0]
    for i, letter in enumerate(order[1:], start=1):
        comps = _mul_axis(comps, c[..., i], s[..., i], letter)
    return np.stack(comps, axis=-1)


def _mul_axis(q: list[Array], c: Array, s: Array, axis: str) -> list[Array]:
    """q * (c, s * e_axis): the Hamilton product with a single-axis quaternion, written out so
    that the zero components cost nothing."""
    w, x, y, z = q
    if axis == "X":
        return [w * c - x * s, w * s + x * c, y * c + z * s, z * c - y * s]
    if axis == "Y":
        return [w * c - y * s, x * c - z * s, w * s + y * c, x * s + z * c]
    return [w * c - z * s, x * c + y * s, y * c - x * s, w * s + z * c]


_GIMBAL = 1e-7  # scipy's: a middle angle this close to 0 or pi leaves the other two open


def to_euler(q: Array, order: str, degrees: bool = True) -> Array:
    """(..., 4) -> intrinsic Euler angles (..., 3) in ``order`` (three letters of X, Y, Z; a
    repeated first and last letter, as in "ZXZ", works too).

    Bernardes and Viollet's direct method, as ``Rotation.as_euler``: every angle in [-180, 180]
    (+180 kept), the middle one in [-90, 90] (or [0, 180] for a repeated axis), and at gimbal
    lock the last angle zero, which still encodes the same rotation.
    """
    q = np.asarray(q, dtype=np.float64)
    shape = q.shape[:-1]
    seq = order.upper()
    if len(seq) != 3 or any(c not in _AXES for c in seq) or seq[0] == seq[1] or seq[1] == seq[2]:
        raise ValueError(f"bad Euler order {order!r}")
    if jit.ENABLED and len(set(seq)) == 3:
        out = np.empty((int(np.prod(shape)), 3))
        fast_euler.to_euler(np.ascontiguousarray(q.reshape(-1, 4)), np.array([_AXES[a] - 1 for a in seq], dtype=np.int64), degrees, out)
        return out.reshape(*shape, 3)
    # An intrinsic sequence is the extrinsic one reversed; i, j, k index the vector part.
    i, j = _AXES[seq[2]] - 1, _AXES[seq[1]] - 1
    proper = seq[0] == seq[2]
    k = 3 - i - j if proper else _AXES[seq[0]] - 1
    sign = (i - j) * (j - k) * (k - i) // 2
    # One contiguous row per component: strided views would cost each operation twice. No
    # normalisation: every angle below is a ratio of components, the same for any length.
    u = np.ascontiguousarray(q.reshape(-1, 4).T)
    w, v = u[0], u[1:]
    if proper:
        a, b, c, d = w, v[i], v[j], v[k] * sign
    else:
        a, b, c, d = w - v[j], v[i] + v[k] * sign, v[j] + w, v[k] * sign - v[i]
    # sqrt, not hypot: the components of a unit quaternion cannot overflow
    mid = 2.0 * np.arctan2(np.sqrt(c * c + d * d), np.sqrt(a * a + b * b))
    half_sum, half_diff = np.arctan2(b, a), np.arctan2(d, c)
    at_zero, at_pi = np.abs(mid) <= _GIMBAL, np.abs(mid - np.pi) <= _GIMBAL
    first = half_sum - half_diff
    first[at_zero | at_pi] = 0.0
    third = half_sum + half_diff
    third[at_zero] = 2.0 * half_sum[at_zero]
    third[at_pi] = 2.0 * half_diff[at_pi]
    if not proper:
        third *= sign
        mid -= np.pi / 2
    angles = np.stack([third, mid, first], axis=-1)
    # into [-pi, pi] as scipy does it (pi stays pi)
    angles[angles < -np.pi] += 2.0 * np.pi
    angles[angles > np.pi] -= 2.0 * np.pi
    if degrees:
        angles *= 180.0 / np.pi
    return angles.reshape(*shape, 3)


def to_matrix(q: Array) -> Array:
    """(..., 4) -> rotation matrices (..., 3, 3)."""
    return rotmat.from_quat(normalize(np.asarray(q, dtype=np.float64)))


def from_matrix(m: Array) -> Array:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4), w >= 0."""
    return rotmat.to_quat(np.asarray(m, dtype=np.float64))
