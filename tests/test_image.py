"""motion.image: layout roles, encode/decode round trips, canvas placement."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from dmin.motion.bvh import read_bvh
from dmin.motion.canonical import Rigid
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


# ------------------------------------------------- motion.fast_image against the plain version


def _flip_signs(q, seed):
    """The same rotations with random signs (a clip that was never unrolled)."""
    s = np.random.default_rng(seed).choice([-1.0, 1.0], size=q.shape[:-1])
    return q * s[..., None]


@pytest.mark.parametrize("flip", [False, True])
def test_fast_rows_equal_make_window(walk, flip):
    """canonical_rows of the context frames (batched, as the service builds them) are
    make_window's context rows; key_rows in that frame are the rows it writes for those poses."""
    from dmin.motion.fast_image import canonical_rows, key_rows
    from dmin.motion.image import context_image

    m, layout = walk
    c = layout.context
    lrot = _flip_signs(m.lrot, 1) if flip else m.lrot
    wins, rs, ps = [], [], []
    for a, n in ((0, 30), (50, 1), (100, 90), (37, 12)):
        b = a + c + n
        wins.append(make_window(lrot[a : a + c], m.lpos[a : a + c], lrot[b : b + c], m.lpos[b : b + c], n, layout))
        rs.append(np.concatenate([lrot[a : a + c], lrot[b : b + c]]))
        ps.append(np.concatenate([m.lpos[a : a + c], m.lpos[b : b + c]]))
    r, p = np.stack(rs), np.stack(ps)
    g = fk(r, p, layout.parents)[1][:, :, layout.image_joints]
    rows, xf = canonical_rows(r, g, layout, c - 1)
    for k, w in enumerate(wins):
        np.testing.assert_allclose(rows[k], context_image(w, layout), atol=1e-5)
        np.testing.assert_allclose(xf.rot[k], w.xf.rot, atol=1e-12)
        np.testing.assert_allclose(xf.pos[k], w.xf.pos, atol=1e-9)
        one = canonical_rows(r[k], g[k], layout, c - 1)[0]
        np.testing.assert_array_equal(one, rows[k])
        # The first after-context frame as a key: the row make_window wrote for it.
        ref = w.canvas[w.gap[0] - 1, : 4 * layout.num_joints].reshape(-1, 4).astype(np.float64)
        key = key_rows(r[k, c : c + 1], g[k, c : c + 1], Rigid(w.xf.rot, w.xf.pos), ref)
        np.testing.assert_allclose(key[0], w.canvas[w.gap[1]], atol=1e-5)


@pytest.mark.parametrize("flip", [False, True])
def test_training_window_is_make_window_and_the_true_gap(walk, flip):
    """training.data.cut_window: the canvas, mask and reference positions of make_window; the
    target's gap rows the real frames encoded in that window's frame, their signs continuing
    from the last frame before the gap."""
    from dmin.motion.canonical import apply
    from dmin.training.data import cut_window

    m, layout = walk
    c = layout.context
    lrot = _flip_signs(m.lrot, 2) if flip else m.lrot
    gpos = fk(lrot, m.lpos, layout.parents)[1]
    for a, n in ((0, 30), (50, 1), (100, 90), (37, 12)):
        b = a + c + n
        w = make_window(lrot[a : a + c], m.lpos[a : a + c], lrot[b : b + c], m.lpos[b : b + c], n, layout)
        canvas, target, mask, ref_lpos = cut_window(lrot, m.lpos, gpos, a, n, layout)
        np.testing.assert_allclose(canvas, w.canvas, atol=1e-5)
        np.testing.assert_array_equal(mask, w.mask)
        np.testing.assert_allclose(ref_lpos, w.ref_lpos, atol=1e-9)
        lr, lp = apply(lrot[a:b], m.lpos[a:b], w.xf)
        s, e = w.gap
        np.testing.assert_allclose(target[s:e], encode(lr, lp, layout, ref=c - 1)[c:], atol=1e-5)
        np.testing.assert_array_equal(np.delete(target, np.s_[s:e], 0), np.delete(canvas, np.s_[s:e], 0))
