"""The canonical frame: root on the ground at the origin, facing +X; rigid; invertible."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from dmin.motion import quat
from dmin.motion.bvh import read_bvh
from dmin.motion.canonical import UP, apply, canonicalize, reference
from dmin.motion.kinematics import fk

FIXTURES = Path(__file__).parent / "fixtures" / "bandai"
WALK = FIXTURES / "dataset-2_walk_normal_010.bvh"
RUN = FIXTURES / "dataset-2_run_active_048.bvh"
TURN = FIXTURES / "dataset-2_walk-turn-left_exhausted_038.bvh"


def roles(m):
    return m.names.index("Hips"), (m.names.index("UpperLeg_L"), m.names.index("UpperLeg_R"))


def facing(gpos: np.ndarray, hips: tuple[int, int]) -> np.ndarray:
    f = np.cross(gpos[..., hips[0], :] - gpos[..., hips[1], :], UP)
    f[..., 1] = 0
    return f / np.linalg.norm(f, axis=-1, keepdims=True)


def random_window(seed: int, shape=(12,)):
    rng = np.random.default_rng(seed)
    parents = np.array([-1, 0, 1, 1, 2])  # 0 hierarchy root, 1 trajectory, 2/3 hips, 4 child
    lrot = quat.unroll(quat.normalize(rng.normal(size=(*shape, 5, 4))), axis=-3)
    lpos = np.broadcast_to(np.array([[0, 0, 0], [0, 90, 0], [0, -5, 10], [0, -5, -10], [0, -40, 0]], float), (*shape, 5, 3)).copy()
    lpos[..., 0, :] = rng.normal(scale=50, size=(*shape, 3))
    lpos[..., 1, :] += rng.normal(scale=5, size=(*shape, 3))
    return lrot, lpos, parents


@pytest.mark.parametrize("seed", range(5))
def test_reference_frame_is_canonical(seed):
    lrot, lpos, parents = random_window(seed)
    frame, root, hips = 4, 1, (2, 3)
    lrot_c, lpos_c, xf = canonicalize(lrot, lpos, parents, frame, root, hips)
    g0 = fk(lrot, lpos, parents)[1]
    g = fk(lrot_c, lpos_c, parents)[1]
    np.testing.assert_allclose(g[frame, root, [0, 2]], 0.0, atol=1e-9)
    np.testing.assert_allclose(g[frame, root, 1], g0[frame, root, 1], atol=1e-9)  # height kept
    np.testing.assert_allclose(facing(g[frame], hips), [1, 0, 0], atol=1e-9)
    # rigid, and a rotation about the up axis only: heights unchanged everywhere
    np.testing.assert_allclose(g[..., 1], g0[..., 1], atol=1e-9)
    d0 = np.linalg.norm(g0[:, :, None] - g0[:, None], axis=-1)
    np.testing.assert_allclose(np.linalg.norm(g[:, :, None] - g[:, None], axis=-1), d0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(xf.rot, axis=-1), 1.0)


@pytest.mark.parametrize("seed", range(3))
def test_inverse_round_trip(seed):
    lrot, lpos, parents = random_window(seed)
    lrot_c, lpos_c, xf = canonicalize(lrot, lpos, parents, 7, 1, (2, 3))
    lrot_b, lpos_b = apply(lrot_c, lpos_c, xf.inverse())
    np.testing.assert_allclose(lpos_b, lpos, atol=1e-9)
    np.testing.assert_allclose(np.abs(quat.dot(lrot_b, lrot)), 1.0, atol=1e-12)
    np.testing.assert_allclose(fk(lrot_b, lpos_b, parents)[1], fk(lrot, lpos, parents)[1], atol=1e-9)
    # canonicalising twice changes nothing
    lrot_2, lpos_2, _ = canonicalize(lrot_c, lpos_c, parents, 7, 1, (2, 3))
    np.testing.assert_allclose(fk(lrot_2, lpos_2, parents)[1], fk(lrot_c, lpos_c, parents)[1], atol=1e-9)


def test_batched_equals_single():
    lrot, lpos, parents = random_window(9, shape=(3, 10))
    lrot_c, lpos_c, xf = canonicalize(lrot, lpos, parents, 5, 1, (2, 3))
    assert xf.rot.shape == (3, 4) and xf.pos.shape == (3, 3)
    for b in range(3):
        r1, p1, x1 = canonicalize(lrot[b], lpos[b], parents, 5, 1, (2, 3))
        np.testing.assert_allclose(lrot_c[b], r1, atol=1e-12)
        np.testing.assert_allclose(lpos_c[b], p1, atol=1e-9)
        np.testing.assert_allclose(xf.rot[b], x1.rot, atol=1e-12)
    x = reference(lrot, lpos, parents, 5, 1, (2, 3))
    np.testing.assert_allclose(x.pos, xf.pos)


@pytest.mark.parametrize("path", [WALK, RUN], ids=lambda p: p.stem)
def test_bandai_walk_goes_plus_x(path):
    # The convention check on real data: forward = cross(left, up) with left = UpperLeg_L -
    # UpperLeg_R must be the way the character walks, so after canonicalisation the hips move +X.
    m = read_bvh(path)
    root, hips = roles(m)
    for frame in range(15, m.num_frames - 15, 10):
        lrot_c, lpos_c, _ = canonicalize(m.lrot, m.lpos, m.parents, frame, root, hips)
        g = fk(lrot_c, lpos_c, m.parents)[1]
        np.testing.assert_allclose(g[frame, root, [0, 2]], 0.0, atol=1e-6)
        v = g[frame + 10, root] - g[frame - 10, root]
        v[1] = 0
        assert v[0] / np.linalg.norm(v) > 0.85, (frame, v)


def test_bandai_turn_left_turns_towards_minus_z():
    # Facing +X with +Y up, the character's left is -Z: a left turn bends the path to -Z.
    m = read_bvh(TURN)
    root, hips = roles(m)
    lrot_c, lpos_c, _ = canonicalize(m.lrot, m.lpos, m.parents, 20, root, hips)
    g = fk(lrot_c, lpos_c, m.parents)[1]
    assert facing(g[20], hips)[0] > 0.999
    np.testing.assert_array_less(g[20, hips[0], 2], g[20, hips[1], 2])  # left hip at -Z
    assert g[-1, root, 2] < -20.0
