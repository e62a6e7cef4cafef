"""CCD IK, contacts and the leg fix on synthetic skeletons (no dataset needed)."""

from __future__ import annotations

import numpy as np
import pytest
from dmin.ik import LegChains, ccd, contacts, fix_legs, horizontal_speed, joint_positions
from dmin.ik.fix import PREDICTION_WEIGHT, _plant_weights
from dmin.motion import jit, quat
from dmin.motion.kinematics import fk

# A small biped, Y up, centimetres: 0 root (trajectory), 1 pelvis, 2 spine, 3 head; left leg
# 4 hip, 5 knee, 6 foot, 7 toes; right leg 8..11. Knees bend about their local X axis.
PARENTS = np.array([-1, 0, 1, 2, 1, 4, 5, 6, 1, 8, 9, 10])
OFFSETS = np.array(
    [
        (0, 0, 0), (0, 95, 0), (0, 10, 0), (0, 40, 0),
        (9, -5, 0), (0, -40, 0), (0, -41, 0), (0, -8, 12),
        (-9, -5, 0), (0, -40, 0), (0, -41, 0), (0, -8, 12),
    ],
    dtype=float,
)  # fmt: skip
LEFT = [4, 5, 6, 7]
RIGHT = [8, 9, 10, 11]
LEGS = LegChains((tuple(LEFT), tuple(RIGHT)))
J = len(PARENTS)
X = np.array([1.0, 0.0, 0.0])


def rand_quat(rng: np.random.Generator, shape: tuple[int, ...], scale: float) -> np.ndarray:
    """Random rotations of angle up to about ``scale`` radians."""
    axis = rng.normal(size=shape + (3,))
    return quat.from_angle_axis(rng.uniform(0, scale, size=shape), axis)


def natural_pose(rng: np.random.Generator, frames: int, batch: tuple[int, ...] = ()) -> tuple[np.ndarray, np.ndarray]:
    """lrot (*batch, F, J, 4), lpos (*batch, F, J, 3): small random joint rotations, knees bent
    20-80 degrees about their hinge axis (X), the root wandering a little."""
    shape = batch + (frames,)
    lrot = rand_quat(rng, shape + (J,), 0.3)
    for knee in (5, 9):
        lrot[..., knee, :] = quat.from_angle_axis(rng.uniform(0.35, 1.4, size=shape), np.broadcast_to(X, shape + (3,)))
    lpos = np.broadcast_to(OFFSETS, shape + (J, 3)).copy()
    lpos[..., 0, :] = rng.normal(0, 5, size=shape + (3,))
    return lrot, lpos


def positions(lrot: np.ndarray, lpos: np.ndarray) -> np.ndarray:
    return fk(lrot, lpos, PARENTS)[1]


def leg_targets(lrot: np.ndarray, lpos: np.ndarray, joints: list[int]) -> dict[int, np.ndarray]:
    """World positions of ``joints`` in another pose, as reachable targets."""
    gpos = positions(lrot, lpos)
    return {j: gpos[..., j, :] for j in joints}


def other_pose_same_root(rng: np.random.Generator, lrot: np.ndarray, lpos: np.ndarray) -> np.ndarray:
    """A different pose of the legs (hips and knees) with the same pelvis, so that foot
    targets taken from it are reachable from ``lrot``."""
    other = lrot.copy()
    other[..., [4, 8], :] = rand_quat(rng, lrot.shape[:-2] + (2,), 0.6)
    shape = lrot.shape[:-2]
    for knee in (5, 9):
        other[..., knee, :] = quat.from_angle_axis(rng.uniform(0.35, 1.4, size=shape), np.broadcast_to(X, shape + (3,)))
    other[..., [6, 10], :] = rand_quat(rng, shape + (2,), 0.5)
    return other


@pytest.fixture(autouse=True)
def solver(compiled: bool) -> str:
    """Every test of this module with the numpy sweeps and with the compiled ones
    (dmin.ik.fast_ccd, the jit extra), which must behave the same."""
    return "compiled" if compiled else "numpy"


# ---------------------------------------------------------------------------------------- ccd


def _both(fn):  # type: ignore[no-untyped-def]
    """fn() with the numpy sweeps, then with the compiled ones."""
    was = jit.ENABLED
    try:
        jit.ENABLED = False
        a = fn()
        jit.ENABLED = True
        return a, fn()
    finally:
        jit.ENABLED = was


