"""The service's numpy side: equal to the motion core's definitions, and its checks."""

from __future__ import annotations

import glob
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from dmin.motion import quat
from dmin.motion.bvh import BVHError, BVHLimits, parse_bvh, write_bvh
from dmin.motion.clipjson import motion_to_clip
from dmin.motion.image import Layout, context_image, make_window, read_transition
from dmin.service.body import _WALK_BUDGET, _WALK_FROM, _depth_of, json_depth, load_json
from dmin.service.bvhcodec import BVHCodec
from dmin.service.clips import ClipLimits, check_pair, match_skeleton
from dmin.service.engine import Engine
from dmin.service.errors import APIError
from dmin.service.pipeline import Pipeline
from dmin.service.schemas import BVHClip, InterpolateRequest
from dmin.service.window import context_images

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "service" / "examples"
WALK, WAVE = (EXAMPLES / "walk.bvh").read_text(), (EXAMPLES / "wave.bvh").read_text()
FIXTURE_BVHS = sorted(glob.glob(str(ROOT / "tests" / "fixtures" / "bandai" / "*.bvh"))) + [
    str(EXAMPLES / "walk.bvh")
]



def _req(**kw: object) -> InterpolateRequest:
    base = {"before": BVHClip(bvh=WALK), "after": BVHClip(bvh=WAVE), "frames": 30}
    return InterpolateRequest(**{**base, **kw})


def _same_rotation(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(np.abs(np.sum(a * b, axis=-1)) - 1.0).max())


# ---------------------------------------------------------------- BVH codec


@pytest.mark.parametrize("path", FIXTURE_BVHS, ids=lambda p: Path(p).name)
def test_codec_reads_like_read_bvh(path: str) -> None:
    text = Path(path).read_text()
    ref = parse_bvh(text)
    codec = BVHCodec()
    first = codec.read(text, BVHLimits())  # header not cached yet: read_bvh itself
    fast = codec.read(text, BVHLimits())  # cached header: the codec's own frame reader
    for p in (first, fast):
        assert p.total == ref.num_frames and p.start == 0
        np.testing.assert_array_equal(p.motion.lrot, ref.lrot)
        np.testing.assert_array_equal(p.motion.lpos, ref.lpos)
        assert p.motion.names == ref.names and p.motion.channels == ref.channels
        assert p.motion.frame_time == ref.frame_time
    last = codec.read(text, BVHLimits(), ("last", 10))
    k = min(10, ref.num_frames)
    assert last.start == ref.num_frames - k and last.motion.num_frames == k
    np.testing.assert_array_equal(last.motion.lpos, ref.lpos[-k:])
    assert _same_rotation(last.motion.lrot, ref.lrot[-k:]) < 1e-12


@pytest.mark.parametrize("path", FIXTURE_BVHS, ids=lambda p: Path(p).name)
def test_codec_writes_like_write_bvh(path: str) -> None:
    text = Path(path).read_text()
    codec = BVHCodec()
    p = codec.read(text, BVHLimits())
    m = p.motion
    mine = codec.write(p.skeleton, m.frame_time, codec.frame_lines(p.skeleton, m.lrot, m.lpos))
    theirs = write_bvh(m)
    assert mine.split("MOTION", 1)[1] == theirs.split("MOTION", 1)[1]
    back = parse_bvh(mine)
    np.testing.assert_allclose(back.lpos, m.lpos, atol=1e-5)
    assert _same_rotation(back.lrot, m.lrot) < 1e-9


@pytest.mark.parametrize(
    "mutate, line",
    [
        (lambda t: t.replace("Frames:\t41", "Frames:\t42"), None),
        (lambda t: t[: t.rindex("\n", 0, len(t) - 2)] + "\n", None),
        (lambda t: t.replace("0.000000 0.000000", "0.000000 nan", 1) if "MOTION" in t else t, None),
        (lambda t: t.replace("\n", "\n\n").replace("HIERARCHY\n\n", "HIERARCHY\n"), None),
    ],
)
def test_codec_bad_frames_go_to_read_bvh(mutate, line) -> None:
    codec = BVHCodec()
    codec.read(WALK, BVHLimits())  # cache the header
    bad = mutate(WALK)
    try:
        expected = parse_bvh(bad)
    except BVHError as exc:
        with pytest.raises(BVHError) as got:
            codec.read(bad, BVHLimits(), ("last", 10))
        assert str(got.value) == str(exc)
    else:  # read_bvh accepts it (blank lines): so must the codec, with the same frames
        got = codec.read(bad, BVHLimits())
        np.testing.assert_array_equal(got.motion.lpos, expected.lpos)


def test_codec_garbage_in_an_unread_frame_is_an_error() -> None:
    codec = BVHCodec()
    codec.read(WALK, BVHLimits())
    lines = WALK.split("\n")
    i = lines.index("MOTION") + 5  # a frame the transition does not read
    lines[i] = lines[i].replace("0.000000", "zero", 1)
    with pytest.raises(BVHError, match="not a number"):
        codec.read("\n".join(lines), BVHLimits(), ("last", 10))


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.int64)  # -0.0 != 0.0 here


def test_read_many_equals_read_one_by_one() -> None:
    texts = [Path(p).read_text() for p in FIXTURE_BVHS] + [WAVE, WALK.replace("Frames:", "Frames: x", 1)]
    jobs = [(t, k) for t in texts for k in (None, ("last", 10), ("first", 10))]
    codec = BVHCodec()
    for t in texts[:-1]:
        codec.read(t, BVHLimits())  # the headers are cached: the batched path
    many = codec.read_many(jobs, BVHLimits())
    for (text, keep), got in zip(jobs, many, strict=True):
        try:
            one = BVHCodec().read(text, BVHLimits(), keep)  # a fresh codec: read_bvh's path
        except BVHError as exc:
            assert isinstance(got, BVHError) and str(got) == str(exc)
            continue
        assert not isinstance(got, BVHError)
        assert (got.total, got.start) == (one.total, one.start)
        np.testing.assert_array_equal(got.motion.lpos, one.motion.lpos)
        assert _same_rotation(got.motion.lrot, one.motion.lrot) < 1e-15
        # a clip converted with others equals that clip converted alone, to the bit
        alone = codec.read(text, BVHLimits(), keep)
        np.testing.assert_array_equal(_bits(got.motion.lrot), _bits(alone.motion.lrot))


