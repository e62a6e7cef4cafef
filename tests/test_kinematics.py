"""Forward kinematics against hand-computed values; batched against single; fk/ik inverses."""

from __future__ import annotations

import numpy as np
from dmin.motion import quat
from dmin.motion.bvh import parse_bvh
from dmin.motion.kinematics import children_of, fk, fk_rot, ik_rot

PARENTS = np.array([-1, 0, 1])
OFFSETS = np.array([[1.0, 2.0, 3.0], [0.0, 10.0, 0.0], [0.0, 10.0, 0.0]])

TINY = """HIERARCHY
ROOT root
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT mid
  {
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT tip
    {
      OFFSET 0 10 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      End Site
      {
        OFFSET 0 5 0
      }
    }
  }
}
MOTION
Frames: 4
Frame Time: 0.1
1 2 3 0 0 0 0 0 0 0 0 0
1 2 3 90 0 0 0 90 0 0 0 0
0 0 0 0 0 0 0 0 90 0 0 0
5 0 0 0 0 180 90 0 0 0 0 0
"""


def test_fk_hand_computed_quaternions():
    rz = quat.from_angle_axis(np.pi / 2, np.array([0.0, 0, 1]))
    rx = quat.from_angle_axis(np.pi / 2, np.array([1.0, 0, 0]))
    lrot = np.stack([rz, rx, quat.eye()])
    grot, gpos = fk(lrot, OFFSETS, PARENTS)
    # Rz(90) takes (0,10,0) to (-10,0,0); Rz(90) Rx(90) takes (0,10,0) to (0,0,10).
    np.testing.assert_allclose(gpos, [[1, 2, 3], [-9, 2, 3], [-9, 2, 13]], atol=1e-12)
    np.testing.assert_allclose(np.abs(quat.dot(grot[2], quat.mul(rz, rx))), 1.0)


def test_fk_from_bvh_hand_computed():
    m = parse_bvh(TINY)
    g = fk(m.lrot, m.lpos, m.parents)[1]
    np.testing.assert_allclose(g[0], [[1, 2, 3], [1, 12, 3], [1, 22, 3]], atol=1e-9)
    np.testing.assert_allclose(g[1], [[1, 2, 3], [-9, 2, 3], [-9, 2, 13]], atol=1e-9)
    # mid Y rotation 90 does not move the tip (it spins about the bone).
    np.testing.assert_allclose(g[2], [[0, 0, 0], [0, 10, 0], [0, 20, 0]], atol=1e-9)
    # root Ry(180) (Z = X = 0), mid Rz(90): Rz(90) (0,10,0) = (-10,0,0), Ry(180) (-10,0,0) = (10,0,0).
    np.testing.assert_allclose(g[3], [[5, 0, 0], [5, 10, 0], [15, 10, 0]], atol=1e-9)


def test_fk_batched_equals_single():
    rng = np.random.default_rng(0)
    lrot = quat.normalize(rng.normal(size=(3, 7, 3, 4)))
    lpos = rng.normal(size=(3, 7, 3, 3))
    grot, gpos = fk(lrot, lpos, PARENTS)
    assert grot.shape == (3, 7, 3, 4) and gpos.shape == (3, 7, 3, 3)
    for i in range(3):
        for f in range(7):
            r1, p1 = fk(lrot[i, f], lpos[i, f], PARENTS)
            np.testing.assert_allclose(grot[i, f], r1)
            np.testing.assert_allclose(gpos[i, f], p1)
    np.testing.assert_allclose(fk_rot(lrot, PARENTS), grot)


def test_fk_against_matrices():
    rng = np.random.default_rng(1)
    lrot = quat.normalize(rng.normal(size=(5, 3, 4)))
    _, gpos = fk(lrot, np.broadcast_to(OFFSETS, (5, 3, 3)), PARENTS)
    r = quat.to_matrix(lrot)
    p1 = OFFSETS[0] + 0 * r[:, 0, 0, :1]
    g01 = r[:, 0] @ r[:, 1]
    p_mid = p1 + np.einsum("nij,j->ni", r[:, 0], OFFSETS[1])
    p_tip = p_mid + np.einsum("nij,j->ni", g01, OFFSETS[2])
    np.testing.assert_allclose(gpos[:, 1], p_mid, atol=1e-12)
    np.testing.assert_allclose(gpos[:, 2], p_tip, atol=1e-12)


def test_ik_rot_inverts_fk_rot():
    rng = np.random.default_rng(2)
    parents = np.array([-1, 0, 1, 1, 0, 4])
    lrot = quat.normalize(rng.normal(size=(9, 6, 4)))
    back = ik_rot(fk_rot(lrot, parents), parents)
    np.testing.assert_allclose(np.abs(quat.dot(back, lrot)), 1.0, atol=1e-12)
    assert children_of(parents, 1) == [2, 3] and children_of(parents, 5) == []


def test_ancestors_and_subsets() -> None:
    from dmin.motion.kinematics import ancestors, subset_parents, with_ancestors

    parents = [-1, 0, 1, 1, 3, 0]
    assert ancestors(parents, 4) == [4, 3, 1, 0]
    keep = with_ancestors(parents, [4, 5])
    assert keep == [0, 1, 3, 4, 5]
    assert list(subset_parents(parents, keep)) == [-1, 0, 1, 2, 0]
