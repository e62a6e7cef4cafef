"""service.rigs through the pipeline: foreign rigs, frame rates, units and up axes answered in
the client's own skeleton, channel layout and rate."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from dmin.motion import jit, quat
from dmin.motion.bvh import parse_bvh, read_bvh, write_bvh
from dmin.motion.clip import Motion
from dmin.motion.kinematics import fk
from dmin.motion.resample import resample
from dmin.motion.variants import BANDAI, CONVENTIONS, add_leaf, insert_joint, reorient, z_up
from dmin.service import rigs
from dmin.service.engine import Engine
from dmin.service.errors import APIError
from dmin.service.pipeline import Pipeline
from dmin.service.schemas import BVHClip, InterpolateRequest

ROOT = Path(__file__).resolve().parent.parent
WALK = ROOT / "service" / "examples" / "walk.bvh"
WAVE = ROOT / "service" / "examples" / "wave.bvh"
REACTIDLE = ROOT / "tests" / "fixtures" / "reactidle" / "001_acted_cut.bvh"
MARTIAL = ROOT / "tests" / "fixtures" / "cmu" / "martial_03_cut.bvh"
SALSA = ROOT / "tests" / "fixtures" / "cmu" / "salsa_01_cut.bvh"



def _bvh(m: Motion) -> BVHClip:
    return BVHClip(bvh=write_bvh(m))


def _split(path: Path, cut: int, gap: int) -> tuple[Motion, Motion]:
    m = read_bvh(path)
    return m.slice(0, cut), m.slice(cut + gap, m.num_frames)


def _world(resp: object, m: Motion) -> np.ndarray:
    t = resp.transition  # type: ignore[attr-defined]
    lrot = np.asarray(t.rotations, dtype=np.float64)
    lpos = np.broadcast_to(m.offsets, (len(lrot), m.num_joints, 3)).copy()
    lpos[:, 0] = np.asarray(t.root_positions)
    for name, p in t.joint_positions.items():
        lpos[:, m.names.index(name)] = np.asarray(p)
    return fk(lrot, lpos, m.parents)[1]


def test_idle_rig_in_metres_at_24_fps(pipeline: Pipeline) -> None:
    """A 19-joint metarig without hands or toes: the answer has its 19 joints, its channel
    layout and rate, in metres, and the seams reproduce the client's frames verbatim."""
    b, a = _split(REACTIDLE, 40, 24)
    text = REACTIDLE.read_text()
    req = InterpolateRequest(before=_bvh(b), after=_bvh(a), frames=24, output="bvh", include_context=True)
    r = pipeline.interpolate(req)
    assert (r.frames, r.frames_source, len(r.joints)) == (24, "request", 19)
    assert r.fps == pytest.approx(24.0, rel=1e-4) and r.trajectory_joint == "pelvis"
    rot = np.asarray(r.transition.rotations)
    assert rot.shape == (24, 19, 4)
    np.testing.assert_allclose(np.linalg.norm(rot, axis=-1), 1.0, atol=1e-5)
    out = parse_bvh(r.bvh)
    assert out.names == b.names and out.channels == b.channels and out.num_frames == b.num_frames + 24 + a.num_frames
    assert abs(out.frame_time - b.frame_time) < 1e-9
    # every joint of the input's header, in its order and channel layout
    head = text[: text.index("MOTION")]
    assert r.bvh.startswith(write_bvh(b)[: len(head) - 1][:200])
    g = _world(r, b)
    # metres: the pelvis stays within a metre of where the clip stood
    _, gb = fk(b.lrot[-1:], b.lpos[-1:], b.parents)
    assert np.abs(g[:, 0] - gb[0, 0]).max() < 1.0


