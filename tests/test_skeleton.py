"""motion.skeleton.leg_length: values, batching, and the callers' reading of it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from dmin.ik.contacts import LEG_LENGTH
from dmin.motion.bvh import read_bvh
from dmin.motion.image import Layout
from dmin.motion.kinematics import fk
from dmin.motion.skeleton import leg_length

WALK = Path(__file__).parent / "fixtures" / "bandai" / "dataset-2_walk_normal_010.bvh"


def test_leg_length_values_and_batching():
    bones = np.array([[[3.0, 4.0, 0.0], [0.0, 0.0, 2.0]], [[0.0, 6.0, 8.0], [1.0, 0.0, 0.0]]])  # (2, 2, 3)
    assert leg_length(bones) == pytest.approx(((5 + 2) + (10 + 1)) / 2)
    batch = np.stack([bones, 2 * bones, 0.5 * bones])  # (3, 2, 2, 3)
    np.testing.assert_allclose(leg_length(batch), [9.0, 18.0, 4.5])
    assert leg_length(batch[None]).shape == (1, 3)


def test_leg_length_of_offsets_is_that_of_world_positions():
    """Local offsets of the knees and feet, or differences of FK positions: the same length
    (Bandai's, which the IK's thresholds are given for)."""
    m = read_bvh(WALK)
    layout = Layout.from_skeleton(m.names, m.parents, m.offsets)
    chains = np.asarray(layout.legs)
    local = leg_length(m.lpos[:, chains[:, 1:3]])  # (F,)
    g = fk(m.lrot, m.lpos, m.parents)[1]
    world = leg_length(np.stack([g[:, chains[:, 1]] - g[:, chains[:, 0]], g[:, chains[:, 2]] - g[:, chains[:, 1]]], axis=-2))
    np.testing.assert_allclose(world, local, atol=1e-9)
    assert local.mean() == pytest.approx(LEG_LENGTH, abs=0.01)