def test_compiled_sweeps_equal_the_numpy_loop(solver: str) -> None:
    """The same rotations, errors and sweep counts on the exact leg solve, weighted
    (iterating) chains, unreachable targets (the stall rule), batch axes with a tolerance per
    entry, chains hanging off the root, and a target straight behind a joint."""
    if solver != "compiled":
        pytest.skip("compares the two; runs once")
    rng = np.random.default_rng(11)
    lrot, lpos = natural_pose(rng, 14, batch=(2, 3))
    tg = leg_targets(other_pose_same_root(rng, lrot, lpos), lpos, [6, 7, 10, 11])
    far = {j: t * 3.0 for j, t in tg.items()}
    root_chain = [0, 1, 2, 3]
    behind = positions(lrot, lpos)
    straight = {3: 2.0 * behind[..., 2, :] - behind[..., 3, :]}  # the head's bone turned around
    cases = [
        dict(chain=[LEFT, RIGHT], targets=tg, hinges=[5, 9]),
        dict(chain=[LEFT, RIGHT], targets=tg, hinges=[5, 9], tolerance=np.array([[1e-3, 1e-2, 0.1], [1e-4, 1.0, 1e-2]])),
        dict(chain=LEFT, targets={6: tg[6], 7: tg[7]}, hinges=[5], weights=[0.5, 1.0, 0.8, 1.0], iterations=6),
        dict(chain=LEFT, targets={7: tg[7]}, iterations=8),
        dict(chain=[LEFT, RIGHT], targets=far, hinges=[5, 9], iterations=10),
        dict(chain=root_chain, targets={2: behind[..., 2, :] + 1.0, 3: straight[3]}),
        dict(chain=[2, 3], targets=straight, weights=[0.5, 1.0]),
    ]
    for k, case in enumerate(cases):
        kw = dict(case)
        chain, targets = kw.pop("chain"), kw.pop("targets")
        (a, ia), (b, ib) = _both(lambda: ccd(lrot, lpos, PARENTS, chain, targets, **kw))  # noqa: B023
        np.testing.assert_allclose(b, a, atol=1e-9, err_msg=f"case {k}")
        assert ib["iterations_per_effector"] == ia["iterations_per_effector"], k
        for j in ia["error"]:
            np.testing.assert_allclose(ib["error"][j], ia["error"][j], atol=1e-8, err_msg=f"case {k}")
            assert ib["max_before"][j] == pytest.approx(ia["max_before"][j], abs=1e-9)


def test_plain_ccd_reaches_reachable_target():
    rng = np.random.default_rng(0)
    lrot, lpos = natural_pose(rng, 16)
    targets = leg_targets(other_pose_same_root(rng, lrot, lpos), lpos, [6])
    out, info = ccd(lrot, lpos, PARENTS, [4, 5, 6], targets, iterations=300, tolerance=0.01)
    err = np.linalg.norm(positions(out, lpos)[:, 6] - targets[6], axis=-1)
    assert err.max() < 0.01
    assert info["max_after"][6] == pytest.approx(err.max())
    assert info["max_before"][6] > 1.0
    assert 1 <= info["iterations"] <= 300


def test_hinge_knee_reaches_target_in_one_sweep():
    rng = np.random.default_rng(1)
    lrot, lpos = natural_pose(rng, 32)
    targets = leg_targets(other_pose_same_root(rng, lrot, lpos), lpos, [6])
    out, info = ccd(lrot, lpos, PARENTS, [4, 5, 6], targets, hinges=[5])
    err = np.linalg.norm(positions(out, lpos)[:, 6] - targets[6], axis=-1)
    assert err.max() < 1e-6
    assert info["iterations"] == 1


def test_four_joint_chain_foot_and_toes():
    rng = np.random.default_rng(2)
    lrot, lpos = natural_pose(rng, 24)
    targets = leg_targets(other_pose_same_root(rng, lrot, lpos), lpos, [6, 7])
    for hinges in ([], [5]):
        out, info = ccd(lrot, lpos, PARENTS, LEFT, targets, iterations=300, tolerance=0.01, hinges=hinges)
        gpos = positions(out, lpos)
        for j in (6, 7):
            assert np.linalg.norm(gpos[:, j] - targets[j], axis=-1).max() < 0.01, (hinges, j)
            assert info["max_after"][j] < 0.01
        assert info["iterations_per_effector"][7] == 1  # the foot aims the toes exactly


def test_both_legs_together_equal_separately():
    rng = np.random.default_rng(3)
    lrot, lpos = natural_pose(rng, 10)
    targets = leg_targets(other_pose_same_root(rng, lrot, lpos), lpos, [6, 7, 10, 11])
    both, _ = ccd(lrot, lpos, PARENTS, [LEFT, RIGHT], targets, hinges=[5, 9], tolerance=0.0)
    left, _ = ccd(lrot, lpos, PARENTS, LEFT, {6: targets[6], 7: targets[7]}, hinges=[5], tolerance=0.0)
    right, _ = ccd(left, lpos, PARENTS, RIGHT, {10: targets[10], 11: targets[11]}, hinges=[9], tolerance=0.0)
    np.testing.assert_allclose(both, right, atol=1e-10)