def test_rates_and_the_gap_limit_in_seconds(pipeline: Pipeline) -> None:
    b, a = _split(MARTIAL, 80, 120)  # 120 fps: 1 s gap
    r = pipeline.interpolate(InterpolateRequest(before=_bvh(b), after=_bvh(a), frames=120))
    assert r.frames == 120 and np.asarray(r.transition.rotations).shape == (120, 43, 4)
    with pytest.raises(APIError) as e:
        pipeline.interpolate(InterpolateRequest(before=_bvh(b), after=_bvh(a), frames=361))
    assert e.value.code == "gap_too_long" and e.value.details["max"] == 360 and e.value.details["max_seconds"] == 3.0
    r = pipeline.interpolate(InterpolateRequest(before=_bvh(b), after=_bvh(a), frames=360, method="slerp"))
    assert r.frames == 360
    # the AIN's choice comes back in the clip's frames
    r = pipeline.interpolate(InterpolateRequest(before=_bvh(b), after=_bvh(a)))
    assert r.frames_source == "ain" and r.frames in [rigs.clip_frames(n, 120.0, 30.0) for n in pipeline.engine.classes]  # type: ignore[union-attr]
    length = pipeline.predict_length(_bvh(b), _bvh(a))
    assert length.classes == [rigs.clip_frames(n, 120.0, 30.0) for n in pipeline.engine.classes]  # type: ignore[union-attr]


@pytest.mark.parametrize("factor", [2, 4])
def test_faster_clips_give_the_30_fps_transition_at_shared_instants(pipeline: Pipeline, factor: int) -> None:
    """Bandai resampled to 60 and 120 fps: the model sees the same context, and the frames of
    the answer that fall on 30 fps instants are the 30 fps answer's."""
    b, a = read_bvh(WALK), read_bvh(WAVE)
    n = 20

    def fast(m: Motion) -> Motion:
        at = np.arange(0, (m.num_frames - 1) * factor + 1) / factor
        r, p = resample(m.lrot, m.lpos, at)
        return replace(m, lrot=r, lpos=p, frame_time=m.frame_time / factor)

    slow = pipeline.interpolate(InterpolateRequest(before=_bvh(b), after=_bvh(a), frames=n))
    quick = pipeline.interpolate(InterpolateRequest(before=_bvh(fast(b)), after=_bvh(fast(a)), frames=(n + 1) * factor - 1))
    assert quick.frames == (n + 1) * factor - 1
    got = np.asarray(quick.transition.rotations)[factor - 1 :: factor]
    want = np.asarray(slow.transition.rotations)
    assert got.shape == want.shape
    ang = np.degrees(2 * np.arccos(np.clip(np.abs((got * want).sum(-1)), 0, 1)))
    # the test model has random weights: float noise of the resampled context moves it a little
    assert ang.max() < 0.5
    np.testing.assert_allclose(
        np.asarray(quick.transition.trajectory)[factor - 1 :: factor], np.asarray(slow.transition.trajectory), atol=1e-3
    )


def _at_rate(m: Motion, fps: float) -> Motion:
    """``m`` resampled to ``fps`` from its first frame (motion.resample)."""
    at = np.arange(0.0, (m.num_frames - 1) * fps / m.fps * (1 + 1e-3)) * (m.fps / fps)  # frame times in text are rounded
    r, p = resample(m.lrot, m.lpos, at)
    return replace(m, lrot=r, lpos=p, frame_time=1.0 / fps)


def _angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Degrees between rotations given as rounded quaternions (normalised first: a rounded
    quaternion is 0.1-0.2 degrees from itself by the arccos of its squared norm)."""
    a, b = quat.normalize(np.asarray(a, dtype=np.float64)), quat.normalize(np.asarray(b, dtype=np.float64))
    return np.degrees(2 * np.arccos(np.clip(np.abs((a * b).sum(-1)), 0, 1)))


@pytest.mark.parametrize("frames", [20, None])
def test_an_after_clip_at_another_rate_is_read_at_the_before_clips(pipeline: Pipeline, frames: int | None) -> None:
    """A 30 fps walk and the wave at 60 fps, whose every second frame is the 30 fps wave's:
    the answer of the 30 fps pair, the gap, the AIN's choice and the echoed after clip counted
    in the before clip's frames."""
    b, a = read_bvh(WALK), read_bvh(WAVE)
    a60 = _at_rate(a, 2 * a.fps)
    reqs = [InterpolateRequest(before=_bvh(b), after=_bvh(x), frames=frames, output="bvh", include_context=True) for x in (a, a60)]
    same, mixed = (pipeline.interpolate(r) for r in reqs)
    assert (mixed.frames, mixed.frames_source, mixed.fps) == (same.frames, same.frames_source, same.fps)
    np.testing.assert_allclose(np.asarray(mixed.transition.rotations), np.asarray(same.transition.rotations), atol=1e-9)
    np.testing.assert_allclose(np.asarray(mixed.transition.trajectory), np.asarray(same.transition.trajectory), atol=1e-9)
    # The echoed after clip: the 60 fps clip's frames at 30 fps (written from numbers, the
    # 30 fps pair's are its own lines verbatim).
    got, want = parse_bvh(mixed.bvh or ""), parse_bvh(same.bvh or "")
    assert got.num_frames == want.num_frames == b.num_frames + same.frames + a.num_frames
    assert got.frame_time == want.frame_time
    np.testing.assert_allclose(got.lpos, want.lpos, atol=1e-5)
    assert _angles(got.lrot, want.lrot).max() < 1e-3
    length = pipeline.predict_length(_bvh(b), _bvh(a60))
    assert length == pipeline.predict_length(_bvh(b), _bvh(a))


