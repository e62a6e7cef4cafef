"""Interpolation between key frames: the Interp baseline, the service's slerp method, keys.

SLERP of local rotations (w, x, y, z) and LERP of local positions. :func:`interpolate_keys` is
the one formula; :func:`fill` the n evenly spaced frames between two key poses; :func:`interp`
the same for the gap of a window (the benchmark's method signature); :func:`hermite` the
generator's own base, which keeps the velocities at the keys.
"""

from __future__ import annotations

import numpy as np
from dmin.motion import fast_rig, jit, quat

Array = np.ndarray
Pose = tuple[Array, Array]  # local rotations (..., J, 4), local positions (..., J, 3)


def check_gap(num_frames: int, gap: slice) -> tuple[int, int]:
    s, e = gap.start, gap.stop
    if s is None or e is None or not (1 <= s < e < num_frames):
        raise ValueError(f"gap {gap} needs a frame before and after it inside {num_frames} frames")
    return s, e


def interp_weights(n: int) -> Array:
    """Blend weights of the n gap frames between key A (t=0, last before) and key B (t=1, first
    after): (n,) = (1..n) / (n + 1), so that the filled frames are evenly spaced in time."""
    return np.arange(1, n + 1, dtype=np.float64) / (n + 1)


def interpolate_keys(key0: Pose, key1: Pose, u: Array) -> Pose:
    """Local transforms between two key poses at ``u`` (F,) in [0, 1]: rotations by SLERP,
    positions by LERP. Keys ((..., J, 4), (..., J, 3)) broadcast against a frame axis before J:
    (J, ...) keys give (F, J, ...); (F, J, ...) keys one u per frame; (B, 1, J, ...) keys
    (B, F, J, ...)."""
    if jit.ENABLED:
        r0, p0, r1, p1 = (np.asarray(a) for a in (*key0, *key1))
        if r0.ndim == p0.ndim == 2 and r0.shape == r1.shape and p0.shape == p1.shape:  # (J, 4), (J, 3) keys
            return fast_rig.interpolate_keys(*(np.ascontiguousarray(a, dtype=np.float64) for a in (r0, p0, r1, p1)),
                                             np.ascontiguousarray(u, dtype=np.float64).reshape(-1))  # fmt: skip
    t = np.asarray(u, dtype=np.float64)[:, None, None]
    return quat.slerp(key0[0], key1[0], t), quat.lerp(key0[1], key1[1], t)


def fill(key0: Pose, key1: Pose, n: int) -> Pose:
    """The n frames evenly spaced between two key poses (:func:`interp_weights`): keys
    ((..., J, 4), (..., J, 3)) -> (n, J, 4), (n, J, 3) for (J, ...) keys, (B, n, J, ...) for
    (B, 1, J, ...) keys. Rotations sit in key0's hemisphere, sign-continuous with the context."""
    r, p = interpolate_keys(key0, key1, interp_weights(n))
    return quat.align(r, key0[0]), p


def hermite(edges: Pose, n: int, k: float) -> Pose:
    """The n frames between two key poses on the cubic Hermite whose end tangents are the
    velocities at the keys: the generator's base (``GeneratorConfig.tangent_frames``, in the
    graph), here in the clip's frame, which changes nothing: the curve is affine in the rows.

    edges: ((4, J, 4), (4, J, 3)) the frame before the first key, the first key (the last frame
    before the gap), the second key (the first after it) and the frame after it. Each
    tangent's departure from the chord is scaled by min(1, k / (n + 1)); quaternions are taken
    componentwise in the hemisphere of their neighbour (the first key's side first) and
    normalised. k <= 0: :func:`fill` of the two keys. -> (n, J, 4), (n, J, 3)."""
    r, p = (np.asarray(a, dtype=np.float64) for a in edges)
    if k <= 0:
        return fill((r[1], p[1]), (r[2], p[2]), n)
    r = r.copy()
    r[0] = quat.align(r[0], r[1])
    r[2] = quat.align(r[2], r[1])
    r[3] = quat.align(r[3], r[2])
    span = n + 1.0
    s = interp_weights(n)[:, None, None]
    u = 1.0 - s

    def curve(x: Array) -> Array:
        chord = (x[2] - x[1]) / span
        lift = min(1.0, k / span) * span * (s * u * u * (x[1] - x[0] - chord) - s * s * u * (x[3] - x[2] - chord))
        return x[1] + (x[2] - x[1]) * s + lift

    return quat.normalize(curve(r)), curve(p)


def interp(lrot: Array, lpos: Array, gap: slice) -> Pose:
    """:func:`fill` between the last frame before the gap and the first frame after it.

    All local positions are lerped: only joints whose position channels move (the trajectory
    joint) change, the others are constant offsets and stay put.

    lrot (B, F, J, 4), lpos (B, F, J, 3), gap -> lrot (B, n, J, 4), lpos (B, n, J, 3).
    """
    s, e = check_gap(lrot.shape[-3], gap)
    key0 = (lrot[..., s - 1 : s, :, :].astype(np.float64), lpos[..., s - 1 : s, :, :].astype(np.float64))
    key1 = (lrot[..., e : e + 1, :, :].astype(np.float64), lpos[..., e : e + 1, :, :].astype(np.float64))
    return fill(key0, key1, e - s)
