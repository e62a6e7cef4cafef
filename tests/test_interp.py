"""motion.interp.hermite: the generator's Hermite base in numpy (its formula against the graph's
is in tests/test_model.py)."""

from __future__ import annotations

import numpy as np
from dmin.motion import quat
from dmin.motion.interp import fill, hermite


def _edges(rng: np.random.Generator, j: int = 5) -> tuple[np.ndarray, np.ndarray]:
    r = quat.normalize(rng.normal(size=(4, j, 4)))
    return r, rng.normal(size=(4, j, 3))


def test_zero_tangent_frames_is_the_interpolation() -> None:
    r, p = _edges(np.random.default_rng(0))
    hr, hp = hermite((r, p), 7, 0.0)
    fr, fp = fill((r[1], p[1]), (r[2], p[2]), 7)
    np.testing.assert_array_equal(hr, fr)
    np.testing.assert_array_equal(hp, fp)


def test_steady_motion_is_kept_and_signs_do_not_matter() -> None:
    """Positions moving at one velocity across the gap come out on that line; quaternion signs
    of the edge frames change nothing."""
    rng = np.random.default_rng(1)
    n = 9
    v = rng.normal(size=(3, 3))
    t = np.array([-1.0, 0.0, n + 1.0, n + 2.0])[:, None, None]
    p = t * v[None]
    r = quat.normalize(rng.normal(size=(4, 3, 4)))
    _, hp = hermite((r, p), n, 30.0)
    np.testing.assert_allclose(hp, np.arange(1, n + 1)[:, None, None] * v[None], atol=1e-12)
    flipped = r * np.array([1.0, -1.0, 1.0, -1.0])[:, None, None]
    a, _ = hermite((r, p), n, 30.0)
    b, _ = hermite((flipped, p), n, 30.0)
    np.testing.assert_allclose(np.abs(quat.dot(a, b)), 1.0, atol=1e-12)


def test_the_keys_velocity_carries_into_the_gap() -> None:
    """A context that moves toward the gap and stops at the key keeps moving past it before the
    curve turns back: the linear fill would not leave the key along the context's velocity."""
    n = 20
    p = np.zeros((4, 1, 3))
    p[0, 0, 0] = -1.0  # moving +x by 1 per frame into the first key
    r = np.tile(quat.eye((1,)), (4, 1, 1))
    _, hp = hermite((r, p), n, 30.0)
    assert hp[0, 0, 0] > 0.5 and np.allclose(fill((r[1], p[1]), (r[2], p[2]), n)[1], 0.0)