def test_an_after_clip_at_an_uneven_rate(pipeline: Pipeline) -> None:
    """A 60 fps walk and the wave at 24 fps (every resampled frame between two of the 30 fps
    clip's): the transition in the walk's 60 fps frames, close to the all-60 fps pair's; the
    echoed wave at 60 fps, its first frame (the key) exact."""
    b, a = _at_rate(read_bvh(WALK), 60.0), read_bvh(WAVE)
    a24 = _at_rate(a, 24.0)
    ref = pipeline.interpolate(InterpolateRequest(before=_bvh(b), after=_bvh(_at_rate(a, 60.0)), frames=40))
    got = pipeline.interpolate(InterpolateRequest(before=_bvh(b), after=_bvh(a24), frames=40, output="bvh", include_context=True))
    assert got.frames == 40 and got.fps == pytest.approx(60.0, rel=1e-4)
    assert _angles(np.asarray(got.transition.rotations), np.asarray(ref.transition.rotations)).max() < 2.0
    echo = parse_bvh(got.bvh or "")
    after = echo.slice(b.num_frames + 40, echo.num_frames)
    assert after.num_frames == int(np.floor((a24.num_frames - 1) * 60.0 / 24.0 * (1 + 1e-3))) + 1
    assert echo.frame_time == pytest.approx(1 / 60, rel=1e-4)
    key = parse_bvh(write_bvh(a24))
    assert _angles(after.lrot[0], key.lrot[0]).max() < 1e-3


def test_clips_at_two_rates_need_both_in_range_and_a_budget(engine: Engine) -> None:
    """The after clip is resampled to the before clip's rate: both rates must be supported
    (whatever the method), and the budget counts its frames at that rate before any is made."""
    from dmin.service.clips import ClipLimits, WorkBudget

    b, a = read_bvh(WALK), read_bvh(WAVE)
    slow = replace(a, frame_time=0.25)  # 4 fps
    with pytest.raises(APIError) as e:
        Pipeline(engine).interpolate(InterpolateRequest(before=_bvh(b), after=_bvh(slow), frames=10, method="slerp"))
    assert e.value.code == "unsupported_frame_rate" and e.value.details["clip"] == "after"
    assert e.value.details["fps"] == pytest.approx(4.0)
    fast = _at_rate(b, 240.0)
    ten = replace(a, frame_time=0.1)  # the wave's frames 0.1 s apart: 24 times as many at 240 fps
    joints, ft = b.num_joints, parse_bvh(write_bvh(fast)).frame_time  # the text's frame time
    at240 = int(np.floor((a.num_frames - 1) * 0.1 / ft * (1 + 1e-3))) + 1
    cost = joints * (fast.num_frames + at240 + 60)
    req = InterpolateRequest(before=_bvh(fast), after=_bvh(ten), frames=60, method="slerp")
    ok = Pipeline(engine, ClipLimits(work=WorkBudget(max_work=cost))).interpolate(req)
    assert ok.frames == 60
    over = Pipeline(engine, ClipLimits(work=WorkBudget(max_work=cost - 1))).interpolate_batch([req])[0]
    assert isinstance(over, APIError) and over.code == "too_much_work" and over.details["work"] == cost


