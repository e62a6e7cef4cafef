"""Training-data plumbing for several sources: present masks in windows and losses, source
weighting, and the augmentations (mirroring, speed, heading jitter), on the committed fixtures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from dmin.motion import jit, quat
from dmin.motion.bvh import read_bvh
from dmin.motion.canonical import canonicalize
from dmin.motion.image import Layout
from dmin.motion.kinematics import fk
from dmin.training.augment import Mirror, mirror_pairs, resample, span, speed_window
from dmin.training.data import Augment, WindowSampler, column_mask, cut_window

FIX = Path(__file__).parent / "fixtures" / "bandai"


@pytest.fixture(scope="module")
def clips():
    ms = [read_bvh(p) for p in sorted(FIX.glob("*.bvh"))]
    m = ms[2]  # the 240-frame walk
    layout = Layout.from_skeleton(m.names, m.parents, m.offsets)
    lrot = np.concatenate([x.lrot for x in ms]).astype(np.float32)
    lpos = np.concatenate([x.lpos for x in ms]).astype(np.float32)
    lens = np.array([x.num_frames for x in ms])
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]])
    return layout, lrot, lpos, starts, lens, ms


def _window(lrot, lpos, n, layout, yaw=0.0):
    """The training window of gap n over all the frames given."""
    return cut_window(lrot, lpos, fk(lrot, lpos, layout.parents)[1], 0, n, layout, yaw)


def _same_rotation(a, b, atol=1e-6):
    np.testing.assert_allclose(np.abs(quat.dot(a, b)), 1.0, atol=atol)


def test_mirror_pairs_and_reflections(clips):
    layout, lrot, *_ = clips
    names = layout.names
    swap = mirror_pairs(names, layout.parents)
    assert names[swap[names.index("Hand_L")]] == "Hand_R" and names[swap[names.index("Toes_R")]] == "Toes_L"
    assert swap[names.index("Spine")] == names.index("Spine")
    assert mirror_pairs(["hips", "thigh.L", "thigh.R"], [-1, 0, 0]).tolist() == [0, 2, 1]
    assert mirror_pairs(["Hips", "LeftUpLeg", "RightUpLeg"], [-1, 0, 0]).tolist() == [0, 2, 1]
    with pytest.raises(ValueError, match="hierarchy"):
        mirror_pairs(["a", "x_L", "b", "x_R"], [-1, 0, 0, 1])


def test_mirror_is_the_reflected_motion_on_the_model_skeleton(clips):
    layout, lrot, lpos, _, _, ms = clips
    mi = Mirror.fit(layout.names, layout.parents, np.asarray(layout.offsets), lrot, layout.root)
    m = ms[2]  # the 240-frame walk
    g = fk(m.lrot, m.lpos, m.parents)[1]
    q, p, gm = mi.apply(m.lrot, m.lpos, g)
    # Exact: FK of the mirrored frames is the world reflected (z -> -z) with sides swapped.
    np.testing.assert_allclose(fk(q, p, m.parents)[1], gm, atol=1e-9)
    np.testing.assert_allclose(gm[..., 2], -g[:, mi.swap, 2], atol=1e-9)
    # On the model's own skeleton: every bone keeps its partner's length and direction.
    bones = [j for j in range(len(m.names)) if j not in (0, layout.root)]
    np.testing.assert_allclose(p[:, bones], m.lpos[:, bones], atol=0.05)
    # Twice is the identity (a quaternion may come back as -q: the same rotation).
    q2, p2, _ = mi.apply(q, p)
    _same_rotation(q2, m.lrot)
    np.testing.assert_allclose(p2, m.lpos, atol=1e-9)
    # Sign continuity survives.
    assert (quat.dot(q[1:], q[:-1]) > 0).all()


def test_mirror_commutes_with_canonicalisation(clips):
    """Mirroring the raw window = mirroring the canonical window across its sagittal plane
    (the canonical lateral axis is Z): left-leg columns are the right leg's with z negated."""
    layout, lrot, lpos, _, _, ms = clips
    mi = Mirror.fit(layout.names, layout.parents, np.asarray(layout.offsets), lrot, layout.root)
    m = ms[2]  # the 240-frame walk
    n, c = 17, layout.context
    w = slice(30, 30 + 2 * c + n)
    q, p, _ = mi.apply(m.lrot[w], m.lpos[w])
    img = _window(m.lrot[w], m.lpos[w], n, layout)[1]
    img_m = _window(q, p, n, layout)[1]
    J = layout.num_joints
    legs = img[:, 4 * J + 3 :].reshape(len(img), 8, 3)
    legs_m = img_m[:, 4 * J + 3 :].reshape(len(img), 8, 3)
    np.testing.assert_allclose(legs_m[:, :4], legs[:, 4:] * [1, 1, -1], atol=1e-3)
    np.testing.assert_allclose(legs_m[:, 4:], legs[:, :4] * [1, 1, -1], atol=1e-3)
    root, root_m = img[:, 4 * J : 4 * J + 3], img_m[:, 4 * J : 4 * J + 3]
    np.testing.assert_allclose(root_m, root * [1, 1, -1], atol=1e-3)