@pytest.mark.parametrize("hinges", [[], [5]])
def test_batched_equals_single(hinges):
    rng = np.random.default_rng(4)
    lrot, lpos = natural_pose(rng, 12, batch=(3,))
    targets = leg_targets(other_pose_same_root(rng, lrot, lpos), lpos, [6, 7])
    kw = dict(iterations=4, tolerance=0.0, hinges=hinges)  # no early stop: same sweeps for all
    batched, _ = ccd(lrot, lpos, PARENTS, LEFT, targets, **kw)
    for b in range(3):
        single, _ = ccd(lrot[b], lpos[b], PARENTS, LEFT, {j: t[b] for j, t in targets.items()}, **kw)
        np.testing.assert_allclose(batched[b], single, atol=1e-10)


@pytest.mark.parametrize("hinges", [[], [5]])
def test_vectorised_over_frames(hinges):
    rng = np.random.default_rng(5)
    lrot, lpos = natural_pose(rng, 9)
    targets = leg_targets(other_pose_same_root(rng, lrot, lpos), lpos, [6, 7])
    kw = dict(iterations=4, tolerance=0.0, hinges=hinges)
    all_frames, _ = ccd(lrot, lpos, PARENTS, LEFT, targets, **kw)
    for f in range(9):
        one, _ = ccd(lrot[f : f + 1], lpos[f : f + 1], PARENTS, LEFT, {j: t[f : f + 1] for j, t in targets.items()}, **kw)
        np.testing.assert_allclose(all_frames[f], one[0], atol=1e-10)


def test_offsets_broadcast():
    rng = np.random.default_rng(6)
    lrot, _ = natural_pose(rng, 5)
    lpos = OFFSETS  # (J, 3), the same every frame
    targets = leg_targets(other_pose_same_root(rng, lrot, lpos), np.broadcast_to(lpos, (5, J, 3)), [6])
    a, _ = ccd(lrot, lpos, PARENTS, [4, 5, 6], targets, hinges=[5])
    b, _ = ccd(lrot, np.broadcast_to(lpos, (5, J, 3)).copy(), PARENTS, [4, 5, 6], targets, hinges=[5])
    np.testing.assert_allclose(a, b, atol=1e-12)