def test_foreign_variants_of_one_motion_agree(pipeline: Pipeline) -> None:
    """The same motion as a Mixamo rig with a pelvis and a finger inserted, other joint frames,
    Z up, in metres: the transition's world positions are those of the plain (re-oriented)
    rig's transition, converted."""
    b0, a0 = read_bvh(WALK), read_bvh(WAVE)
    mix = dict(zip(BANDAI, CONVENTIONS["mixamo"], strict=True))

    def variant(m: Motion) -> Motion:
        v = insert_joint(m, "Hips", "Pelvis", ["UpperLeg_L", "UpperLeg_R"], offset=(0.0, -2.0, 0.0))
        v = add_leaf(v, "Hand_L", "Index1_L", (4.0, 0.0, 0.0), np.random.default_rng(0))
        v = reorient(z_up(v, 0.01), np.random.default_rng(1))  # one seed: one skeleton for both clips
        return replace(v, names=[mix.get(n, "mixamorig:" + n) for n in v.names])

    plain_b, plain_a = reorient(b0, np.random.default_rng(5)), reorient(a0, np.random.default_rng(5))
    want = pipeline.interpolate(InterpolateRequest(before=_bvh(plain_b), after=_bvh(plain_a), frames=30))
    vb, va = parse_bvh(write_bvh(variant(b0))), parse_bvh(write_bvh(variant(a0)))  # joints in file order
    got = pipeline.interpolate(InterpolateRequest(before=_bvh(vb), after=_bvh(va), frames=30))
    assert got.joints == vb.names and "mixamorig:Index1_L" in got.joints and "mixamorig:Pelvis" in got.joints
    gw = _world(want, plain_b)
    gg = _world(got, vb)
    u = quat.between(np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]))
    gg = quat.mul_vec(u, gg) * 100.0  # back to Y up, centimetres
    for name in ("Hips", "Head", "Foot_L", "Toes_R", "Hand_R"):
        np.testing.assert_allclose(gg[:, vb.names.index(mix[name])], gw[:, plain_b.names.index(name)], atol=0.05)


def test_not_humanoid_and_bad_maps_are_422(pipeline: Pipeline) -> None:
    b, a = read_bvh(WALK), read_bvh(WAVE)
    rename = {"UpperLeg_L": "Tentacle_1", "UpperLeg_R": "Tentacle_2"}

    def odd(m: Motion) -> BVHClip:
        return _bvh(replace(m, names=[rename.get(n, n) for n in m.names]))

    with pytest.raises(APIError) as e:
        pipeline.interpolate(InterpolateRequest(before=odd(b), after=odd(a), frames=10))
    assert e.value.code == "not_humanoid" and e.value.details["missing_roles"] == ["upper_leg_l", "upper_leg_r"]
    ok = pipeline.interpolate(
        InterpolateRequest(before=odd(b), after=odd(a), frames=10, joint_map={"Tentacle_1": "UpperLeg_L", "Tentacle_2": "UpperLeg_R"})
    )
    assert ok.frames == 10
    with pytest.raises(APIError) as e:
        pipeline.interpolate(
            InterpolateRequest(before=odd(b), after=odd(a), frames=10, joint_map={"Tentacle_1": "UpperLeg_L", "Tentacle_2": "UpperLeg_L"})
        )
    assert e.value.code == "invalid_joint_map"
    with pytest.raises(APIError) as e:
        pipeline.interpolate(InterpolateRequest(before=_bvh(b), after=_bvh(a), frames=10, joint_map={"Wing": "Head"}))
    assert e.value.code == "invalid_joint_map" and e.value.details["unknown"] == ["Wing"]


def test_up_axis_option(pipeline: Pipeline) -> None:
    b, a = read_bvh(WALK), read_bvh(WAVE)
    zb, za = z_up(b, 1.0), z_up(a, 1.0)
    auto = pipeline.interpolate(InterpolateRequest(before=_bvh(zb), after=_bvh(za), frames=10))
    forced = pipeline.interpolate(InterpolateRequest(before=_bvh(zb), after=_bvh(za), frames=10, up="z"))
    np.testing.assert_array_equal(np.asarray(auto.transition.rotations), np.asarray(forced.transition.rotations))
    # the model's own joints in a Z-up world are turned upright, not read lying down
    ya = pipeline.interpolate(InterpolateRequest(before=_bvh(reorient(b, np.random.default_rng(2))), after=_bvh(reorient(a, np.random.default_rng(2))), frames=10))
    g = _world(auto, zb)
    assert np.ptp(g[:, zb.names.index("Head"), 2]) < 20.0 and g[:, zb.names.index("Head"), 2].min() > 100.0
    assert ya.frames == 10