# ---------------------------------------------------------------- context images, decode


def test_context_images_equal_make_window() -> None:
    a, b = parse_bvh(WALK), parse_bvh(WAVE)
    lay = Layout.from_skeleton(a.names, a.parents, a.offsets)
    w = make_window(a.lrot, a.lpos, b.lrot, b.lpos, 30, lay)
    r = np.concatenate([a.lrot[-10:], b.lrot[:10]])[None]
    p = np.concatenate([a.lpos[-10:], b.lpos[:10]])[None]
    img, xf, ref_lpos, legs = context_images(np.repeat(r, 3, 0), np.repeat(p, 3, 0), lay, 9)
    for k in range(3):
        np.testing.assert_allclose(img[k], context_image(w, lay), atol=1e-5)
        np.testing.assert_allclose(xf.rot[k], w.xf.rot, atol=1e-12)
        np.testing.assert_allclose(xf.pos[k], w.xf.pos, atol=1e-9)
        np.testing.assert_allclose(ref_lpos[k], w.ref_lpos, atol=1e-9)
    from dmin.motion.kinematics import fk

    _, gpos = fk(r[0], p[0], lay.parents)
    np.testing.assert_allclose(legs[0], gpos[:, lay.leg_joints], atol=1e-9)


def test_pipeline_equals_make_window_and_read_transition(pipeline: Pipeline, engine: Engine) -> None:
    """Without IK, the batched pipeline gives what the motion core's per-window functions give."""
    a, b = parse_bvh(WALK), parse_bvh(WAVE)
    lay = engine.layout
    for n in (1, 7, 30, lay.max_gap):
        w = make_window(a.lrot, a.lpos, b.lrot, b.lpos, n, lay)
        out = engine.generate(w.canvas[None], w.mask[None])[0]
        lrot, lpos, _ = read_transition(w, out, lay)
        resp = pipeline.interpolate(_req(frames=n, ik=False))
        got = np.asarray(resp.transition.rotations)
        assert got.shape == (n, lay.num_joints, 4)
        assert _same_rotation(got, lrot) < 1e-5
        np.testing.assert_allclose(np.asarray(resp.transition.root_positions), lpos[:, 0], atol=1e-4)
        np.testing.assert_allclose(
            np.asarray(resp.transition.joint_positions["Hips"]), lpos[:, lay.root], atol=1e-4
        )


def test_batch_equals_singles(pipeline: Pipeline) -> None:
    reqs = [_req(frames=n, ik=ik) for n in (10, 30, 10, 45) for ik in (False, True)]
    batch = pipeline.interpolate_batch(reqs)
    for r, got in zip(reqs, batch, strict=True):
        one = pipeline.interpolate(r)
        a, b = np.asarray(one.transition.rotations), np.asarray(got.transition.rotations)
        # CCD stops when the whole batch meets its tolerance, so IK results agree to that.
        assert _same_rotation(a, b) < (1e-3 if r.ik else 1e-5)  # float32 batched kernels


def ik_tolerance(engine: Engine) -> float:
    """The leg IK's tolerance on the model's skeleton: ik.fix.TOLERANCE, given for a leg of
    ik.contacts.LEG_LENGTH, scaled by this leg's length (as fix_legs scales it)."""
    from dmin.ik.contacts import LEG_LENGTH
    from dmin.ik.fix import TOLERANCE

    off = np.asarray(engine.layout.offsets)
    leg = np.mean([sum(float(np.linalg.norm(off[j])) for j in c[1:3]) for c in engine.layout.legs])
    return TOLERANCE * leg / LEG_LENGTH


def ik_angle_bound(engine: Engine) -> float:
    """Degrees: the angle that moves the shortest bone of the leg chains by twice the IK's
    tolerance, the most a joint of two solutions within the tolerance of one target differs."""
    off = np.asarray(engine.layout.offsets)
    shortest = min(float(np.linalg.norm(off[j])) for chain in engine.layout.legs for j in chain[1:])
    return float(np.degrees(2 * ik_tolerance(engine) / shortest))


