"""motion.image: layout roles, encode/decode round trips, canvas placement."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from dmin.motion.bvh import read_bvh
from dmin.motion.image import Layout, LayoutError, decode, encode, make_window, place, read_transition
from dmin.motion.kinematics import fk

FIX = Path(__file__).parent / "fixtures" / "bandai"


@pytest.fixture(scope="module")
def walk():
    m = read_bvh(FIX / "dataset-2_walk_normal_010.bvh")
    return m, Layout.from_skeleton(m.names, m.parents, m.offsets)


def test_layout_roles(walk):
    m, layout = walk
    assert m.names[layout.root] == "Hips"  # joint_Root never moves; Hips carries the trajectory
    assert [m.names[j] for j in layout.hips] == ["UpperLeg_L", "UpperLeg_R"]
    assert [m.names[j] for j in layout.feet] == ["Foot_L", "Toes_L", "Foot_R", "Toes_R"]
    assert layout.width == 4 * 22 + 3 + 24
    assert Layout.from_json(layout.to_json()) == layout


def test_layout_missing_role():
    with pytest.raises(LayoutError, match="hip_l"):
        Layout.from_skeleton(["a", "b"], [-1, 0], np.zeros((2, 3)))


def test_encode_decode_round_trip(walk):
    m, layout = walk
    lrot, lpos = m.lrot[:40], m.lpos[:40]
    img = encode(lrot, lpos, layout)
    r, p, legs = decode(img, layout, lpos[0])
    _, g0 = fk(lrot, lpos, m.parents)
    _, g1 = fk(r, p, m.parents)
    assert np.abs(g1 - g0).max() < 1e-3
    assert np.abs(legs - g0[:, layout.leg_joints]).max() < 1e-3
    np.testing.assert_allclose(np.linalg.norm(r, axis=-1), 1.0, atol=1e-6)


def test_encode_batched_equals_single(walk):
    m, layout = walk
    a = encode(m.lrot[:20], m.lpos[:20], layout, ref=9)
    b = encode(np.stack([m.lrot[:20], m.lrot[20:40]]), np.stack([m.lpos[:20], m.lpos[20:40]]), layout, ref=9)
    np.testing.assert_allclose(b[0], a, atol=1e-6)


def test_encode_reference_hemisphere(walk):
    m, layout = walk
    img = encode(-m.lrot[:20], m.lpos[:20], layout, ref=9)
    q = img[9, : 4 * 22].reshape(22, 4)
    assert (q[:, 0] >= 0).all()


@pytest.mark.parametrize("n", [1, 5, 30, 90])
def test_place_layout(n):
    d = 7
    before = np.arange(10 * d, dtype=np.float32).reshape(10, d)
    after = -np.arange(10 * d, dtype=np.float32).reshape(10, d) - 1
    canvas, mask, (s, e) = place(before, after, n, 112)
    assert e - s == n and mask[:, 0].sum() == n and mask[:, 1].sum() == 20
    np.testing.assert_array_equal(canvas[s - 10 : s], before)
    np.testing.assert_array_equal(canvas[e : e + 10], after)
    assert (canvas[: s - 10] == before[0]).all() and (canvas[e + 10 :] == after[-1]).all()
    assert abs((s - 10) - (112 - (e + 10))) <= 1  # centred


def test_place_refuses_oversized_gap():
    with pytest.raises(ValueError):
        place(np.zeros((10, 3)), np.zeros((10, 3)), 93, 112)


def test_window_with_ground_truth_reproduces_clip(walk):
    """Filling the canvas gap with the true frames and reading it back gives the clip's frames."""
    m, layout = walk
    n = 30
    w = make_window(m.lrot[:10], m.lpos[:10], m.lrot[10 + n : 20 + n], m.lpos[10 + n : 20 + n], n, layout)
    from dmin.motion.canonical import apply

    lr, lp = apply(m.lrot[: 20 + n], m.lpos[: 20 + n], w.xf)
    img = encode(lr, lp, layout, ref=9)
    out = w.canvas.copy()
    s, e = w.gap
    out[s:e] = img[10 : 10 + n]
    r, p, legs = read_transition(w, out, layout)
    _, g_true = fk(m.lrot[10 : 10 + n], m.lpos[10 : 10 + n], m.parents)
    _, g = fk(r, p, m.parents)
    assert np.abs(g - g_true).max() < 1e-2
    assert np.abs(legs - g_true[:, layout.leg_joints]).max() < 1e-2