def test_speed_resampling(clips):
    layout, *_, ms = clips
    m = ms[2]  # the 240-frame walk
    r, p = resample(m.lrot, m.lpos, np.array([0.0, 2.0, 2.5]))
    np.testing.assert_array_equal(r[:2], m.lrot[[0, 2]])
    _same_rotation(r[2], quat.slerp(m.lrot[2], m.lrot[3], 0.5))
    np.testing.assert_allclose(p[2], (m.lpos[2] + m.lpos[3]) / 2)
    assert span(30, 1.0) == 30 and span(30, 1.2) == 36 and span(30, 0.8) == 25
    r, p, g = speed_window(m.lrot, m.lpos, m.parents, 30, 1.2)
    assert r.shape == (30, 22, 4) and g.shape == (30, 22, 3)
    np.testing.assert_allclose(g, fk(r, p, m.parents)[1])
    # Faster playback covers more ground in the same number of frames.
    hips = layout.root
    slow = speed_window(m.lrot, m.lpos, m.parents, 30, 0.8)[2]
    d = lambda x: np.linalg.norm(x[-1, hips, [0, 2]] - x[0, hips, [0, 2]])  # noqa: E731
    assert d(g) > d(slow) * 1.3


def test_speed_window_compiled_equals_numpy(clips, kernels: None) -> None:
    """Training enables the compiled kernels (dmin.motion.jit): the speed augmentation's
    resampling and FK give the numpy windows to float precision."""
    m = clips[-1][2]
    for speed in (0.8, 1.0, 1.25):
        jit.ENABLED = False
        want = speed_window(m.lrot, m.lpos, m.parents, 40, speed)
        jit.ENABLED = True
        got = speed_window(m.lrot, m.lpos, m.parents, 40, speed)
        for a, b in zip(got, want, strict=True):
            np.testing.assert_allclose(a, b, atol=1e-9)


def test_root_yaw_before_canonicalisation_changes_nothing(clips):
    """Why the yaw augmentation is a jitter after canonicalisation: a turn of the whole clip is
    removed by it exactly."""
    layout, *_, ms = clips
    m = ms[2]  # the 240-frame walk
    w = slice(40, 40 + 2 * layout.context + 15)
    lr, lp = m.lrot[w].copy(), m.lpos[w].copy()
    rot = quat.from_angle_axis(np.array(0.4), np.array([0.0, 1.0, 0.0]))
    lr2, lp2 = lr.copy(), lp.copy()
    lr2[:, 0] = quat.mul(rot, lr2[:, 0])
    lp2[:, 0] = quat.mul_vec(rot, lp2[:, 0])
    a = _window(lr, lp, 15, layout)[1]
    b = _window(lr2, lp2, 15, layout)[1]
    np.testing.assert_allclose(a, b, atol=1e-3)
    # The jitter: positions turn about the up axis by the angle, heights stay.
    c0 = _window(lr, lp, 15, layout)[1]
    c1 = _window(lr, lp, 15, layout, yaw=0.1)[1]
    J = layout.num_joints
    np.testing.assert_allclose(c1[:, 4 * J + 4 :: 3], c0[:, 4 * J + 4 :: 3], atol=1e-4)
    assert np.abs(c1[:, 4 * J + 3 :] - c0[:, 4 * J + 3 :]).max() > 1.0