@pytest.mark.parametrize("hinges", [[], [5]])
def test_unreachable_target_stretches_toward_it(hinges):
    rng = np.random.default_rng(7)
    lrot, lpos = natural_pose(rng, 8)
    hip = positions(lrot, lpos)[:, 4]
    direction = rng.normal(size=(8, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    target = hip + 200.0 * direction  # the leg is 81 cm long
    out, info = ccd(lrot, lpos, PARENTS, [4, 5, 6], {6: target}, iterations=200, hinges=hinges)
    assert np.all(np.isfinite(out))
    gpos = positions(out, lpos)
    reach = gpos[:, 6] - gpos[:, 4]
    np.testing.assert_allclose(np.linalg.norm(reach, axis=-1), 81.0, atol=1e-2)  # straight
    cos = np.sum(reach * direction, axis=-1) / np.linalg.norm(reach, axis=-1)
    assert cos.min() > 0.9999
    assert info["max_after"][6] == pytest.approx(200.0 - 81.0, abs=0.02)


@pytest.mark.parametrize("hinges", [[], [5]])
def test_degenerate_targets_stay_finite(hinges):
    rng = np.random.default_rng(8)
    lrot, lpos = natural_pose(rng, 4)
    gpos = positions(lrot, lpos)
    hip, knee, foot = gpos[:, 4], gpos[:, 5], gpos[:, 6]
    # On the hip, on the knee, where the foot already is, and straight through the hip.
    target = np.stack([hip[0], knee[1], foot[2], 2 * hip[3] - foot[3]])
    out, info = ccd(lrot, lpos, PARENTS, [4, 5, 6], {6: target}, hinges=hinges)
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0, atol=1e-9)
    assert np.isfinite(info["max_after"][6])


def test_degenerate_bones_and_non_finite_poses_do_not_raise(solver: str) -> None:
    """A zero-length shin (no bend plane) and a NaN rotation (which the hinge's mean axis spreads
    over the clip's frames): a result of the input's shape, no exception (the compiled kernel's
    float division would raise where numpy gives NaN)."""
    rng = np.random.default_rng(12)
    lrot, lpos = natural_pose(rng, 6)
    targets = leg_targets(other_pose_same_root(rng, lrot, lpos), lpos, [6, 7])
    flat = lpos.copy()
    flat[:, 5] = 0.0  # the knee on the hip
    flat[:, 6] = 0.0  # the foot on the knee
    with np.errstate(all="ignore"):
        out, _ = ccd(lrot, flat, PARENTS, LEFT, targets, hinges=[5])
        assert out.shape == lrot.shape
        bad = lrot.copy()
        bad[2, 5] = np.nan
        out, _ = ccd(bad, lpos, PARENTS, LEFT, targets, hinges=[5])
        assert out.shape == lrot.shape


def test_only_chain_joints_change():
    rng = np.random.default_rng(9)
    lrot, lpos = natural_pose(rng, 6)
    targets = leg_targets(other_pose_same_root(rng, lrot, lpos), lpos, [6])
    out, _ = ccd(lrot, lpos, PARENTS, LEFT, targets, hinges=[5])
    moved = np.abs(out - lrot).max(axis=(0, 2)) > 0
    assert moved.tolist() == [j in (4, 5) for j in range(J)]  # not the toes below the effector
    before, after = positions(lrot, lpos), positions(out, lpos)
    np.testing.assert_array_equal(after[:, [0, 1, 2, 3, 4, 8, 9, 10, 11]], before[:, [0, 1, 2, 3, 4, 8, 9, 10, 11]])


def test_hinge_turns_about_its_axis_and_never_flips():
    rng = np.random.default_rng(10)
    lrot, lpos = natural_pose(rng, 20)
    hip = positions(lrot, lpos)[:, 4]
    # Targets all around, near and far: many want the knee straighter than straight.
    target = hip + rng.normal(size=(20, 3)) * rng.uniform(20, 120, size=(20, 1))
    out, _ = ccd(lrot, lpos, PARENTS, [4, 5, 6], {6: target}, hinges=[5])
    delta = quat.mul_inv(out[:, 5], lrot[:, 5])  # the knee's change, in the thigh's frame
    angle, axis = quat.to_angle_axis(delta)
    turned = angle > 1e-6
    assert np.all(np.abs(np.abs(axis[turned] @ X) - 1.0) < 1e-6)  # only about the hinge
    bend, bend_axis = quat.to_angle_axis(out[:, 5])
    straight = bend < 1e-6
    assert np.all(bend_axis[~straight] @ X > 0.999999)  # still bends the input's way
    assert np.all(bend <= np.radians(170.0) + 1e-9)


def test_weights_freeze_a_joint_and_keep_hemisphere():
    rng = np.random.default_rng(11)
    lrot, lpos = natural_pose(rng, 6)
    lrot[:, 5] *= -1.0  # the same rotations, other hemisphere: the output must follow it
    targets = leg_targets(other_pose_same_root(rng, lrot, lpos), lpos, [6])
    out, _ = ccd(lrot, lpos, PARENTS, [4, 5, 6], targets, weights=[0.0, 1.0, 1.0], iterations=20)
    np.testing.assert_allclose(out[:, 4], lrot[:, 4], atol=1e-12)
    assert np.all(quat.dot(out, lrot) > 0.0)
    with pytest.raises(ValueError):
        ccd(lrot, lpos, PARENTS, [4, 5, 6], targets, weights=[1.0, 1.0])


def test_bad_arguments():
    lrot, lpos = natural_pose(np.random.default_rng(12), 2)
    t = np.zeros((2, 3))
    with pytest.raises(ValueError, match="child"):
        ccd(lrot, lpos, PARENTS, [4, 6], {6: t})
    with pytest.raises(ValueError, match="outside"):
        ccd(lrot, lpos, PARENTS, [4, 5, 6], {10: t})
    with pytest.raises(ValueError, match="hinge"):
        ccd(lrot, lpos, PARENTS, [4, 5, 6], {6: t}, hinges=[6])
    with pytest.raises(ValueError, match="same positions"):
        ccd(lrot, lpos, PARENTS, [[4, 5, 6], [8, 9, 10]], {6: t})


# ----------------------------------------------------------------------------------- contacts


def test_contacts_height_and_speed():
    f = np.arange(30.0)
    p = np.zeros((30, 3))
    p[:, 1] = np.where(f < 10, 3.0, 20.0)  # low for 10 frames, then lifted
    p[:, 0] = np.where(f < 20, 0.1 * f, 2.0 + 5.0 * (f - 20))  # slow, then fast
    p[25:, 1] = 3.0  # low again but sliding fast: no contact
    c = contacts(p, height_threshold=5.0, speed_threshold=1.0)
    assert c.tolist() == [k < 10 for k in range(30)]
    # Speed: central differences inside, one-sided at the ends.
    s = horizontal_speed(p)
    assert s[0] == pytest.approx(0.1) and s[5] == pytest.approx(0.1) and s[-1] == pytest.approx(5.0)


def test_contacts_broadcast_thresholds_and_batches():
    rng = np.random.default_rng(13)
    p = rng.normal(size=(2, 3, 15, 3))
    p[..., 1] = 5.0
    c = contacts(p, np.array([[4.0], [6.0], [6.0]]), speed_threshold=100.0)  # per-joint heights
    assert c.shape == (2, 3, 15)
    assert not c[:, 0].any() and c[:, 1:].all()
    # Z up, a single frame (no speed to see).
    q = np.array([[0.0, 50.0, 2.0]])
    assert contacts(q, 3.0, 1.0, up=2).tolist() == [True]


# --------------------------------------------------------------------------------- fix_legs


def test_leg_chains_and_joint_positions():
    names = ["Root", "Hips", "Spine", "Head", "UpperLeg_L", "LowerLeg_L", "Foot_L", "Toes_L"]
    names += ["UpperLeg_R", "LowerLeg_R", "Foot_R", "Toes_R"]
    legs = LegChains.from_names(names)
    assert legs == LEGS == LegChains.coerce(((4, 5, 6, 7), (8, 9, 10, 11)))
    assert legs.joints == (4, 5, 6, 7, 8, 9, 10, 11) and legs.knees == (5, 9) and legs.toes == (7, 11)
    with pytest.raises(ValueError):
        LegChains.from_names(names[:-1])
    lrot, lpos = natural_pose(np.random.default_rng(14), 5, batch=(2,))
    np.testing.assert_allclose(joint_positions(lrot, lpos, PARENTS, legs.joints), positions(lrot, lpos)[..., list(legs.joints), :], atol=1e-10)


def _stance_scene(n: int = 30):
    """A static bent-leg pose; the predicted left foot slides (slowly) off its seam position for
    8 frames, lifts, and lands 3 cm further on for the last 6 frames, 1 cm short of where the
    after context has it planted. Returns lrot, lpos, predicted leg positions, before and after
    context positions, and the two plant positions."""
    rng = np.random.default_rng(15)
    lrot, lpos = natural_pose(rng, 1)
    lrot, lpos = np.repeat(lrot, n, 0), np.repeat(lpos, n, 0)
    lpos[:, 0] = 0.0
    for knee, foot in ((5, 6), (9, 10)):  # level feet: the toes 8 cm below the ankle
        lrot[:, foot] = quat.inv(fk(lrot, lpos, PARENTS)[0][:, knee])
    legs = positions(lrot, lpos)[:, list(LEGS.joints)]
    lpos[:, 0, 1] = 10.0 - legs[0, 2, 1]  # the left ankle 10 cm above the floor
    legs = positions(lrot, lpos)[:, list(LEGS.joints)]
    plant_b = legs[0].copy()
    plant_a = legs[0].copy()
    plant_a[2:4, 2] += 3.0
    pred = legs.copy()
    k = np.arange(n)
    lead = k < 8
    pred[lead, 2:4, 0] += 0.4 * k[lead, None]  # 0.4 cm/frame: still counts as contact
    lift = (k >= 8) & (k < n - 6)
    u = ((k[lift] - 7) / (n - 13))[:, None]
    pred[lift, 2:4] = (1 - u[..., None]) * pred[7, 2:4] + u[..., None] * (plant_a[2:4] - [1.0, 0.0, 0.0])
    pred[lift, 2:4, 1] += 40.0 * np.sin(np.pi * u)
    land = k >= n - 6
    pred[land, 2:4] = plant_a[2:4] - [1.0, 0.0, 0.0]  # the generator misses the spot by 1 cm
    pred[land, 2:4, 0] += rng.normal(0, 0.2, size=(6, 1))  # and jitters there
    before = np.repeat(plant_b[None], 2, 0)
    after = np.repeat(plant_a[None], 2, 0)
    return lrot, lpos, pred, before, after, plant_b, plant_a


def test_fix_legs_keeps_planted_foot_at_seams():
    lrot, lpos, pred, before, after, plant_b, plant_a = _stance_scene()
    # The scene's prediction is the targets themselves (the paper's), not blended with the pose's own.
    out, info = fix_legs(lrot, lpos, PARENTS, LEGS, pred, before, after, foot_height=14.0, toe_height=8.0, prediction_weight=1.0)
    gpos = positions(out, lpos)
    for j, col in ((6, 2), (7, 3)):
        lead = np.linalg.norm(gpos[:8, j] - plant_b[col], axis=-1)
        trail = np.linalg.norm(gpos[-6:, j] - plant_a[col], axis=-1)
        assert lead.max() < 0.5 and trail.max() < 0.5, j
    planted = info["planted"][:, 0]  # left leg, (n, 2)
    assert np.all(planted[:8] == 1.0) and np.all(planted[-6:] == 1.0)
    assert np.all(planted[8:-6, 0] < 1.0) and 0 < planted[8, 0] < 1  # the ankle eases off, then follows
    assert np.all(planted[13:-11] == 0.0)
    # No pop: the targets move no faster than the prediction does, plus the easing.
    step = np.linalg.norm(np.diff(info["targets"][:, 0, 0], axis=0), axis=-1)
    assert step.max() < np.linalg.norm(np.diff(pred[:, 2], axis=0), axis=-1).max() + 1.0
    assert info["planted_error"] < 0.05 and info["planted_frames"] >= 28
    assert info["mean_error"] < info["mean_error_before"]
    assert np.all(quat.dot(out, lrot) >= 0.0)
    # The upper body and the right leg's planted-free targets are left alone.
    np.testing.assert_array_equal(out[:, :4], lrot[:, :4])


def test_fix_legs_without_context_tracks_prediction():
    rng = np.random.default_rng(16)
    lrot, lpos = natural_pose(rng, 20)
    pred = positions(other_pose_same_root(rng, lrot, lpos), lpos)[:, list(LEGS.joints)]
    out, info = fix_legs(lrot, lpos, PARENTS, ((4, 5, 6, 7), (8, 9, 10, 11)), pred, prediction_weight=1.0)
    gpos = positions(out, lpos)
    np.testing.assert_allclose(gpos[:, [6, 7, 10, 11]], pred[:, [2, 3, 6, 7]], atol=0.01)
    assert info["planted_frames"] == 0 and not info["planted"].any()
    assert info["max_error"] < 0.01


def test_fix_legs_targets_a_mean_of_the_two_predictions():
    rng = np.random.default_rng(16)
    lrot, lpos = natural_pose(rng, 20)
    legs = ((4, 5, 6, 7), (8, 9, 10, 11))
    cols = [6, 7, 10, 11]
    own = positions(lrot, lpos)
    pred = positions(other_pose_same_root(rng, lrot, lpos), lpos)[:, list(LEGS.joints)]
    out, info = fix_legs(lrot, lpos, PARENTS, legs, pred, prediction_weight=0.5)
    half = 0.5 * pred[:, [2, 3, 6, 7]] + 0.5 * own[:, cols]
    np.testing.assert_allclose(info["targets"].reshape(20, 4, 3), half, atol=1e-9)
    # The feet reach their mean targets; a toe's may be out of the foot's reach.
    np.testing.assert_allclose(positions(out, lpos)[:, [6, 10]], half[:, [0, 2]], atol=0.01)
    assert info["mean_error"] < 0.5 * info["mean_error_before"]
    # Weight 0: the targets are the pose's own feet, whatever the image drew.
    out0, info0 = fix_legs(lrot, lpos, PARENTS, legs, pred, prediction_weight=0.0)
    np.testing.assert_allclose(info0["targets"].reshape(20, 4, 3), own[:, cols], atol=1e-9)
    np.testing.assert_allclose(positions(out0, lpos)[:, cols], own[:, cols], atol=0.01)
    # The default weight: the drawn positions count for more than the rotations' own feet.
    _, info_d = fix_legs(lrot, lpos, PARENTS, legs, pred)
    w = PREDICTION_WEIGHT
    assert 0.5 < w < 1.0
    np.testing.assert_allclose(info_d["targets"].reshape(20, 4, 3), w * pred[:, [2, 3, 6, 7]] + (1 - w) * own[:, cols], atol=1e-9)
    with pytest.raises(ValueError, match="prediction_weight"):
        fix_legs(lrot, lpos, PARENTS, legs, pred, prediction_weight=1.5)


def test_fix_legs_batched_equals_single():
    lrot, lpos, pred, before, after, *_ = _stance_scene()
    rng = np.random.default_rng(17)
    lrot_b = np.stack([lrot, quat.mul(lrot, rand_quat(rng, lrot.shape[:-1], 0.05))])
    pred_b = np.stack([pred, pred + rng.normal(0, 0.3, pred.shape)])
    kw = dict(foot_height=14.0, toe_height=8.0, tolerance=0.0)
    out_b, info_b = fix_legs(lrot_b, lpos, PARENTS, LEGS, pred_b, before, after, **kw)
    assert info_b["targets"].shape == (2, 30, 2, 2, 3)
    for b in range(2):
        out, info = fix_legs(lrot_b[b], lpos, PARENTS, LEGS, pred_b[b], before, after, **kw)
        np.testing.assert_allclose(out_b[b], out, atol=1e-10)
        np.testing.assert_allclose(info_b["targets"][b], info["targets"], atol=1e-12)


def test_fix_legs_whole_transition_in_contact_slides_between_seams():
    lrot, lpos, pred, before, after, plant_b, plant_a = _stance_scene(12)
    pred[:, 2:4] = np.linspace(plant_b[2:4], plant_a[2:4], 12)  # low and slow throughout
    _, info = fix_legs(lrot, lpos, PARENTS, LEGS, pred, before, after, foot_height=14.0, toe_height=8.0)
    z = info["targets"][:, 0, 0, 2]
    assert np.all(np.diff(z) > 0) and plant_b[2, 2] < z[0] and z[-1] < plant_a[2, 2]
    np.testing.assert_allclose(info["planted"][:, 0], 1.0)


def test_plant_weights_release_and_blend():
    n, blend = 10, 3
    yes = np.array([True, True, True, True])
    w = _plant_weights(np.array([4, 10, 10, 0]), yes, np.array([False, False, True, False]), True, n, blend)
    assert w[0, :4].tolist() == [1.0] * 4 and 0 < w[0, 4] < 1 and w[0, 7:].tolist() == [0.0] * 3
    assert np.all(np.diff(w[0]) <= 0)
    assert w[1, : n - blend].tolist() == [1.0] * (n - blend) and w[1, -1] < 0.2  # let go near the far seam
    assert np.all(np.diff(w[2]) < 0)  # slide to the far seam
    assert not w[3].any()  # predicted foot leaves at once: nothing to plant
    no_seam = _plant_weights(np.array([5]), np.array([False]), np.array([False]), True, n, blend)
    assert not no_seam.any()
    # No context on the far side: a run over the whole transition stays planted.
    alone = _plant_weights(np.array([10]), np.array([True]), np.array([False]), False, n, blend)
    assert np.all(alone == 1.0)
    # A short transition: the easing after the run is squeezed in before the far seam, and a
    # whole-transition release starts from (almost) fully planted.
    short = _plant_weights(np.array([1, 3]), np.array([True, True]), np.array([False, False]), True, 3, 4)
    np.testing.assert_allclose(short[0], [1.0, 20 / 27, 7 / 27])  # 1 - smoothstep(1/3), (2/3)
    assert 0.5 < short[1, 0] < 1.0 and short[1, 2] < short[1, 0]


def test_targets_already_met_leave_rotations_untouched():
    rng = np.random.default_rng(18)
    lrot, lpos = natural_pose(rng, 7)
    targets = leg_targets(lrot, lpos, [6, 7])
    out, info = ccd(lrot, lpos, PARENTS, LEFT, targets, hinges=[5])
    np.testing.assert_array_equal(out, lrot)
    assert info["iterations"] == 0 and info["max_after"][6] < 1e-9


def test_interior_contact_runs_are_held_still():
    from dmin.ik.fix import _lock_interior

    n = 30
    t = np.zeros((1, n, 3))
    t[0, :, 0] = np.arange(n) * 0.5  # a foot sliding 0.5 cm/frame along x
    t[0, :, 1] = 3.0
    free = np.zeros((1, n), dtype=bool)
    free[0, 10:20] = True
    out = _lock_interior(t, free, blend=3, up=1)
    run = out[0, 10:20]
    np.testing.assert_allclose(run[:, 0], t[0, 10:20, 0].mean())  # held at the run's mean
    np.testing.assert_allclose(out[0, :, 1], 3.0)  # heights untouched
    np.testing.assert_array_equal(out[0, :6], t[0, :6])  # beyond the easing: unchanged
    np.testing.assert_array_equal(out[0, 24:], t[0, 24:])
    assert np.abs(np.diff(out[0, 6:24, 0])).max() < 1.5  # eased, no pop
    # A one-frame run is not a step.
    free1 = np.zeros((1, n), dtype=bool)
    free1[0, 5] = True
    np.testing.assert_array_equal(_lock_interior(t, free1, 3, 1), t)


def _lock_interior_loop(tgt: np.ndarray, free: np.ndarray, blend: int, up: int) -> np.ndarray:
    """The first, per-track loop implementation of ik.fix._lock_interior: the reference."""
    from dmin.ik.fix import _smoothstep

    n = tgt.shape[-2]
    flat_t = tgt.reshape(-1, n, 3).copy()
    flat_f = free.reshape(-1, n)
    horiz = [a for a in range(3) if a != up]
    for i in np.flatnonzero(flat_f.sum(-1) >= 2):
        f = flat_f[i]
        edges = np.flatnonzero(np.diff(np.concatenate([[0], f.astype(np.int8), [0]])))
        delta = np.zeros((n, 3))
        weight = np.zeros(n)
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            if b - a < 2:
                continue
            anchor = flat_t[i, a:b][:, horiz].mean(0)
            delta[a:b, horiz] = anchor - flat_t[i, a:b][:, horiz]
            weight[a:b] = 1.0
            for k in range(1, blend + 1):
                wk = 1.0 - _smoothstep(np.array(k / (blend + 1.0)))
                for j, edge in ((a - k, a), (b - 1 + k, b - 1)):
                    if 0 <= j < n and not f[j] and wk > weight[j]:
                        weight[j] = wk
                        delta[j, horiz] = delta[edge, horiz]
        flat_t[i] += weight[:, None] * delta
    return flat_t.reshape(tgt.shape)


@pytest.mark.parametrize("seed", range(6))
def test_lock_interior_vectorised_matches_the_loop(seed):
    from dmin.ik.fix import _lock_interior

    rng = np.random.default_rng(seed)
    for n, blend in ((1, 4), (2, 4), (7, 2), (30, 4), (45, 0), (60, 6)):
        tgt = rng.normal(size=(3, 2, 2, n, 3)) * 10.0
        # Contact runs of all lengths, touching both ends, with one-frame runs between.
        free = rng.random((3, 2, 2, n)) < rng.uniform(0.2, 0.8)
        out = _lock_interior(tgt, free, blend, up=1)
        np.testing.assert_allclose(out, _lock_interior_loop(tgt, free, blend, 1), rtol=0, atol=1e-12)
        assert out.shape == tgt.shape


# ---------------------------------------------------------------- any unit

UNITS = [0.01, 0.1, 1 / 2.54, 10.0]  # metres, decimetres, inches, millimetres (the scene is in cm)


def _angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(2.0 * np.arccos(np.clip(np.abs(quat.dot(a, b)), 0.0, 1.0)))


@pytest.mark.parametrize("s", UNITS)
def test_fix_legs_is_the_same_in_any_unit(s: float) -> None:
    """The default contact heights, speed and CCD tolerance follow the skeleton's leg length:
    the scene in metres or inches is planted and solved as in centimetres."""
    lrot, lpos, pred, before, after, *_ = _stance_scene()
    ref, info = fix_legs(lrot, lpos, PARENTS, LEGS, pred, before, after)
    assert info["planted_frames"] >= 28  # the scene's planted runs are found at the defaults
    out, info_s = fix_legs(lrot, lpos * s, PARENTS, LEGS, pred * s, before * s, after * s)
    np.testing.assert_array_equal(info_s["planted"], info["planted"])
    np.testing.assert_array_equal(info_s["contacts"], info["contacts"])
    # Bounds from the IK's own tolerance (ik.fix.TOLERANCE for a leg of LEG_LENGTH, scaled to
    # this one): positions within twice it, joints within the angle that moves the shortest
    # leg bone by as much.
    from dmin.ik.contacts import LEG_LENGTH
    from dmin.ik.fix import TOLERANCE

    leg = 81.0  # thigh + shin of the scene's skeleton
    tol = 2 * TOLERANCE * leg / LEG_LENGTH
    shortest = min(float(np.linalg.norm(lpos[0, j])) for chain in LEGS.chains for j in chain[1:])
    assert _angles_deg(out, ref).max() <= np.degrees(tol / shortest)
    np.testing.assert_allclose(positions(out, lpos * s) / s, positions(ref, lpos), atol=tol)


def test_fix_legs_batch_of_mixed_units_equals_each_alone() -> None:
    """The lengths are per batch entry: a centimetre clip and a metre clip in one call."""
    lrot, lpos, pred, before, after, *_ = _stance_scene()
    s = np.array([1.0, 0.01])[:, None, None, None]
    lpos_b = np.broadcast_to(lpos, (2, *lpos.shape)) * s
    out_b, info_b = fix_legs(
        np.stack([lrot, lrot]), lpos_b, PARENTS, LEGS, pred * s, before * s, after * s
    )
    for b in range(2):
        out, info = fix_legs(lrot, lpos_b[b], PARENTS, LEGS, pred * s[b], before * s[b], after * s[b])
        np.testing.assert_array_equal(info_b["planted"][b], info["planted"])
        assert _angles_deg(out_b[b], out).max() < 1e-4  # arccos near 1: float noise only


@pytest.mark.parametrize("s", UNITS)
def test_ccd_default_tolerance_follows_the_chain_length(s: float) -> None:
    rng = np.random.default_rng(21)
    lrot, lpos = natural_pose(rng, 12)
    targets = leg_targets(other_pose_same_root(rng, lrot, lpos), lpos, [6, 7])
    ref, info = ccd(lrot, lpos, PARENTS, LEFT, targets, hinges=[5])
    out, info_s = ccd(lrot, lpos * s, PARENTS, LEFT, {j: t * s for j, t in targets.items()}, hinges=[5])
    assert info_s["iterations_per_effector"] == info["iterations_per_effector"]
    assert _angles_deg(out, ref).max() < 1e-4


@pytest.mark.parametrize("chain", [[], [[]]])
def test_ccd_refuses_empty_or_nested_chains(chain: list) -> None:
    rng = np.random.default_rng(22)
    lrot, lpos = natural_pose(rng, 2)
    with pytest.raises(ValueError, match="non-empty list of joint indices"):
        ccd(lrot, lpos, PARENTS, chain, {6: np.zeros((2, 3))})


@pytest.mark.parametrize("frames", [1, 2, 3, 7])
def test_horizontal_speed_is_np_gradient_in_the_ground_plane(frames: int) -> None:
    """Central differences inside, one-sided at the ends, as np.gradient; the up axis ignored."""
    rng = np.random.default_rng(23)
    p = rng.normal(size=(2, frames, 3)) * 10
    got = horizontal_speed(p, up=1)
    assert got.shape == (2, frames)
    if frames < 2:
        np.testing.assert_array_equal(got, 0.0)
        return
    flat = p.copy()
    flat[..., 1] = 0.0
    np.testing.assert_allclose(got, np.linalg.norm(np.gradient(flat, axis=-2), axis=-1), atol=1e-12)


def test_at_run_end_holds_the_runs_last_frame() -> None:
    from dmin.ik.fix import _at_run_end

    pred = np.arange(6, dtype=np.float64)[:, None].repeat(3, axis=1)  # frame k is at k
    np.testing.assert_array_equal(_at_run_end(pred, np.array(3))[:, 0], [0, 1, 2, 2, 2, 2])
    np.testing.assert_array_equal(_at_run_end(pred, np.array(0))[:, 0], [0, 0, 0, 0, 0, 0])
