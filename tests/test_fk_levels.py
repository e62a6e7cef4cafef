"""motion.fk_levels: the depth-level matrix FK equals the joint-loop quaternion FK of
motion.kinematics (world quaternions compared with w >= 0, the form fk_levels returns)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from dmin.motion import fk_levels, kinematics, quat
from dmin.motion.bvh import read_bvh

ROOT = Path(__file__).resolve().parent.parent


def test_equals_the_plain_fk_on_real_and_random_skeletons(compiled: bool) -> None:
    """Both ways fk runs: the level loop on matrices, and the compiled kernel (motion.fast_rig.fk)."""
    for path in ("service/examples/walk.bvh", "tests/fixtures/cmu/salsa_01_cut.bvh", "tests/fixtures/reactidle/001_acted_cut.bvh"):
        m = read_bvh(ROOT / path)
        g0, p0 = kinematics.fk(m.lrot, m.lpos, m.parents)
        g1, p1 = fk_levels.fk(m.lrot, m.lpos, m.parents)
        np.testing.assert_allclose(g1, quat.abs(g0), atol=1e-10)
        np.testing.assert_allclose(p1, p0, atol=1e-9)
        np.testing.assert_allclose(fk_levels.fk_rot(m.lrot, m.parents), quat.abs(kinematics.fk_rot(m.lrot, m.parents)), atol=1e-10)
        assert np.all(g1[..., 0] >= 0.0)
    rng = np.random.default_rng(0)
    for _ in range(5):
        j = int(rng.integers(1, 40))
        parents = np.array([-1] + [int(rng.integers(0, k)) for k in range(1, j)])
        lrot = quat.normalize(rng.normal(size=(2, 3, j, 4)))  # batch axes first
        lpos = rng.normal(size=(2, 3, j, 3))
        g0, p0 = kinematics.fk(lrot, lpos, parents)
        g1, p1 = fk_levels.fk(lrot, lpos, parents)
        np.testing.assert_allclose(g1, quat.abs(g0), atol=1e-10)
        np.testing.assert_allclose(p1, p0, atol=1e-12)


def test_levels_group_joints_by_depth() -> None:
    lv = fk_levels.levels([-1, 0, 0, 1, 3, 2])
    assert [list(i) for i, _ in lv] == [[1, 2], [3, 5], [4]]
    assert [list(p) for _, p in lv] == [[0, 0], [1, 2], [3]]


def test_matrices_are_the_rotations_of_the_quaternions() -> None:
    m = read_bvh(ROOT / "service/examples/walk.bvh")
    gm, p = fk_levels.fk_matrices(m.lrot[:5], m.lpos[:5], m.parents)
    g, p0 = kinematics.fk(m.lrot[:5], m.lpos[:5], m.parents)
    v = np.array([0.3, -1.0, 2.0])
    np.testing.assert_allclose(gm @ v, quat.mul_vec(g, v), atol=1e-10)
    np.testing.assert_allclose(p, p0, atol=1e-9)


def test_joint_positions_through_the_ancestors_only(compiled: bool) -> None:
    m = read_bvh(ROOT / "tests/fixtures/cmu/salsa_01_cut.bvh")
    _, p0 = kinematics.fk(m.lrot[:7], m.lpos[:7], m.parents)
    joints = [m.num_joints - 1, 3, 0]
    np.testing.assert_allclose(fk_levels.joint_positions(m.lrot[:7], m.lpos[:7], m.parents, joints), p0[:, joints], atol=1e-9)