def test_canonicalize_removes_yaw_exactly(clips):
    layout, *_, ms = clips
    m = ms[2]  # the 240-frame walk
    lr, lp = m.lrot[:20], m.lpos[:20]
    a = canonicalize(lr, lp, m.parents, 9, layout.root, layout.hips)[0]
    rot = quat.from_angle_axis(np.array(1.0), np.array([0.0, 1.0, 0.0]))
    lr2 = lr.copy()
    lr2[:, 0] = quat.mul(rot, lr2[:, 0])
    b = canonicalize(lr2, lp, m.parents, 9, layout.root, layout.hips)[0]
    _same_rotation(a, b)


def _sampler(clips, **kw):
    layout, lrot, lpos, starts, lens, _ = clips
    return WindowSampler(lrot, lpos, starts, lens, layout, seed=1, **kw)


def test_sampler_without_options_is_the_old_sampler(clips):
    a = _sampler(clips).sample(6)
    b = _sampler(clips, augment=Augment()).sample(6)
    np.testing.assert_array_equal(a.target, b.target)
    assert a.present.shape == (6, 22) and (a.present == 1).all() and (a.cols == 1).all()


def test_sampler_present_and_columns(clips):
    layout = clips[0]
    present = np.ones((4, 22), dtype=bool)
    toes = [layout.names.index("Toes_L"), layout.names.index("Toes_R")]
    present[:, toes] = False
    b = _sampler(clips, present=present).sample(5)
    assert (b.present[:, toes] == 0).all() and b.present.sum() == 5 * 20
    cols = column_mask(present[:1], layout)[0]
    J = layout.num_joints
    assert cols.shape == (layout.width,) and cols[: 4 * J].sum() == 4 * 20 and cols[4 * J : 4 * J + 3].all()
    # Toes are the 4th and 8th leg joints.
    legs = cols[4 * J + 3 :].reshape(8, 3)
    assert not legs[[3, 7]].any() and legs[[0, 1, 2, 4, 5, 6]].all()


def test_source_weights(clips):
    # Clip 3 alone as source 1 with weight 0.9 against the other three as source 0.
    layout = clips[0]
    s = _sampler(clips, source=np.array([0, 0, 0, 1]), source_weights=np.array([0.1, 0.9]))
    picks = np.array([s._pick(2 * layout.context + 1)[0] for _ in range(2000)])
    # Clip 3 (19 frames) cannot hold 21 frames: its source has no room and drops out.
    assert (picks != 3).all()
    s = _sampler(clips, source=np.array([0, 0, 1, 0]), source_weights=np.array([0.2, 0.8]))
    picks = np.array([s._pick(21)[0] for _ in range(4000)])
    assert abs((picks == 2).mean() - 0.8) < 0.03
    with pytest.raises(ValueError, match="weighted source"):
        _sampler(clips, source=np.array([0, 0, 0, 1]), source_weights=np.array([0.0, 1.0]))._pick(21)


def test_sampler_augmentations(clips):
    layout = clips[0]
    present = np.ones((4, 22), dtype=bool)
    toe_l, toe_r = layout.names.index("Toes_L"), layout.names.index("Toes_R")
    present[:, toe_l] = False  # a clip without a left toe mirrors into one without a right toe
    s = _sampler(clips, present=present, augment=Augment(mirror=True, speed_min=0.8, speed_max=1.2, yaw_deg=5.0))
    assert s.mirror is not None
    b = s.sample(32)
    assert np.isfinite(b.target).all()
    left = b.present[:, toe_l] == 0
    assert left.any() and (~left).any() and ((b.present[:, toe_r] == 0) == ~left).all()
    q = b.target[..., : 4 * 22].reshape(32, -1, 22, 4)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-4)
    assert s.max_gap <= _sampler(clips).max_gap
