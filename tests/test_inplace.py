"""service.inplace: standing pairs keep their legs on the interpolation, moving pairs are untouched."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from dmin.motion import quat
from dmin.motion.bvh import read_bvh, write_bvh
from dmin.motion.image import Layout
from dmin.motion.interp import hermite, interp
from dmin.motion.kinematics import fk
from dmin.service import inplace
from dmin.service.engine import Engine
from dmin.service.pipeline import Pipeline
from dmin.service.schemas import BVHClip, InterpolateRequest

ROOT = Path(__file__).resolve().parent.parent
WALK = ROOT / "service" / "examples" / "walk.bvh"
WAVE = ROOT / "service" / "examples" / "wave.bvh"
IDLE = ROOT / "tests" / "fixtures" / "reactidle" / "001_acted_cut.bvh"


def _roots(speed_before: float, speed_after: float, gap_step: float, c: int = 10, fps: float = 30.0) -> np.ndarray:
    t = np.arange(c) / fps
    before = np.stack([speed_before * (t - t[-1]), np.full(c, 90.0), np.zeros(c)], -1)
    after = np.stack([gap_step + speed_after * t, np.full(c, 90.0), np.zeros(c)], -1)
    return np.concatenate([before, after])[None]


def test_alpha_rises_from_still_to_moving() -> None:
    n = np.array([30])
    assert inplace.alpha(_roots(0.0, 0.0, 0.0), n, 30.0)[0] == 0.0
    assert inplace.alpha(_roots(120.0, 120.0, 120.0 * 31 / 30), n, 30.0)[0] == 1.0
    mid = inplace.alpha(_roots(20.0, 0.0, 0.0), n, 30.0)[0]
    assert mid == pytest.approx((20.0 - inplace.STILL) / (inplace.MOVING - inplace.STILL))
    # standing in both contexts but far apart at the keys: the gap has to travel
    assert inplace.alpha(_roots(0.0, 0.0, 200.0), n, 30.0)[0] == 1.0


def test_blend_keeps_the_upper_body_and_interpolates_the_legs() -> None:
    m = read_bvh(WAVE)
    lay = Layout.from_skeleton(m.names, m.parents, m.offsets)
    rng = np.random.default_rng(0)
    n = 12
    lrot = quat.normalize(m.lrot[5 : 5 + n] + 0.05 * rng.normal(size=(n, m.num_joints, 4)))
    lpos = m.lpos[5 : 5 + n].copy()
    legs = fk(lrot, lpos, m.parents)[1][:, lay.leg_joints]
    at = [3, 4, 5 + n, 6 + n]
    edges = (m.lrot[at], m.lpos[at])
    same = inplace.blend(lrot, lpos, legs, edges, 1.0, lay)
    assert all(a is b for a, b in zip(same, (lrot, lpos, legs), strict=True))
    r, p, t = inplace.blend(lrot, lpos, legs, edges, 0.0, lay)
    window_r = np.concatenate([m.lrot[4:5], lrot, m.lrot[5 + n : 6 + n]])[None]
    window_p = np.concatenate([m.lpos[4:5], lpos, m.lpos[5 + n : 6 + n]])[None]
    ir, ip = interp(window_r, window_p, slice(1, 1 + n))
    low = inplace.lower_body(lay)
    up = [j for j in range(m.num_joints) if j not in low]
    assert set(lay.leg_joints) <= set(low) and lay.root in low and m.names.index("Head") in up
    np.testing.assert_allclose(np.abs(quat.dot(r[:, low], ir[0][:, low])), 1.0, atol=1e-9)
    np.testing.assert_allclose(p[:, low], ip[0][:, low], atol=1e-9)
    np.testing.assert_array_equal(r[:, up], lrot[:, up])
    np.testing.assert_allclose(t, fk(r, p, m.parents)[1][:, lay.leg_joints], atol=1e-9)



def test_body_alpha_reads_how_fast_the_joints_turn() -> None:
    c, j = 10, 5
    still = np.tile(np.array([1.0, 0, 0, 0]), (1, 2 * c, j, 1))
    assert inplace.body_alpha(still, list(range(j)), 30.0)[0] == 0.0
    angle = np.radians(60.0) * np.arange(2 * c) / 30.0  # 60 deg/s about X on every joint
    turning = np.zeros((1, 2 * c, j, 4))
    turning[..., 0] = np.cos(angle / 2)[None, :, None]
    turning[..., 1] = np.sin(angle / 2)[None, :, None]
    assert inplace.body_alpha(turning, list(range(j)), 30.0)[0] == 1.0
    slow = turning.copy()
    slow[..., 0], slow[..., 1] = np.cos(angle / 12)[None, :, None], np.sin(angle / 12)[None, :, None]  # 10 deg/s
    assert inplace.body_alpha(slow, list(range(j)), 30.0)[0] == pytest.approx(0.5, abs=1e-6)


def test_a_still_body_gets_the_interpolation_everywhere() -> None:
    m = read_bvh(WAVE)
    lay = Layout.from_skeleton(m.names, m.parents, m.offsets)
    n = 8
    lrot, lpos = m.lrot[5 : 5 + n].copy(), m.lpos[5 : 5 + n].copy()
    legs = fk(lrot, lpos, m.parents)[1][:, lay.leg_joints]
    at = [3, 4, 5 + n, 6 + n]
    edges = (m.lrot[at], m.lpos[at])
    r, p, _ = inplace.blend(lrot, lpos, legs, edges, 1.0, lay, a_body=0.0)
    ir, ip = interp(np.concatenate([m.lrot[4:5], lrot, m.lrot[5 + n : 6 + n]])[None],
                    np.concatenate([m.lpos[4:5], lpos, m.lpos[5 + n : 6 + n]])[None], slice(1, 1 + n))  # fmt: skip
    np.testing.assert_allclose(np.abs(quat.dot(r, ir[0])), 1.0, atol=1e-9)
    np.testing.assert_allclose(p, ip[0], atol=1e-9)
    # A model that starts from the Hermite base falls back to that base, which keeps the
    # contexts' velocities: not the interpolation, but the same keys.
    hr, hp = hermite(edges, n, 30.0)
    r, p, _ = inplace.blend(lrot, lpos, legs, edges, 1.0, lay, a_body=0.0, tangent_frames=30.0)
    np.testing.assert_allclose(np.abs(quat.dot(r, hr)), 1.0, atol=1e-9)
    np.testing.assert_allclose(p, hp, atol=1e-9)
    assert np.abs(p[:, lay.root] - ip[0][:, lay.root]).max() > 1e-3


def test_a_standing_pair_keeps_its_feet_and_a_walk_is_untouched(engine: Engine) -> None:
    idle = read_bvh(IDLE)
    b, a = idle.slice(0, 40), idle.slice(70, 96)
    req = InterpolateRequest(before=BVHClip(bvh=write_bvh(b)), after=BVHClip(bvh=write_bvh(a)), frames=30)
    gated = Pipeline(engine).interpolate(req)
    rot = np.asarray(gated.transition.rotations)
    lpos = np.broadcast_to(b.offsets, (30, b.num_joints, 3)).copy()
    lpos[:, 0] = np.asarray(gated.transition.root_positions)
    for name, p in gated.transition.joint_positions.items():
        lpos[:, b.names.index(name)] = np.asarray(p)
    g = fk(rot, lpos, b.parents)[1]
    feet = [b.names.index("foot.L"), b.names.index("foot.R")]
    g0 = fk(b.lrot[-1:], b.lpos[-1:], b.parents)[1][0]
    g1 = fk(a.lrot[:1], a.lpos[:1], a.parents)[1][0]
    # the feet travel no further than they do from key to key (metres: within 2 cm of that line)
    for f in feet:
        t = np.arange(1, 31)[:, None] / 31
        line = g0[f] * (1 - t) + g1[f] * t
        assert np.abs(g[:, f, [0, 2]] - line[:, [0, 2]]).max() < 0.02
    walk = InterpolateRequest(before=BVHClip(bvh=WALK.read_text()), after=BVHClip(bvh=WAVE.read_text()), frames=30)
    on, off = Pipeline(engine).interpolate(walk), Pipeline(engine, inplace=False).interpolate(walk)
    np.testing.assert_array_equal(np.asarray(on.transition.rotations), np.asarray(off.transition.rotations))


def test_partial_goes_a_share_of_the_way_and_keeps_untouched_joints() -> None:
    rng = np.random.default_rng(3)
    lrot = quat.normalize(rng.normal(size=(6, 5, 4)))
    fixed = lrot.copy()
    fixed[:, 2:4] = quat.normalize(rng.normal(size=(6, 2, 4)))
    np.testing.assert_array_equal(inplace.partial(lrot, fixed, 0.0), lrot)
    one = inplace.partial(lrot, fixed, 1.0)
    np.testing.assert_allclose(np.abs(quat.dot(one, fixed)), 1.0, atol=1e-9)  # the same rotations
    half = inplace.partial(lrot, fixed, 0.5)
    np.testing.assert_array_equal(half[:, [0, 1, 4]], lrot[:, [0, 1, 4]])  # bit for bit
    a = 2 * np.arccos(np.clip(np.abs(quat.dot(half[:, 2:4], lrot[:, 2:4])), 0, 1))
    b = 2 * np.arccos(np.clip(np.abs(quat.dot(half[:, 2:4], fixed[:, 2:4])), 0, 1))
    np.testing.assert_allclose(a, b, atol=1e-9)  # halfway along the arc


def test_the_ik_takes_the_share_of_the_generators_legs(engine: Engine) -> None:
    """A still pair's legs follow the base, and the IK's change with them: none for a pair whose
    legs are the base's alone; a walk gets the whole of it."""
    idle = read_bvh(IDLE)
    b, a = idle.slice(0, 40), idle.slice(70, 96)
    still = InterpolateRequest(before=BVHClip(bvh=write_bvh(b)), after=BVHClip(bvh=write_bvh(a)), frames=30)
    p = Pipeline(engine)
    with_ik = p.interpolate(still)
    without = p.interpolate(still.model_copy(update={"ik": False}))
    assert not with_ik.ik_applied  # the legs' share of the generator is 0 here
    np.testing.assert_array_equal(np.asarray(with_ik.transition.rotations), np.asarray(without.transition.rotations))
    walk = InterpolateRequest(before=BVHClip(bvh=WALK.read_text()), after=BVHClip(bvh=WAVE.read_text()), frames=30)
    on, off = p.interpolate(walk), p.interpolate(walk.model_copy(update={"ik": False}))
    assert on.ik_applied
    assert np.abs(np.asarray(on.transition.rotations) - np.asarray(off.transition.rotations)).max() > 1e-3