@pytest.mark.skipif(not jit.enable(), reason="numba is not installed (the jit extra)")
@pytest.mark.parametrize("path, cut, gap", [(REACTIDLE, 40, 24), (SALSA, 60, 45), (MARTIAL, 80, 120)])
def test_compiled_rig_step_answers_as_numpy(pipeline: Pipeline, path: Path, cut: int, gap: int) -> None:
    """A foreign rig's whole answer (JSON and BVH) is the same with the compiled kernels as with
    the plain numpy functions (DMIN_JIT=false)."""
    b, a = _split(path, cut, gap)
    req = InterpolateRequest(before=_bvh(b), after=_bvh(a), frames=gap, output="bvh", include_context=True)
    got = pipeline.interpolate(req)
    jit.disable()
    try:
        want = pipeline.interpolate(req)
    finally:
        jit.enable()
    np.testing.assert_allclose(np.asarray(got.transition.rotations), np.asarray(want.transition.rotations), atol=1e-6)
    np.testing.assert_allclose(np.asarray(got.transition.root_positions), np.asarray(want.transition.root_positions), atol=1e-4)
    gb, wb = parse_bvh(got.bvh), parse_bvh(want.bvh)
    np.testing.assert_allclose(gb.lpos, wb.lpos, atol=1e-3)
    assert np.abs(quat.dot(gb.lrot, wb.lrot)).min() > 1 - 1e-6


BANDAI_WALK = ROOT / "tests" / "fixtures" / "bandai" / "dataset-2_walk_normal_010.bvh"
SHIPPED = ROOT / "service" / "models"


@pytest.fixture(scope="module")
def shipped() -> Iterator[Pipeline]:
    """The shipped models: where the IK holds a foot depends on the contacts the generator
    predicts, which the test exports' random weights do not."""
    with Engine(SHIPPED / "dmin-generator.onnx", SHIPPED / "dmin-ain.onnx") as e:
        yield Pipeline(e)


@pytest.mark.parametrize("cut", [108, 174])
def test_the_ik_holds_the_clients_own_feet(shipped: Pipeline, monkeypatch: pytest.MonkeyPatch, cut: int) -> None:
    """A rig with other leg proportions than the model's (a shorter thigh, a longer shin): the
    leg solve sees the client's bones, so a foot planted at the seam stays where the client's
    foot stood. Solved on the model's own bones, the same rotations move the client's foot."""
    pipeline = shipped
    w = read_bvh(BANDAI_WALK)
    off, lpos = w.offsets.copy(), w.lpos.copy()
    for side in "LR":
        for name, f in ((f"LowerLeg_{side}", 0.75), (f"Foot_{side}", 1.3)):
            j = w.names.index(name)
            off[j] *= f
            lpos[:, j] *= f
    m = reorient(replace(w, offsets=off, lpos=lpos), np.random.default_rng(0))
    _, g = fk(m.lrot, m.lpos, m.parents)
    foot = m.names.index("Foot_R")
    assert np.linalg.norm(np.diff(g[cut - 3 : cut, foot][:, [0, 2]], axis=0), axis=-1).max() < 0.6  # planted

    def drift() -> float:
        req = InterpolateRequest(before=_bvh(m.slice(0, cut)), after=_bvh(m.slice(cut + 20, m.num_frames)), frames=20, ik=True)
        first = _world(pipeline.interpolate(req), m)[0, foot]
        return float(np.linalg.norm((first - g[cut - 1, foot])[[0, 2]]))

    assert drift() < 0.05
    from dmin.motion import rig

    monkeypatch.setattr(rig.Retarget, "proportions", lambda self, r, p: self.model.offsets.copy())
    assert drift() > 0.3