def test_split_batch_is_the_same_batch(onnx_pair: tuple[Path, Path], request: pytest.FixtureRequest) -> None:
    from dmin.service.engine import SPLIT_BATCH

    e = Engine(*onnx_pair, batch_threads=3)
    request.addfinalizer(e.close)
    e.warm_up()
    sizes: list[int] = []
    real = e._run_generator
    e._run_generator = lambda c, m: sizes.append(len(c)) or real(c, m)  # type: ignore[method-assign]
    p = Pipeline(e, self_check=False)  # the batches' sizes, without the stretches
    reqs = [_req(frames=n) for n in (5, 30, 45, 90)] * (SPLIT_BATCH // 4) + [_req(frames=7)]
    whole = p.interpolate_batch(reqs)
    assert sizes == [len(reqs)]
    split = p.interpolate_batch(reqs, batch_request=True)
    assert sorted(sizes[1:]) == [3, 3, 3]  # 9 items in 3 parallel chunks
    p.interpolate_batch(reqs[: SPLIT_BATCH - 1], batch_request=True)  # too small to split
    assert sizes[-1] == SPLIT_BATCH - 1
    for a, b in zip(whole, split, strict=True):
        np.testing.assert_array_equal(np.asarray(a.transition.rotations), np.asarray(b.transition.rotations))


def test_pipelined_batch_is_the_same_batch(onnx_pair: tuple[Path, Path], request: pytest.FixtureRequest) -> None:
    from dmin.service.pipeline import PIPELINE_MIN

    e = Engine(*onnx_pair, batch_threads=2)
    request.addfinalizer(e.close)
    e.warm_up()
    assert e.can_overlap
    chunks: list[int] = []
    real = e.submit
    e.submit = lambda c, m: chunks.append(len(c)) or real(c, m)  # type: ignore[method-assign]
    p = Pipeline(e, self_check=False)  # the batches' sizes, without the stretches
    bad = BVHClip(bvh=WALK.replace("Frames:", "Frames: x", 1))
    kinds = [
        _req(frames=30, ik=False, output="bvh"),
        _req(frames=None, ik=False),  # the AIN chooses
        _req(frames=12, method="slerp"),
        _req(frames=45, ik=False, before=BVHClip(bvh=WAVE), after=BVHClip(bvh=WALK)),
        _req(frames=30, before=bad),
        _req(frames=20, ik=False, include_context=True, output="bvh"),
        _req(frames=30),  # with IK
    ]
    reqs = (kinds * PIPELINE_MIN)[: PIPELINE_MIN + 3]
    whole = p.interpolate_batch(reqs)  # separate requests: one batch, never pipelined
    assert chunks == []
    handed: list[tuple[int, object]] = []
    piped = p.interpolate_batch(reqs, batch_request=True, on_result=lambda k, r: handed.append((k, r)))
    # every result handed over once, chunk by chunk, as the very object returned
    assert sorted(k for k, _ in handed) == list(range(len(reqs)))
    assert all(piped[k] is r for k, r in handed)
    assert len(chunks) >= 2 and sum(chunks) == sum(r.method == "dmin" and r.before != bad for r in reqs)
    for r, a, b in zip(reqs, whole, piped, strict=True):
        if isinstance(a, Exception):
            assert isinstance(a, APIError) and isinstance(b, APIError) and (a.code, a.message) == (b.code, b.message)
            continue
        assert not isinstance(b, Exception)
        assert (a.frames, a.frames_source, a.method) == (b.frames, b.frames_source, b.method)
        ra, rb = np.asarray(a.transition.rotations), np.asarray(b.transition.rotations)
        if r.ik and r.method == "dmin":
            # CCD stops when its whole batch meets the tolerance, so chunks agree to that
            # (ik_angle_bound), not bit for bit.
            unit = lambda q: q / np.linalg.norm(q, axis=-1, keepdims=True)  # noqa: E731 - 6 decimals
            angle = np.degrees(2 * np.arccos(np.clip(np.abs(np.sum(unit(ra) * unit(rb), axis=-1)), 0.0, 1.0)))
            assert angle.max() <= ik_angle_bound(e), (angle.max(), ik_angle_bound(e))
        else:
            np.testing.assert_array_equal(ra, rb)
            assert a.bvh == b.bvh
        assert "generator" in b.timing_ms or r.method == "slerp"


def test_a_failing_result_hook_changes_no_result(pipeline: Pipeline) -> None:
    def boom(k: int, r: object) -> None:
        raise RuntimeError("hook")

    reqs = [_req(frames=12), _req(frames=5, method="slerp")]
    plain = pipeline.interpolate_batch(reqs)
    hooked = pipeline.interpolate_batch(reqs, on_result=boom)
    for a, b in zip(plain, hooked, strict=True):
        assert not isinstance(b, Exception)
        np.testing.assert_array_equal(np.asarray(a.transition.rotations), np.asarray(b.transition.rotations))  # type: ignore[union-attr]


def test_shared_clips_parse_once_and_change_nothing(pipeline: Pipeline, monkeypatch: pytest.MonkeyPatch) -> None:
    bad = BVHClip(bvh=WALK.replace("Frames:", "Frames: x", 1))
    reqs = [
        _req(frames=30, output="bvh"),
        _req(frames=10, include_context=True, output="bvh"),  # the context window too: shared
        _req(frames=45, before=BVHClip(bvh=WAVE), after=BVHClip(bvh=WALK)),
        _req(frames=30, before=bad),
        _req(frames=30, before=bad),
        _req(frames=30, output="bvh"),
    ]
    alone = pipeline.interpolate_batch(reqs)
    calls: list[tuple] = []
    real = pipeline.codec.read_many
    monkeypatch.setattr(pipeline.codec, "read_many", lambda jobs, lim: calls.extend(jobs) or real(jobs, lim))
    shared = pipeline.interpolate_batch(reqs, batch_request=True)
    # walk/wave as before/after with the 10-frame keep (include_context echoes the clients' own
    # frame lines, so it converts no more), wave as before, walk as after, and the bad clip: 5
    # reads for 12 clips.
    assert len(calls) == 5
    for a, b in zip(alone, shared, strict=True):
        if isinstance(a, Exception):
            assert isinstance(b, APIError) and isinstance(a, APIError) and a.code == b.code and a.message == b.message
            continue
        assert not isinstance(b, Exception)
        assert b.bvh == a.bvh
        np.testing.assert_array_equal(np.asarray(b.transition.rotations), np.asarray(a.transition.rotations))

def test_unit_quaternions_and_seams(pipeline: Pipeline) -> None:
    resp = pipeline.interpolate(_req(frames=20))
    rot = np.asarray(resp.transition.rotations)
    np.testing.assert_allclose(np.linalg.norm(rot, axis=-1), 1.0, atol=1e-5)
    assert resp.frames == 20 and resp.ik_applied and resp.trajectory_joint == "Hips"
    assert set(resp.transition.joint_positions) == {"Hips"}
    assert {"parse", "prepare", "generator", "decode", "ik", "output", "total"} <= set(resp.timing_ms)


def test_ain_chooses_a_class(pipeline: Pipeline, engine: Engine) -> None:
    resp = pipeline.interpolate(_req(frames=None, ik=False))
    assert resp.frames_source == "ain" and resp.frames in engine.classes
    r = pipeline.predict_length(BVHClip(bvh=WALK), BVHClip(bvh=WAVE))
    assert r.frames in r.classes and abs(sum(r.probabilities) - 1.0) < 1e-4
    assert r.frames == resp.frames


def test_short_clips_are_padded(pipeline: Pipeline) -> None:
    """A clip shorter than the context repeats its edge frame: the first frame of a short
    before clip, the last of a short after clip. The same clips padded by hand (long enough to
    need nothing) give the same transition and the same AIN answer; padding with the other edge
    does not (the AIN reads every context frame; the generator leans on the keys)."""
    walk, wave = parse_bvh(WALK), parse_bvh(WAVE)
    c = pipeline.context
    # Frames far apart, so that the two edges differ.
    before = walk.with_frames(walk.lrot[[5, 15, 25]], walk.lpos[[5, 15, 25]])
    after = wave.with_frames(wave.lrot[[0, 20, 40]], wave.lpos[[0, 20, 40]])

    def padded(m: object, at_start: bool, edge: int) -> BVHClip:
        r, p = m.lrot, m.lpos  # type: ignore[attr-defined]
        rr, pp = np.repeat(r[[edge]], c + 2 - len(r), 0), np.repeat(p[[edge]], c + 2 - len(r), 0)
        r, p = (np.concatenate([rr, r]), np.concatenate([pp, p])) if at_start else (np.concatenate([r, rr]), np.concatenate([p, pp]))
        return BVHClip(bvh=write_bvh(m.with_frames(r, p)))  # type: ignore[attr-defined]

    def run(b: BVHClip, a: BVHClip) -> tuple[np.ndarray, np.ndarray]:
        resp = pipeline.interpolate(_req(before=b, after=a, frames=12, ik=False))
        assert resp.frames == 12
        return np.asarray(resp.transition.rotations), np.asarray(pipeline.predict_length(b, a).probabilities)

    rot, probs = run(BVHClip(bvh=write_bvh(before)), BVHClip(bvh=write_bvh(after)))
    right_rot, right_probs = run(padded(before, True, 0), padded(after, False, -1))
    # float32 inference and BVH's six decimals: the same input to ~0.1 degree at most.
    assert _same_rotation(rot, right_rot) < 1e-5
    np.testing.assert_allclose(probs, right_probs, atol=1e-5)
    for wrong in (run(padded(before, True, -1), padded(after, False, -1)), run(padded(before, True, 0), padded(after, False, 0))):
        assert np.abs(probs - wrong[1]).max() > 1e-4


# ---------------------------------------------------------------- skeleton matching


def _renamed(text: str, mapping: dict[str, str]) -> str:
    for old, new in mapping.items():
        text = text.replace(f"JOINT {old}\n", f"JOINT {new}\n")
    return text


def test_joint_map_renames(pipeline: Pipeline) -> None:
    mapping = {"Hips": "pelvis", "Foot_L": "l_foot"}
    before, after = _renamed(WALK, mapping), _renamed(WAVE, mapping)
    # The rig recognition finds the renamed joints by role; joint_map says the same explicitly.
    found = pipeline.interpolate(_req(before=BVHClip(bvh=before), after=BVHClip(bvh=after)))
    inverse = {v: k for k, v in mapping.items()}
    resp = pipeline.interpolate(_req(before=BVHClip(bvh=before), after=BVHClip(bvh=after), joint_map=inverse))
    assert resp.joints[1] == "pelvis" and resp.trajectory_joint == "pelvis"
    plain = pipeline.interpolate(_req())
    for r in (found, resp):
        np.testing.assert_array_equal(np.asarray(r.transition.rotations), np.asarray(plain.transition.rotations))
    with pytest.raises(APIError, match="does not have"):
        pipeline.interpolate(_req(joint_map={"nope": "Hips"}))
    assert pipeline.engine is not None
    with pytest.raises(APIError) as e:  # two clip joints onto one name: that name, only it
        match_skeleton(parse_bvh(WALK), pipeline.engine.layout, {"Spine": "Hips"})
    assert (e.value.status, e.value.code) == (422, "invalid_joint_map") and e.value.details == {"duplicates": ["Hips"]}


def test_scaled_skeleton_gives_a_scaled_transition(pipeline: Pipeline) -> None:
    """A character twice the size: the root path scales, the rotations stay (uniform scale)."""
    a, b = parse_bvh(WALK), parse_bvh(WAVE)

    def big(m):
        m2 = m.with_frames(m.lrot, m.lpos * 2.0)
        m2.offsets = m.offsets * 2.0
        return BVHClip(bvh=write_bvh(m2))

    small = pipeline.interpolate(_req(ik=False))
    large = pipeline.interpolate(_req(before=big(a), after=big(b), ik=False))
    assert (
        _same_rotation(np.asarray(small.transition.rotations), np.asarray(large.transition.rotations)) < 1e-4
    )
    np.testing.assert_allclose(
        np.asarray(large.transition.trajectory), 2 * np.asarray(small.transition.trajectory), atol=1e-2
    )


def test_leg_scale_measures_thigh_and_shin(pipeline: Pipeline, engine: Engine) -> None:
    """The clip's size is its leg length, hip to knee to foot: a character with short thighs and
    long shins is scaled by the whole leg (measured here independently, from the last frame's
    bone vectors), not by either bone."""
    import time

    from dmin.service.intake import Submitted
    from dmin.service.runner import Job

    lay = engine.layout
    m = parse_bvh(WALK)
    knees, feet = [c[1] for c in lay.legs], [c[2] for c in lay.legs]
    lpos, offsets = m.lpos.copy(), m.offsets.copy()
    lpos[:, knees] *= 0.6  # the thigh: the knee's offset from the hip
    lpos[:, feet] *= 1.5  # the shin: the foot's offset from the knee
    offsets[knees] *= 0.6
    offsets[feet] *= 1.5
    odd = m.with_frames(m.lrot, lpos)
    odd.offsets = offsets
    bone = lambda p, js: np.linalg.norm(p[js], axis=-1)  # noqa: E731
    clip_leg = float(np.mean(bone(lpos[-1], knees) + bone(lpos[-1], feet)))
    model_leg = float(np.mean(bone(np.asarray(lay.offsets), knees) + bone(np.asarray(lay.offsets), feet)))
    job = Job(0, time.perf_counter())
    (fit,) = pipeline.fit([Submitted(job, _req(before=BVHClip(bvh=write_bvh(odd)), after=BVHClip(bvh=write_bvh(odd))))])
    assert job.error is None
    assert fit.match.scale == pytest.approx(model_leg / clip_leg, rel=1e-9)
    assert abs(fit.match.scale - 1.0) > 0.05  # the proportions changed the leg's length


def test_slerp_on_any_skeleton(pipeline: Pipeline) -> None:
    tiny = """HIERARCHY
ROOT root
{
\tOFFSET 0 0 0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\tJOINT tip
\t{
\t\tOFFSET 0 10 0
\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t\tEnd Site
\t\t{
\t\t\tOFFSET 0 5 0
\t\t}
\t}
}
MOTION
Frames: 2
Frame Time: 0.04
0 0 0 0 0 0 0 0 0
10 0 0 0 0 0 90 0 0
"""
    after = tiny.replace("0 0 0 0 0 0 0 0 0\n10 0 0 0 0 0 90 0 0", "30 0 0 0 0 0 0 0 0\n40 0 0 0 0 0 0 0 0")
    with pytest.raises(APIError) as e:
        pipeline.interpolate(InterpolateRequest(before=BVHClip(bvh=tiny), after=BVHClip(bvh=after), frames=3))
    assert e.value.code == "not_humanoid"
    with pytest.raises(APIError) as e:
        pipeline.interpolate(
            InterpolateRequest(before=BVHClip(bvh=tiny), after=BVHClip(bvh=after), method="slerp")
        )
    assert e.value.code == "frames_required"
    resp = pipeline.interpolate(
        InterpolateRequest(
            before=BVHClip(bvh=tiny),
            after=BVHClip(bvh=after),
            frames=3,
            method="slerp",
            output="bvh",
            include_context=True,
        )
    )
    traj = np.asarray(resp.transition.trajectory)
    np.testing.assert_allclose(traj[:, 0], [15, 20, 25], atol=1e-9)  # LERP between 10 and 30
    assert resp.fps == 25 and not resp.ik_applied
    out = parse_bvh(resp.bvh)
    assert out.num_frames == 7 and out.frame_time == pytest.approx(0.04)


def test_pair_checks() -> None:
    a = parse_bvh(WALK)
    b = a.with_frames(a.lrot, a.lpos)
    b.frame_time = 1 / 60
    check_pair(a, b)  # another rate is no mismatch: the intake resamples the after clip
    c = a.with_frames(a.lrot[:, :-1], a.lpos[:, :-1])
    c.names, c.parents, c.offsets, c.channels = a.names[:-1], a.parents[:-1], a.offsets[:-1], a.channels[:-1]
    with pytest.raises(APIError) as e:
        check_pair(a, c)
    assert e.value.code == "skeleton_mismatch" and e.value.details["only_in_before"] == ["Toes_R"]
    # A joint without position channels: its OFFSET is its bone, and must agree.
    rot_only = [*a.channels]
    rot_only[3] = tuple(ch for ch in a.channels[3] if ch.endswith("rotation"))
    a2, d = a.with_frames(a.lrot, a.lpos), a.with_frames(a.lrot, a.lpos)
    a2.channels, d.channels = rot_only, list(rot_only)
    d.offsets = a.offsets.copy()
    d.offsets[3] += 1.0
    with pytest.raises(APIError) as e:
        check_pair(a2, d)
    assert (e.value.status, e.value.code) == (422, "skeleton_mismatch") and e.value.details == {"joints": [a.names[3]]}


def test_retimed_frames_counts_the_span_with_rounded_frame_times() -> None:
    from dmin.service.intake import retimed_frames

    assert retimed_frames(161, 1 / 120, 1 / 30) == 41  # 160 steps of 1/120 s: 40 of 1/30 s
    assert retimed_frames(161, 0.0083333, 0.0333333) == 41  # as BVH headers write them
    assert retimed_frames(161, 0.0083, 0.0333333) == 40  # 0.4 % short: the last one does not fit
    assert retimed_frames(41, 1 / 30, 1 / 120) == 161
    assert retimed_frames(10, 1 / 24, 1 / 30) == 12  # 9 / 24 s = 0.375 s: 11 steps of 1/30 s
    assert (retimed_frames(1, 0.1, 0.01), retimed_frames(0, 0.1, 0.01)) == (1, 0)


def test_a_resampled_after_clip_reads_more_frames_at_its_new_rate() -> None:
    """An after clip resampled to the before clip's rate (service.intake.at_rate): reading more
    of it (the self-check's stretches) or all of it (an echo) reads its own text and resamples
    again, so that its frames stay the ones of the other rate."""
    from dmin.motion.resample import resample
    from dmin.service.intake import Clip, Intake, _retimed, retimed_frames

    a = parse_bvh(WAVE)
    r, p = resample(a.lrot, a.lpos, np.arange(0.0, 2 * (a.num_frames - 1) + 1e-9) / 2)
    text = write_bvh(replace(a, lrot=r, lpos=p, frame_time=a.frame_time / 2))
    codec = BVHCodec()
    intake = Intake(codec, ClipLimits(), 10, 30.0, 90)
    got = codec.read(text, BVHLimits(), ("first", 9))
    clip = _retimed(Clip(got.motion, got.total, got.start, got), a.frame_time)
    assert clip.motion.num_frames == 5 and clip.total == retimed_frames(got.total, got.motion.frame_time, a.frame_time)
    assert clip.total == a.num_frames and clip.own_frame_time == got.motion.frame_time
    more = intake.extend(clip, BVHClip(bvh=text), "after", 20)
    assert more.motion.num_frames >= 20 and more.motion.frame_time == a.frame_time and more.total == clip.total
    np.testing.assert_allclose(more.motion.lpos, a.lpos[: more.motion.num_frames], atol=1e-9)
    assert _same_rotation(more.motion.lrot, a.lrot[: more.motion.num_frames]) < 1e-12
    whole = intake.whole(clip, BVHClip(bvh=text))
    assert whole.num_frames == a.num_frames and whole.frame_time == a.frame_time
    assert _same_rotation(whole.lrot, a.lrot) < 1e-12


def test_hierarchy_mismatch(engine: Engine) -> None:
    a = parse_bvh(WALK)
    parents = a.parents.copy()
    parents[a.names.index("Head")] = a.names.index("Chest")
    a.parents = parents
    with pytest.raises(APIError) as e:
        match_skeleton(a, engine.layout, None)
    assert e.value.code == "hierarchy_mismatch" and e.value.details["joints"] == ["Head"]


def test_refused_match_is_memoised(engine: Engine, monkeypatch: pytest.MonkeyPatch) -> None:
    """A skeleton the model's names do not fit is refused from the memo the second time, with
    the same error as a new exception (a raised instance would carry the first traceback)."""
    from dmin.service import clips

    monkeypatch.setattr(clips, "_MATCHES", {})
    a = parse_bvh(WALK)
    a.names = [n + "_x" if n == "Head" else n for n in a.names]
    calls: list[int] = []
    real = clips._match_order

    def counted(*args):  # type: ignore[no-untyped-def]
        calls.append(1)
        return real(*args)

    monkeypatch.setattr(clips, "_match_order", counted)
    errors = []
    for _ in range(2):
        with pytest.raises(APIError) as e:
            match_skeleton(a, engine.layout, None)
        errors.append(e.value)
    assert len(calls) == 1 and errors[0] is not errors[1]
    assert [(x.status, x.code, x.message, x.details) for x in errors] == [
        (422, "skeleton_mismatch", errors[0].message, {"missing": ["Head"], "extra": ["Head_x"]})
    ] * 2


def test_frame_rate_out_of_range_refused(pipeline: Pipeline) -> None:
    for ft, fps in (("0.2", 5.0), ("0.003", 333.3)):
        before = WALK.replace("Frame Time:\t0.0333333", f"Frame Time:\t{ft}")
        after = WAVE.replace("Frame Time:\t0.0333333", f"Frame Time:\t{ft}")
        with pytest.raises(APIError) as e:
            pipeline.interpolate(_req(before=BVHClip(bvh=before), after=BVHClip(bvh=after)))
        assert e.value.code == "unsupported_frame_rate" and e.value.details["fps"] == pytest.approx(fps, rel=1e-3)
    before = WALK.replace("Frame Time:\t0.0333333", "Frame Time:\t0.0166667")
    after = WAVE.replace("Frame Time:\t0.0333333", "Frame Time:\t0.0166667")
    ok = pipeline.interpolate(_req(before=BVHClip(bvh=before), after=BVHClip(bvh=after), method="slerp"))
    assert ok.fps == pytest.approx(60, rel=1e-4)


def test_limits(engine: Engine) -> None:
    p = Pipeline(engine, ClipLimits(max_frames=20, max_joints=512), max_gap=40)
    with pytest.raises(APIError) as e:
        p.interpolate(_req())
    assert e.value.code == "invalid_bvh" and "more than the limit of 20" in e.value.message
    n = max(parse_bvh(WALK).num_frames, parse_bvh(WAVE).num_frames)
    assert Pipeline(engine, ClipLimits(max_frames=n)).interpolate(_req()).frames == 30  # at the limit
    clip = motion_to_clip(parse_bvh(WALK))
    with pytest.raises(APIError) as e:  # the JSON form, counted by the same check
        Pipeline(engine, ClipLimits(max_frames=len(clip["rotations"]) - 1)).interpolate(_req(before=clip))
    assert e.value.code in ("too_many_frames", "invalid_clip")
    p = Pipeline(engine, ClipLimits(), max_gap=40)
    with pytest.raises(APIError) as e:
        p.interpolate(_req(frames=41))
    assert e.value.code == "gap_too_long" and p.max_gap == 40
    assert Pipeline(engine, max_gap=10_000).max_gap == engine.max_gap  # never more than the model's


# ---------------------------------------------------------------- JSON depth


@pytest.mark.parametrize(
    "text, depth",
    [
        (b"{}", 1),
        (b"[]", 1),
        (b'{"a": [1, [2, {"b": 3}]]}', 4),
        (b'"[[[["', 0),
        (b'{"a": "x\\"[[[" }', 1),
        (b"[" * 5000 + b"]" * 5000, 5000),
        (b"17", 0),
        (b'["\\\\", [1]]', 2),
        (b'["\\\\\\"[", [1]]', 2),
        (b'{"k\\\\": "\\\\\\\\"}', 1),
        (b"", 0),
        (b"]]]", 0),
        (b"\\", 0),
    ],
)
def test_json_depth(text: bytes, depth: int, compiled: bool) -> None:
    assert json_depth(text) == depth


def test_json_depth_matches_the_parsed_structure(compiled: bool) -> None:
    import json
    import random

    rng = random.Random(0)

    def gen(d: int) -> object:
        if d == 0 or rng.random() < 0.3:
            return rng.choice(['a"[b', "\\", "}{", 'x\\"y', 3, None, '\\\\"', "a\nb[", "\t{"])
        if rng.random() < 0.5:
            return [gen(d - 1) for _ in range(rng.randint(0, 3))]
        return {f'{i}["\\': gen(d - 1) for i in range(rng.randint(0, 3))}

    def depth(o: object) -> int:
        if isinstance(o, list | dict):
            vals = o.values() if isinstance(o, dict) else o
            return 1 + max((depth(v) for v in vals), default=0)
        return 0

    for _ in range(500):
        o = gen(6)
        assert json_depth(json.dumps(o).encode()) == depth(o)
        assert _depth_of(o, 10_000) == depth(o)
    assert _depth_of([[1], [2], [3]], 3) is None  # over its budget of containers


def test_load_json_of_a_large_body_checks_depth_after_parsing() -> None:
    import json

    pad = "x" * _WALK_FROM
    ok = json.dumps({"items": [[[1]]], "pad": pad}).encode()
    assert load_json(ok, 4)["items"] == [[[1]]]
    for body in (
        json.dumps({"items": [[[[[1]]]]], "pad": pad}).encode(),  # walked
        json.dumps({"items": [[[[[1]]]]] + [[]] * _WALK_BUDGET, "pad": pad}).encode(),  # too many to walk
        b'{"items": ' + b"[" * 2000 + b"]" * 2000 + b', "pad": "' + pad.encode() + b'"}',  # beyond orjson's own limit
    ):
        with pytest.raises(APIError) as err:
            load_json(body, 4)
        assert err.value.code == "json_too_deep" and err.value.status == 400
        assert err.value.details == {"depth": json_depth(body), "limit": 4}
    with pytest.raises(APIError) as err:
        load_json(ok[:-2], 4)
    assert err.value.code == "malformed_json"


def test_rotations_are_unit(pipeline: Pipeline) -> None:
    resp = pipeline.interpolate(_req(frames=5, method="slerp"))
    rot = np.asarray(resp.transition.rotations)
    np.testing.assert_allclose(quat.normalize(rot), rot, atol=1e-6)


def _children_reversed(text: str) -> tuple[str, list[int]]:
    """The same clip written with every joint's children in reverse order: another joint order,
    the same hierarchy. Returns the BVH and, per new joint, its old index."""
    from dataclasses import replace

    m = parse_bvh(text)
    kids = {j: [k for k in range(m.num_joints) if m.parents[k] == j] for j in range(m.num_joints)}
    order: list[int] = []

    def dfs(j: int) -> None:
        order.append(j)
        for k in reversed(kids[j]):
            dfs(k)

    dfs(0)
    new = {o: i for i, o in enumerate(order)}
    p = replace(
        m,
        names=[m.names[o] for o in order],
        parents=np.array([-1 if m.parents[o] < 0 else new[int(m.parents[o])] for o in order]),
        offsets=m.offsets[order],
        channels=[m.channels[o] for o in order],
        lrot=m.lrot[:, order],
        lpos=m.lpos[:, order],
        end_sites={new[j]: v for j, v in m.end_sites.items()},
    )
    return write_bvh(p), order


@pytest.mark.parametrize("method", ["dmin", "slerp"])
def test_other_joint_order_gives_the_same_transition(pipeline: Pipeline, method: str) -> None:
    """A clip whose joints come in another order (same names and hierarchy) gets the same
    transition, in its own order, whether the AIN or the request sets the length (a slerp
    transition with an AIN length was once permuted as if it were in the model's order)."""
    before, order = _children_reversed(WALK)
    after, _ = _children_reversed(WAVE)
    assert order != sorted(order)
    ref = pipeline.interpolate(_req(frames=None, method=method, output="bvh"))
    for frames in (None, ref.frames):
        got = pipeline.interpolate(
            _req(before=BVHClip(bvh=before), after=BVHClip(bvh=after), frames=frames, method=method, output="bvh")
        )
        assert got.frames == ref.frames and got.joints == [ref.joints[o] for o in order]
        want = np.asarray(ref.transition.rotations)[:, order]
        assert _same_rotation(np.asarray(got.transition.rotations), want) < 1e-5
        back = parse_bvh(got.bvh)
        assert _same_rotation(back.lrot, parse_bvh(ref.bvh).lrot[:, order]) < 1e-6


# ---------------------------------------------------------------- IK in any unit


def _scaled_bvh(path: Path, s: float) -> str:
    from dataclasses import replace

    m = parse_bvh(path.read_text())
    return write_bvh(replace(m, offsets=m.offsets * s, lpos=m.lpos * s, end_sites={k: v * s for k, v in m.end_sites.items()}))


def _world(resp: object, m: object, s: float) -> np.ndarray:
    """World positions (n, J, 3) of a response's transition on the skeleton of ``m`` scaled by s."""
    from dmin.motion.kinematics import fk

    t = resp.transition  # type: ignore[attr-defined]
    rot = np.asarray(t.rotations)
    lpos = np.repeat(m.offsets[None] * s, len(rot), 0)  # type: ignore[attr-defined]
    index = {name: j for j, name in enumerate(resp.joints)}  # type: ignore[attr-defined]
    for name, v in t.joint_positions.items():
        lpos[:, index[name]] = v
    lpos[:, 0] = t.root_positions
    return fk(rot, lpos, m.parents)[1]  # type: ignore[attr-defined]


@pytest.mark.parametrize("s", [0.01, 0.1, 1 / 2.54, 10.0])
@pytest.mark.parametrize(
    "pair, frames",
    [
        (("dataset-2_walk_normal_010.bvh", "dataset-2_run_active_048.bvh"), 30),
        (("dataset-2_walk-turn-left_exhausted_038.bvh", "dataset-2_wave-left-hand_active_011.bvh"), 60),
    ],
    ids=["walk-run-30", "turn-wave-60"],
)
def test_ik_results_are_the_same_in_any_unit(pipeline: Pipeline, pair: tuple[str, str], frames: int, s: float) -> None:
    """The Bandai pair in metres, decimetres, inches and millimetres with IK on: the same
    rotations and, rescaled, the same positions as in centimetres, to the CCD's tolerance. The IK's contact heights, speed and tolerance follow
    the skeleton (they were centimetres: in metres every foot was "planted")."""
    bandai = ROOT / "tests" / "fixtures" / "bandai"
    before, after = bandai / pair[0], bandai / pair[1]
    if not before.is_file():
        pytest.skip("no Bandai fixtures")
    ref_m = parse_bvh(before.read_text())

    def run(scale: float) -> object:
        req = InterpolateRequest(
            before=BVHClip(bvh=_scaled_bvh(before, scale)), after=BVHClip(bvh=_scaled_bvh(after, scale)), frames=frames
        )
        resp = pipeline.interpolate(req)
        assert resp.ik_applied
        return resp

    ref, got = run(1.0), run(s)
    q_ref, q = np.asarray(ref.transition.rotations), np.asarray(got.transition.rotations)  # type: ignore[attr-defined]
    q_ref, q = (x / np.linalg.norm(x, axis=-1, keepdims=True) for x in (q_ref, q))  # 6 decimals
    angle = np.degrees(2 * np.arccos(np.clip(np.abs(np.sum(q_ref * q, axis=-1)), 0.0, 1.0)))
    # The IK's own tolerance bounds both (the target, 1 degree and 0.5 % of the leg,
    # is far looser): the joints within ik_angle_bound, their positions within twice it.
    assert pipeline.engine is not None
    assert angle.max() <= ik_angle_bound(pipeline.engine), angle.max()
    err = np.abs(_world(got, ref_m, s) / s - _world(ref, ref_m, 1.0)).max()
    assert err <= 2 * ik_tolerance(pipeline.engine), err


def test_far_and_huge_coordinates_are_422(pipeline: Pipeline) -> None:
    """Coordinates no capture has (1e20, +-1.7e308) and an after clip 1 km away: 422s naming the
    number and the limit, never a 500 or a 200 with nulls; the interpolation takes 1 km."""
    a, b = parse_bvh(WALK), parse_bvh(WAVE)

    def moved(m, dx: float, frame: int | None = None):
        lpos = m.lpos.copy()
        j = m.names.index("Hips")
        if frame is None:
            lpos[:, j, 0] += dx
        else:
            lpos[frame, j, 0] = dx
        return BVHClip(bvh=write_bvh(m.with_frames(m.lrot, lpos)))

    with pytest.raises(APIError) as e:
        pipeline.interpolate(_req(before=moved(a, 1e20, frame=-1)))
    assert e.value.code == "coordinates_out_of_range" and e.value.details["limit"] == 1e9
    for v in (1.7e308, -1.7e308):
        with pytest.raises(APIError) as e:
            pipeline.interpolate(_req(after=moved(b, v, frame=0), method="slerp"))
        assert e.value.code == "coordinates_out_of_range"
    with pytest.raises(APIError) as e:
        pipeline.interpolate(_req(after=moved(b, 1e5)))  # 1 km in centimetres
    assert e.value.code == "gap_too_far"
    assert e.value.details["distance"] == pytest.approx(1e5, rel=0.01) and e.value.details["limit"] == 5000.0
    ok = pipeline.interpolate(_req(after=moved(b, 1e5), method="slerp"))
    assert np.isfinite(np.asarray(ok.transition.root_positions)).all()


def test_sibling_order_mismatch_names_the_joint(pipeline: Pipeline) -> None:
    """The same hierarchy with siblings in another order: the 422 names where they differ."""
    a = parse_bvh(WALK)
    b = parse_bvh(WAVE)
    text = write_bvh(b)
    # Swap the two legs' subtrees (siblings under Hips) in the after clip's file.
    i_l, i_r = text.index("JOINT UpperLeg_L"), text.index("JOINT UpperLeg_R")
    depth = text.rfind("\n", 0, i_l)
    indent = text[depth + 1 : i_l]

    def block(start: int) -> str:
        end = text.index("\n" + indent + "}", start) + len(indent) + 2
        return text[start - len(indent) : end]

    left, right = block(i_l), block(i_r)
    swapped = text.replace(left, "@@L@@").replace(right, left).replace("@@L@@", right)
    with pytest.raises(APIError) as e:
        pipeline.interpolate(_req(before=BVHClip(bvh=write_bvh(a)), after=BVHClip(bvh=swapped), method="slerp"))
    d = e.value.details
    assert e.value.code == "skeleton_mismatch" and d["same_names_other_hierarchy"]
    assert d["first_difference"]["before"] == "UpperLeg_L" and d["first_difference"]["after"] == "UpperLeg_R"


# ---------------------------------------------------------------- work budgets


def _frames_of(text: str) -> int:
    return parse_bvh(text).num_frames


def _budgeted(engine: Engine, **kw: int) -> Pipeline:
    from dmin.service.clips import WorkBudget

    return Pipeline(engine, ClipLimits(work=WorkBudget(**kw)))


def test_a_transition_over_its_work_budget_is_422(engine: Engine) -> None:
    joints = len(parse_bvh(WALK).names)
    read = joints * (_frames_of(WALK) + _frames_of(WAVE))
    cost = read + joints * 30  # both clips read, 30 frames written
    assert not isinstance(_budgeted(engine, max_work=cost).interpolate_batch([_req(frames=30)])[0], Exception)
    out = _budgeted(engine, max_work=cost - 1).interpolate_batch([_req(frames=30)])[0]
    assert isinstance(out, APIError) and (out.status, out.code) == (422, "too_much_work")
    assert out.details == {"work": cost, "limit": cost - 1, "budget": "DMIN_MAX_WORK"}
    assert "DMIN_MAX_WORK" in out.message
    # The clips echoed in BVH count as written; the AIN's choice counts as the longest gap.
    echo = _budgeted(engine, max_work=cost).interpolate_batch([_req(frames=30, output="bvh", include_context=True)])[0]
    assert isinstance(echo, APIError) and echo.details["work"] == cost + read
    ain = _budgeted(engine, max_work=cost).interpolate_batch([_req(frames=None)])[0]
    assert isinstance(ain, APIError) and ain.details["work"] == read + joints * engine.max_gap
    gen = _budgeted(engine, max_output=joints * 30 - 1).interpolate_batch([_req(frames=30)])[0]
    assert isinstance(gen, APIError) and gen.details["budget"] == "DMIN_MAX_OUTPUT"


def test_a_batch_is_charged_in_order_and_a_repeated_clip_once(engine: Engine) -> None:
    joints = len(parse_bvh(WALK).names)
    read = joints * (_frames_of(WALK) + _frames_of(WAVE))
    first = read + joints * 30
    # The second item sends the same texts in the same roles: only its 30 frames cost more.
    p = _budgeted(engine, max_batch_work=first + joints * 30)
    out = p.interpolate_batch([_req(frames=30), _req(frames=30), _req(frames=1)], batch_request=True)
    assert not isinstance(out[0], Exception) and not isinstance(out[1], Exception)
    assert isinstance(out[2], APIError) and out[2].code == "too_much_work"
    assert out[2].details["budget"] == "DMIN_MAX_BATCH_WORK"
    # Other clips (the pair swapped) are read again: that item is over.
    p = _budgeted(engine, max_batch_work=first + joints * 30)
    out = p.interpolate_batch(
        [_req(frames=30), _req(frames=30, before=BVHClip(bvh=WAVE), after=BVHClip(bvh=WALK))], batch_request=True
    )
    assert not isinstance(out[0], Exception)
    assert isinstance(out[1], APIError) and out[1].details["work"] == 2 * first
    # The response's generated frames, summed over the batch.
    p = _budgeted(engine, max_output=joints * 50)
    out = p.interpolate_batch([_req(frames=30), _req(frames=20), _req(frames=1)], batch_request=True)
    assert [isinstance(o, APIError) for o in out] == [False, False, True]
    assert isinstance(out[2], APIError) and out[2].details["budget"] == "DMIN_MAX_OUTPUT"
    assert out[2].details["work"] == joints * 51  # the batch's generated frames with this item
    # Micro-batched separate requests are each their own budget.
    assert not any(isinstance(o, Exception) for o in p.interpolate_batch([_req(frames=30)] * 3))


def test_include_context_echoes_the_clips_without_converting_them(pipeline: Pipeline) -> None:
    """The echoed clips are the client's own lines; an after clip whose header is spelled
    otherwise is read whole again and written in the before clip's layout."""
    b, a = parse_bvh(WALK), parse_bvh(WAVE)
    out = pipeline.interpolate(_req(frames=12, output="bvh", include_context=True))
    back = parse_bvh(out.bvh)
    assert back.num_frames == b.num_frames + 12 + a.num_frames
    assert out.bvh.split("\n")[-a.num_frames - 1 : -1] == WAVE.strip().split("\n")[-a.num_frames :]
    other = WAVE.replace("HIERARCHY", "HIERARCHY ", 1)  # same skeleton, another header text
    odd = pipeline.interpolate(_req(frames=12, output="bvh", include_context=True, after=BVHClip(bvh=other)))
    m = parse_bvh(odd.bvh)
    assert m.num_frames == back.num_frames
    np.testing.assert_allclose(m.lpos[-a.num_frames :], a.lpos, atol=1e-5)
    assert _same_rotation(m.lrot[-a.num_frames :], a.lrot) < 1e-9
