"""Euler angles to and from quaternions, one loop over rotations: a speed trick for
:func:`dmin.motion.quat.to_euler` and :func:`dmin.motion.quat.from_euler`.

Every BVH frame read and written goes through them, a few hundred rotations at a time, where
numpy's and scipy's per-call costs dominate. :func:`to_euler` follows scipy's algorithm for a
sequence of three different axes (Bernardes and Viollet's, as ``Rotation.as_euler``: the
same ranges, the same answer at gimbal lock, where the last angle is zero); :func:`from_euler`
composes single-axis quaternions as ``quat.from_euler`` does. Compiled by :mod:`dmin.motion.jit`;
``quat`` calls them when the kernels are on (tests/test_quat.py compares both ways).
Quaternions (w, x, y, z); axes 0, 1, 2 for X, Y, Z.
"""

from __future__ import annotations

import numpy as np

Array = np.ndarray

_GIMBAL = 1e-7  # scipy's: a middle angle this close to 0 or pi leaves the other two open


def to_euler(q: Array, axes: Array, degrees: bool, out: Array) -> None:
    """q (N, 4) -> intrinsic angles (N, 3) in ``out`` about ``axes`` (3,), three different
    axes, first applied first."""
    # scipy reads an intrinsic sequence as the extrinsic one reversed
    i, j, k = axes[2], axes[1], axes[0]
    sign = (i - j) * (j - k) * (k - i) // 2
    scale = 180.0 / np.pi if degrees else 1.0
    for n in range(q.shape[0]):
        w, x, y, z = q[n, 0], q[n, 1], q[n, 2], q[n, 3]
        norm = np.sqrt(w * w + x * x + y * y + z * z)
        v = (x / norm, y / norm, z / norm)
        w = w / norm
        a = w - v[j]
        b = v[i] + v[k] * sign
        c = v[j] + w
        d = v[k] * sign - v[i]
        mid = 2.0 * np.arctan2(np.hypot(c, d), np.hypot(a, b))
        half_sum = np.arctan2(b, a)
        half_diff = np.arctan2(d, c)
        if abs(mid) <= _GIMBAL:
            first, third = 0.0, 2.0 * half_sum
        elif abs(mid - np.pi) <= _GIMBAL:
            first, third = 0.0, 2.0 * half_diff
        else:
            first, third = half_sum - half_diff, half_sum + half_diff
        angles = (third * sign, mid - np.pi / 2, first)
        for t in range(3):
            x = angles[t]  # into [-pi, pi] as scipy does it (pi stays pi)
            if x < -np.pi:
                x += 2.0 * np.pi
            elif x > np.pi:
                x -= 2.0 * np.pi
            out[n, t] = x * scale


def from_euler(angles: Array, axes: Array, degrees: bool, out: Array) -> None:
    """Intrinsic angles (N, A) about ``axes`` (A,), 1 to 3 of them -> q (N, 4) in ``out``."""
    f = np.pi / 360.0 if degrees else 0.5
    for n in range(angles.shape[0]):
        w, x, y, z = 1.0, 0.0, 0.0, 0.0
        for t in range(axes.shape[0]):
            half = angles[n, t] * f
            s = np.sin(half)
            # as quat.from_euler: the cosine from the sine where it is non-negative
            c = np.sqrt((1.0 - s) * (1.0 + s)) if abs(half) <= np.pi / 2 else np.cos(half)
            ax = axes[t]
            if t == 0:
                w, x, y, z = c, s if ax == 0 else 0.0, s if ax == 1 else 0.0, s if ax == 2 else 0.0
            elif ax == 0:
                w, x, y, z = w * c - x * s, w * s + x * c, y * c + z * s, z * c - y * s
            elif ax == 1:
                w, x, y, z = w * c - y * s, x * c - z * s, w * s + y * c, x * s + z * c
            else:
                w, x, y, z = w * c - z * s, x * c + y * s, y * c - x * s, w * s + z * c
        out[n, 0], out[n, 1], out[n, 2], out[n, 3] = w, x, y, z


JIT = ("to_euler", "from_euler")


def warm() -> None:
    """Call each kernel once, compiling or loading it."""
    q = np.array([[1.0, 0.0, 0.0, 0.0]])
    axes = np.array([2, 0, 1], dtype=np.int64)
    to_euler(q, axes, True, np.empty((1, 3)))
    from_euler(np.zeros((1, 3)), axes, True, np.empty((1, 4)))
