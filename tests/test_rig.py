"""motion.rig and motion.resample: rig recognition across naming conventions, the rest-pose-free
transfer (invariant to joint frames, extra joints, up axis and units), round trips, resampling."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from dmin.motion import quat, rig
from dmin.motion.bvh import read_bvh
from dmin.motion.clip import Motion
from dmin.motion.image import Layout
from dmin.motion.kinematics import fk
from dmin.motion.resample import frame_count, resample
from dmin.motion.variants import BANDAI, CONVENTIONS, add_leaf, insert_joint, renamed, reorient, z_up
from scipy.spatial.transform import Rotation, Slerp

ROOT = Path(__file__).resolve().parent.parent
WALK = ROOT / "service" / "examples" / "walk.bvh"
WAVE = ROOT / "service" / "examples" / "wave.bvh"
REACTIDLE = ROOT / "tests" / "fixtures" / "reactidle" / "001_acted_cut.bvh"
SALSA = ROOT / "tests" / "fixtures" / "cmu" / "salsa_01_cut.bvh"
MARTIAL = ROOT / "tests" / "fixtures" / "cmu" / "martial_03_cut.bvh"

@pytest.fixture(scope="module")
def walk() -> Motion:
    return read_bvh(WALK)


@pytest.fixture(scope="module")
def layout(walk: Motion) -> Layout:
    return Layout.from_skeleton(walk.names, walk.parents, walk.offsets)


@pytest.fixture(scope="module")
def model(layout: Layout) -> rig.ModelRig:
    return rig.model_rig(layout.names, layout.parents, layout.offsets, layout.root)


# ---------------------------------------------------------------- helpers that build foreign rigs


Array = np.ndarray


def _fit(m: Motion, model: rig.ModelRig, key: int = -1, up: str | None = None) -> rig.Retarget:
    rm = rig.map_rig(m.names, m.parents, model)
    pos_ok = np.array([m.has_positions(j) for j in range(m.num_joints)])
    rt = rig.Retarget.fit(rm, model, m.parents, m.lrot[key], m.lpos[key], m.end_sites, pos_ok, up)
    rt.ground(*rt.to_model(m.lrot, m.lpos))
    return rt


def _angle(a: Array, b: Array) -> Array:
    return np.degrees(2.0 * np.arccos(np.clip(np.abs(quat.dot(quat.normalize(a), quat.normalize(b))), 0.0, 1.0)))


# ---------------------------------------------------------------- names


@pytest.mark.parametrize(
    "name, side, stem",
    [
        ("mixamorig:LeftUpLeg", "l", "upleg"), ("mixamorig1:RightToeBase", "r", "toebase"), ("CC_Base_R_Calf", "r", "calf"),
        ("thigh.L", "l", "thigh"), ("DEF-shin.R", "r", "shin"), ("lShin", "l", "shin"), ("rButtock", "r", "buttock"),
        ("LHipJoint", "l", "hipjoint"), ("spine_01", None, "spine"), ("L_Ankle", "l", "ankle"), ("calf_l", "l", "calf"),
        ("UpperLeg_L", "l", "upperleg"), ("LeftHandIndex1", "l", "handindex"), ("Hips", None, "hips"),
        ("CC_Base_L_ThighTwist01", "l", "thightwist"), ("Armature|Hips", None, "hips"), ("Left", None, "left"),
    ],
)  # fmt: skip
def test_parse_name(name: str, side: str | None, stem: str) -> None:
    assert rig.parse_name(name) == (side, stem)


@pytest.mark.parametrize("convention", sorted(CONVENTIONS))
def test_every_convention_maps_every_bandai_joint(convention: str, walk: Motion, model: rig.ModelRig) -> None:
    names = CONVENTIONS[convention]
    assert len(names) == len(BANDAI)
    rm = rig.map_rig(names, walk.parents, model)
    # joint k of the renamed clip plays model joint k; the model's static root has no role
    assert rm.clip_of[0] == -1 and list(rm.clip_of[1:]) == list(range(1, len(BANDAI)))
    assert rm.carried == (0,)


def test_model_roles_cover_the_bandai_skeleton(model: rig.ModelRig) -> None:
    assert model.role_of[0] == "" and all(model.role_of[1:])
    assert model.role_of[model.names.index("Toes_R")] == "toes_r"
    assert model.leg_length == pytest.approx(80.07, abs=0.05)


def test_real_foreign_rigs_are_recognised() -> None:
    idle = read_bvh(REACTIDLE)
    r = {k: idle.names[v] for k, v in rig.recognise(idle.names, idle.parents).items()}
    assert r == {
        "hips": "pelvis", "spine": "spine", "chest": "spine.001", "neck": "neck", "head": "face",
        "shoulder_l": "shoulder.L", "upper_arm_l": "upper_arm.L", "lower_arm_l": "forearm.L",
        "shoulder_r": "shoulder.R", "upper_arm_r": "upper_arm.R", "lower_arm_r": "forearm.R",
        "upper_leg_l": "thigh.L", "lower_leg_l": "shin.L", "foot_l": "foot.L",
        "upper_leg_r": "thigh.R", "lower_leg_r": "shin.R", "foot_r": "foot.R",
    }  # fmt: skip
    cmu = read_bvh(SALSA)
    r = {k: cmu.names[v] for k, v in rig.recognise(cmu.names, cmu.parents).items()}
    assert r["hips"] == "hip" and r["spine"] == "abdomen" and r["chest"] == "chest" and r["head"] == "head"
    assert (r["upper_leg_l"], r["lower_leg_l"], r["foot_l"]) == ("lThigh", "lShin", "lFoot")
    assert (r["shoulder_r"], r["upper_arm_r"], r["lower_arm_r"], r["hand_r"]) == ("rCollar", "rShldr", "rForeArm", "rHand")
    assert "toes_l" not in r  # the CMU rig has none: its feet are leaves


def test_smpl_chain_shift_and_weak_hip() -> None:
    """SMPL calls the upper arm 'Shoulder' and the toes 'Foot': the chain order decides."""
    names = ["Pelvis", "L_Hip", "L_Knee", "L_Ankle", "L_Foot", "R_Hip", "R_Knee", "R_Ankle", "R_Foot",
             "Spine1", "Neck", "Head", "L_Collar", "L_Shoulder", "L_Elbow", "L_Wrist", "L_Hand",
             "R_Collar", "R_Shoulder", "R_Elbow", "R_Wrist", "R_Hand"]  # fmt: skip
    parents = [-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 9, 12, 13, 14, 15, 9, 17, 18, 19, 20]
    r = {k: names[v] for k, v in rig.recognise(names, np.array(parents)).items()}
    assert (r["shoulder_l"], r["upper_arm_l"], r["lower_arm_l"], r["hand_l"]) == ("L_Collar", "L_Shoulder", "L_Elbow", "L_Wrist")
    assert (r["upper_leg_r"], r["foot_r"], r["toes_r"]) == ("R_Hip", "R_Ankle", "R_Foot")
    assert r["chest"] == "Spine1" and r["hips"] == "Pelvis" and "spine" not in r


def test_not_a_humanoid() -> None:
    names = ["root", "a", "b", "c"]
    with pytest.raises(rig.RigError) as e:
        rig.recognise(names, np.array([-1, 0, 1, 2]))
    assert e.value.code == "not_humanoid" and "upper_leg_l" in e.value.details["missing_roles"]


def test_joint_map_overrides_and_its_errors(walk: Motion, model: rig.ModelRig) -> None:
    names = list(walk.names)
    names[names.index("UpperLeg_L")] = "bone_7"  # unrecognisable
    with pytest.raises(rig.RigError) as e:
        rig.map_rig(names, walk.parents, model)
    assert e.value.code == "not_humanoid"
    rm = rig.map_rig(names, walk.parents, model, {"bone_7": "UpperLeg_L"})  # partial map
    assert rm.clip_of[model.names.index("UpperLeg_L")] == names.index("bone_7")
    with pytest.raises(rig.RigError) as e:
        rig.map_rig(names, walk.parents, model, {"nope": "UpperLeg_L"})
    assert e.value.code == "invalid_joint_map" and e.value.details["unknown"] == ["nope"]
    with pytest.raises(rig.RigError) as e:
        rig.map_rig(names, walk.parents, model, {"bone_7": "Tail"})
    assert e.value.code == "invalid_joint_map" and e.value.details["unknown_model_joints"] == ["Tail"]
    with pytest.raises(rig.RigError) as e:  # two legs onto one joint
        rig.map_rig(names, walk.parents, model, {"bone_7": "UpperLeg_L", "UpperLeg_R": "UpperLeg_L"})
    assert e.value.code == "invalid_joint_map" and e.value.details["model_joint"] == "UpperLeg_L"
    with pytest.raises(rig.RigError) as e:  # a left foot placed under the right knee
        rig.map_rig(list(walk.names), walk.parents, model, {"Foot_R": "Foot_L", "Foot_L": "Foot_R"})
    assert e.value.code == "hierarchy_mismatch"


# ---------------------------------------------------------------- the transfer


def test_bandai_through_the_retarget_keeps_every_world_position(walk: Motion, layout: Layout, model: rig.ModelRig) -> None:
    rt = _fit(walk, model)
    assert rt.up_axis == "y" and rt.scale == pytest.approx(1.0, abs=1e-6)
    r, p = rt.to_model(walk.lrot, walk.lpos)
    _, g0 = fk(walk.lrot, walk.lpos, walk.parents)
    _, g1 = fk(r, p, layout.parents)
    # the floor shift is the only change: Bandai's lowest ankle sits where the model expects it
    assert abs(rt.floor) < 0.05
    # (joints other than the trajectory sit at the model's OFFSETs: Bandai's channels differ by ~1e-5)
    np.testing.assert_allclose(g1[:, 1:] - [0.0, rt.floor, 0.0], g0[:, 1:], atol=1e-4)


@pytest.mark.parametrize("path", [WALK, WAVE])
def test_knees_bend_in_the_clips_plane(path: Path, model: rig.ModelRig) -> None:
    """The upper leg's twist comes from the clip's hip-knee-foot plane, so that the model's
    knee is a hinge as in its own data: Bandai through the retarget gives the native knees
    whichever key frame fits (a twist from the neutral pose alone was off by up to 6 degrees)."""
    clip = read_bvh(path)
    m = reorient(clip, np.random.default_rng(3))  # the retarget path, not the native one
    for key in (0, len(clip.lrot) // 2, -1):
        r, _ = _fit(m, model, key=key).to_model(m.lrot, m.lpos)
        for name in ("LowerLeg_L", "LowerLeg_R"):
            j = clip.names.index(name)
            assert _angle(r[:, j], clip.lrot[:, j]).mean() < 1.0, (path.name, key, name)


def test_round_trip_reproduces_the_key_frames(model: rig.ModelRig) -> None:
    """clip -> model skeleton -> clip with no generation: the key frames come back to 1e-4
    (rotations) and 1e-3 cm, extra joints included."""
    rng = np.random.default_rng(0)
    for m in (read_bvh(REACTIDLE), read_bvh(SALSA), add_leaf(reorient(read_bvh(WALK), rng), "Hand_L", "Finger", (3.0, 0.0, 0.0), rng)):
        rt = _fit(m, model, key=0)
        k0, k1 = (m.lrot[0], m.lpos[0]), (m.lrot[-1], m.lpos[-1])
        r, p = rt.to_model(m.lrot[[0, -1]], m.lpos[[0, -1]])
        cr, cp = rt.to_clip(r, p, k0, k1, np.array([0.0, 1.0]))
        assert _angle(cr, m.lrot[[0, -1]]).max() < np.degrees(1e-4)
        np.testing.assert_allclose(cp, m.lpos[[0, -1]], atol=1e-5)


@pytest.mark.parametrize("variant", ["reoriented", "extra-joints", "z-up-metres", "mixamo-extra-reoriented-inches"])
def test_the_model_sees_the_same_motion_on_any_variant(variant: str, walk: Motion, model: rig.ModelRig) -> None:
    """Joint frames, inserted joints, moving extra joints, the up axis and the units of a rig
    change nothing the model sees (beyond float noise)."""
    rng = np.random.default_rng(1)
    plain = reorient(walk, np.random.default_rng(99))  # the retarget path, not the native one
    m = plain
    if variant == "reoriented":
        m = reorient(walk, rng)
    if variant in ("extra-joints", "mixamo-extra-reoriented-inches"):
        m = insert_joint(m, "Hips", "Pelvis", ["UpperLeg_L", "UpperLeg_R"], offset=(0.0, -3.0, 0.0))
        m = insert_joint(m, "Spine", "Spine1", ["Chest"])
        m = add_leaf(m, "UpperLeg_L", "ThighTwist_L", (10.0, 0.0, 0.0), rng)
        m = add_leaf(m, "Hand_R", "Index1_R", (5.0, 1.0, 0.0), rng)
    if variant == "z-up-metres":
        m = z_up(m, 0.01)
    if variant == "mixamo-extra-reoriented-inches":
        m = reorient(z_up(m, 1.0 / 2.54), rng)
        mix = dict(zip(BANDAI, CONVENTIONS["mixamo"], strict=True))
        m = renamed(m, [mix.get(n, "mixamorig:" + n) for n in m.names])
    want = _fit(plain, model)
    got = _fit(m, model)
    assert got.up_axis == ("z" if "z-up" in variant or "inches" in variant else "y")
    r0, p0 = want.to_model(plain.lrot, plain.lpos)
    r1, p1 = got.to_model(m.lrot, m.lpos)
    assert _angle(r1, r0).max() < 1e-4
    np.testing.assert_allclose(p1, p0, atol=1e-4)


def test_to_clip_writes_the_model_pose_onto_the_rig(model: rig.ModelRig, layout: Layout) -> None:
    """Generated model frames come back with the model joints' world rotations and the hips'
    world position, and extra joints keep their interpolated local rotations."""
    rng = np.random.default_rng(2)
    m = add_leaf(insert_joint(reorient(read_bvh(WAVE), rng), "Hips", "Pelvis", ["UpperLeg_L", "UpperLeg_R"]), "Head", "Hat", (0.0, 10.0, 0.0), rng)
    rt = _fit(m, model)
    mid = m.num_frames // 2
    r, p = rt.to_model(m.lrot[mid : mid + 5], m.lpos[mid : mid + 5])
    k0, k1 = (m.lrot[0], m.lpos[0]), (m.lrot[-1], m.lpos[-1])
    u = np.linspace(0.2, 0.6, 5)
    cr, cp = rt.to_clip(r, p, k0, k1, u)
    _, g_want = fk(m.lrot[mid : mid + 5], m.lpos[mid : mid + 5], m.parents)
    _, g_got = fk(cr, cp, m.parents)
    mapped = [int(c) for c in rt.rig.clip_of if c >= 0]
    np.testing.assert_allclose(g_got[:, mapped], g_want[:, mapped], atol=1e-6)
    hat = m.names.index("Hat")
    want_hat = quat.slerp(k0[0][hat], k1[0][hat], u[:, None])
    assert _angle(cr[:, hat], want_hat).max() < 1e-6


def test_up_axis_option_and_its_check(walk: Motion, model: rig.ModelRig) -> None:
    m = z_up(walk, 1.0)
    assert _fit(m, model, up="z").up_axis == "z"
    with pytest.raises(rig.RigError) as e:
        _fit(m, model, up="w")
    assert e.value.code == "invalid_up_axis"


def test_units_give_the_same_scale_free_fit(walk: Motion, model: rig.ModelRig) -> None:
    cm = _fit(walk, model)
    for s in (0.01, 0.1, 1 / 2.54, 10.0):
        other = _fit(z_up(walk, s), model)
        assert other.scale * s == pytest.approx(cm.scale, rel=1e-9)
        assert other.floor == pytest.approx(cm.floor, abs=1e-6)


def test_retarget_clip_for_training_data(layout: Layout) -> None:
    idle = read_bvh(REACTIDLE)
    lrot, lpos, present = rig.retarget_clip(idle, layout)
    assert lrot.shape == (int(np.floor((idle.num_frames - 1) * 30.0 / idle.fps + 1e-9)) + 1, 22, 4)
    assert not present[layout.names.index("Toes_L")] and not present[layout.names.index("Hand_R")]
    assert present[layout.names.index("Foot_L")]
    _, g = fk(lrot, lpos, layout.parents)
    # in model units, Y up, feet on the model's floor: the ankle's lowest point as Bandai's
    assert g[:, [16, 20], 1].min() == pytest.approx(rig.ANKLE_HEIGHT * 80.0665, abs=0.05)
    assert 70.0 < g[:, 1, 1].mean() < 100.0


# ---------------------------------------------------------------- resampling


def test_resample_matches_scipy_slerp_and_keeps_integer_frames() -> None:
    rng = np.random.default_rng(3)
    lrot = quat.normalize(rng.normal(size=(6, 3, 4)))
    lpos = rng.normal(size=(6, 3, 3))
    at = np.array([0.0, 0.25, 1.5, 2.0, 4.75, 5.0, 7.0, -1.0])
    r, p = resample(lrot, lpos, at)
    assert np.array_equal(r[[0, 3, 5]], lrot[[0, 2, 5]]) and np.array_equal(p[[0, 3, 5]], lpos[[0, 2, 5]])
    np.testing.assert_array_equal(r[6], lrot[5])  # clamped
    np.testing.assert_array_equal(r[7], lrot[0])
    for j in range(3):
        xyzw = np.roll(lrot[:, j], -1, axis=-1)
        ref = Slerp(np.arange(6), Rotation.from_quat(xyzw))(np.clip(at, 0, 5)).as_quat()
        assert _angle(r[:, j], np.roll(ref, 1, axis=-1)).max() < 1e-5
    np.testing.assert_allclose(p[1], 0.75 * lpos[0] + 0.25 * lpos[1])


@pytest.mark.parametrize("n, src, dst, want", [(30, 30.0, 30.0, 30), (59, 60.0, 30.0, 29), (119, 120.0, 30.0, 29), (9, 30.0, 120.0, 39), (1, 120.0, 30.0, 1)])
def test_frame_count_keeps_the_duration(n: int, src: float, dst: float, want: int) -> None:
    assert frame_count(n, src, dst) == want


# ---------------------------------------------------------------- the fit's memo


def test_the_fits_skeleton_tables_are_memoised_and_change_nothing(model: rig.ModelRig) -> None:
    """Retarget.fit keeps a rig map's index sets per skeleton (rig._fit_tables): a second fit on
    the same map, from the memo, equals a fit on a fresh map to the bit, and other position
    channels or End Sites get tables of their own."""
    m = insert_joint(renamed(read_bvh(WALK), CONVENTIONS["mixamo"]), "mixamorig:Hips", "Pelvis", ["mixamorig:LeftUpLeg", "mixamorig:RightUpLeg"])
    rm = rig.map_rig(m.names, m.parents, model)
    pos_ok = m.position_mask()
    fits = [rig.Retarget.fit(r, model, m.parents, m.lrot[k], m.lpos[k], m.end_sites, pos_ok)
            for r, k in ((rm, 0), (rm, -1), (rig.map_rig(m.names, m.parents, model), -1))]  # fmt: skip
    assert len(rm._tables) == 1
    memo, fresh = fits[1], fits[2]
    for f in ("up", "offset", "scale", "carrier", "_keep", "_sub_parents"):
        np.testing.assert_array_equal(getattr(memo, f), getattr(fresh, f))
    for f in ("mcol", "above", "plays", "chain"):
        np.testing.assert_array_equal(getattr(memo._cols, f), getattr(fresh._cols, f))
    r0, p0 = memo.to_model(m.lrot, m.lpos)
    r1, p1 = fresh.to_model(m.lrot, m.lpos)
    np.testing.assert_array_equal(r0, r1)
    np.testing.assert_array_equal(p0, p1)
    # position channels on the root alone: the root carries the hips, in tables of their own
    root_only = np.arange(m.num_joints) == 0
    other = rig.Retarget.fit(rm, model, m.parents, m.lrot[-1], m.lpos[-1], m.end_sites, root_only)
    assert memo.carrier == m.names.index("mixamorig:Hips")
    assert len(rm._tables) == 2 and other.carrier == 0 and other._cols.carrier == 0
    rig.Retarget.fit(rm, model, m.parents, m.lrot[-1], m.lpos[-1], {}, pos_ok)
    assert len(rm._tables) == 3


def test_position_mask_is_has_positions_of_every_joint() -> None:
    for path in (WALK, REACTIDLE, SALSA):
        m = read_bvh(path)
        mask = m.position_mask()
        assert mask.tolist() == [m.has_positions(j) for j in range(m.num_joints)]
        assert not mask.flags.writeable and m.position_mask() is mask
    bare = Motion(["a", "b"], np.array([-1, 0]), np.zeros((2, 3)), np.zeros((1, 2, 4)), np.zeros((1, 2, 3)), 1 / 30)
    assert bare.position_mask().tolist() == [True, False]
