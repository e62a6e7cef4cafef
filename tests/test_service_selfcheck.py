"""service.selfcheck: the stretches, the errors, the verdict, and the pipeline's use of them."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from dmin.motion import quat
from dmin.motion.bvh import parse_bvh, read_bvh, write_bvh
from dmin.motion.clip import Motion
from dmin.motion.kinematics import fk
from dmin.motion.resample import resample
from dmin.service import selfcheck
from dmin.service.engine import Engine
from dmin.service.intake import Clip
from dmin.service.pipeline import Pipeline
from dmin.service.schemas import BVHClip, InterpolateRequest, Key

ROOT = Path(__file__).resolve().parents[1]
BANDAI = ROOT / "tests" / "fixtures" / "bandai"
WALK, RUN = BANDAI / "dataset-2_walk_normal_010.bvh", BANDAI / "dataset-2_run_active_048.bvh"
SALSA = ROOT / "tests" / "fixtures" / "cmu" / "salsa_01_cut.bvh"
SHIPPED = ROOT / "service" / "models"


@pytest.fixture(scope="module")
def pipeline() -> Iterator[Pipeline]:
    """The shipped models: what the check finds depends on what the generator can do, which the
    test exports' random weights cannot."""
    with Engine(SHIPPED / "dmin-generator.onnx", SHIPPED / "dmin-ain.onnx") as e:
        yield Pipeline(e)


def _numbered(frames: int) -> Motion:
    """A two-joint clip whose root x position is its frame number."""
    lpos = np.zeros((frames, 2, 3))
    lpos[:, 0, 0] = np.arange(frames)
    lpos[:, 1] = [0.0, 1.0, 0.0]
    lrot = np.broadcast_to(np.array([1.0, 0.0, 0.0, 0.0]), (frames, 2, 4)).copy()
    return Motion(["a", "b"], np.array([-1, 0]), np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), lrot, lpos, 1 / 30)


def _frames(m: Motion) -> list[int]:
    return [int(x) for x in m.lpos[:, 0, 0]]


def test_stretches_end_at_the_before_context_and_start_after_the_after_context() -> None:
    b, a = _numbered(40), _numbered(30)
    a.lpos[:, 0, 0] += 100  # the after clip's frames are 100, 101, ...
    ending, starting = selfcheck.stretches(Clip(b, 40), Clip(a, 30), 5, 7)
    # the before clip's last 5 frames (35-39) are the stretch's after-context, its gap 28-34
    assert _frames(ending.before.motion) == list(range(23, 28))
    assert _frames(ending.truth) == list(range(28, 35))
    assert _frames(ending.after.motion) == list(range(35, 40))
    # the after clip's first 5 frames are the stretch's before-context
    assert _frames(starting.before.motion) == list(range(100, 105))
    assert _frames(starting.truth) == list(range(105, 112))
    assert _frames(starting.after.motion) == list(range(112, 117))
    assert selfcheck.needed(5, 7) == 17


def test_a_clip_too_short_has_no_stretch() -> None:
    short, long = _numbered(16), _numbered(40)
    (only,) = selfcheck.stretches(Clip(short, 16), Clip(long, 40), 5, 7)
    assert _frames(only.truth) == list(range(5, 12))  # the after clip's
    (only,) = selfcheck.stretches(Clip(long, 40), Clip(short, 16), 5, 7)
    assert _frames(only.truth) == list(range(28, 35))  # the before clip's
    assert selfcheck.stretches(Clip(short, 16), Clip(short, 16), 5, 7) == []
    assert len(selfcheck.stretches(Clip(_numbered(17), 17), Clip(_numbered(17), 17), 5, 7)) == 2


def test_errors_batched_equal_one_fk_each() -> None:
    m = read_bvh(WALK)
    truth = m.slice(10, 25)
    rng = np.random.default_rng(0)
    cands = []
    for k in range(3):
        r = quat.normalize(truth.lrot + 0.05 * (k + 1) * rng.standard_normal(truth.lrot.shape))
        cands.append((r, truth.lpos + k))
    joints = np.array([0, 3, 7, 12])
    got = selfcheck.errors(cands, truth, joints)
    _, want = fk(truth.lrot, truth.lpos, truth.parents)
    for k, (r, p) in enumerate(cands):
        _, g = fk(r, p, truth.parents)
        assert got[k] == pytest.approx(np.linalg.norm(g[:, joints] - want[:, joints], axis=-1).mean(), rel=1e-9)
    assert selfcheck.errors([(truth.lrot, truth.lpos)], truth, joints)[0] == pytest.approx(0.0, abs=1e-9)


def test_verdict_takes_the_smaller_error_and_the_generator_on_a_tie() -> None:
    assert selfcheck.verdict([1.0, 3.0], [2.0, 1.0]).method == "slerp"  # 2.0 against 1.5
    assert selfcheck.verdict([1.0, 1.0], [2.0, 0.5]).method == "dmin"
    v = selfcheck.verdict([1.0, 2.0], [1.0, 2.0])
    assert (v.method, v.dmin_error, v.slerp_error, v.base_error, v.stretches) == ("dmin", 1.5, 1.5, None, 2)
    assert selfcheck.verdict([3.0], [2.0]) == selfcheck.Verdict("slerp", 3.0, 2.0, None, 1)
    # a still pair's base: a third candidate, preferred to the interpolation on a tie
    assert selfcheck.verdict([3.0], [2.0], [1.0]) == selfcheck.Verdict("base", 3.0, 2.0, 1.0, 1)
    assert selfcheck.verdict([3.0], [2.0], [2.0]).method == "base"
    assert selfcheck.verdict([2.0], [2.0], [2.0]).method == "dmin"
    assert selfcheck.verdict([1.0], [2.0], [0.5, 0.5][:1]).method == "base"


def _geodesic(m: Motion, frames: int) -> Motion:
    """A clip that turns every joint at a constant speed along the arc from ``m``'s first pose
    through its 30th (three times that arc in all), its root moving 3 m in a straight line:
    every gap inside it is exactly the interpolation of its ends."""
    t = np.linspace(0.0, 3.0, frames)[:, None, None]
    a, b = m.lrot[0], m.lrot[30]
    lrot = quat.slerp(np.broadcast_to(a, (frames, *a.shape)), np.broadcast_to(b, (frames, *b.shape)), t)
    lpos = m.lpos[0] + t * (m.lpos[30] - m.lpos[0])
    lpos[:, 0, 2] += np.linspace(0.0, 300.0, frames)
    return m.with_frames(lrot, lpos)


def _same_rotations(a: object, b: object) -> None:
    """The same rotations, each quaternion up to its sign (the clips were read for spans of
    other lengths, whose quaternions are made continuous from another first frame)."""
    dot = np.abs(np.sum(np.asarray(a) * np.asarray(b), axis=-1))
    np.testing.assert_allclose(dot, 1.0, atol=1e-5)


def _req(before: Motion | str, after: Motion | str, **kw: object) -> InterpolateRequest:
    def clip(x: Motion | str) -> BVHClip:
        return BVHClip(bvh=x if isinstance(x, str) else write_bvh(x))

    return InterpolateRequest(before=clip(before), after=clip(after), **kw)  # type: ignore[arg-type]


def test_a_pair_that_the_interpolation_fills_exactly_gets_the_interpolation(pipeline: Pipeline) -> None:
    """Without the still-pair blend: its base fills a constant-speed motion exactly too."""
    g = _geodesic(read_bvh(WALK), 200)
    before, after = g.slice(0, 90), g.slice(120, 200)
    assert pipeline.engine is not None
    network = Pipeline(pipeline.engine, inplace=False)
    resp = network.interpolate(_req(before, after, frames=30))
    plain = network.interpolate(_req(before, after, frames=30, method="slerp"))
    assert resp.self_check is not None
    assert resp.method == "slerp" == resp.self_check.method
    assert resp.self_check.slerp_error < 1e-3 < resp.self_check.dmin_error
    assert not resp.ik_applied
    _same_rotations(resp.transition.rotations, plain.transition.rotations)
    np.testing.assert_array_equal(resp.transition.root_positions, plain.transition.root_positions)


def test_where_the_generator_does_better_its_answer_is_unchanged(pipeline: Pipeline) -> None:
    """Walk -> run: the network beats the interpolation on both stretches; the answer is the
    unchecked request's, to onnxruntime's batch-size rounding."""
    before, after = WALK.read_text(), RUN.read_text()
    resp = pipeline.interpolate(_req(before, after, frames=30))
    plain = pipeline.interpolate(_req(before, after, frames=30, self_check=False))
    assert resp.self_check is not None and plain.self_check is None
    assert resp.method == "dmin" and resp.self_check.dmin_error < resp.self_check.slerp_error
    assert resp.ik_applied == plain.ik_applied
    np.testing.assert_allclose(resp.transition.rotations, plain.transition.rotations, atol=1e-4)
    assert "check" in resp.timing_ms


def test_the_self_check_does_not_run_where_it_cannot_or_is_not_asked(pipeline: Pipeline) -> None:
    walk, run = WALK.read_text(), RUN.read_text()
    short = parse_bvh(walk).slice(0, 40)  # fewer than two contexts and the gap
    assert pipeline.interpolate(_req(short, parse_bvh(run).slice(0, 49), frames=30)).self_check is None
    assert pipeline.interpolate(_req(walk, run, frames=30, method="slerp")).self_check is None
    assert pipeline.interpolate(_req(walk, run, frames=30, self_check=False)).self_check is None
    key = parse_bvh(walk)
    keys = [Key(frame=10, rotations=key.lrot[5].tolist(), root_position=key.lpos[5, 0].tolist())]
    assert pipeline.interpolate(_req(walk, run, frames=30, keys=keys)).self_check is None
    off = Pipeline(pipeline.engine, self_check=False)
    assert off.interpolate(_req(walk, run, frames=30)).self_check is None


def test_one_long_clip_is_checked_on_its_own_stretch(pipeline: Pipeline) -> None:
    walk, run = WALK.read_text(), RUN.read_text()
    short = parse_bvh(run).slice(0, 40)  # the after clip: fewer than two contexts and the gap
    resp = pipeline.interpolate(_req(walk, short, frames=30))
    assert resp.self_check is not None and resp.self_check.stretches == 1
    assert resp.method == resp.self_check.method


IDLE = ROOT / "tests" / "fixtures" / "reactidle" / "001_acted_cut.bvh"


def test_a_still_pair_has_the_base_as_a_third_candidate(pipeline: Pipeline) -> None:
    m = read_bvh(IDLE)  # standing idle, 24 fps: the still-pair blend gives its legs to the base
    resp = pipeline.interpolate(_req(m.slice(0, 40), m.slice(52, 96), frames=12))
    assert resp.self_check is not None and resp.self_check.base_error is not None
    assert resp.self_check.stretches == 2
    moving = pipeline.interpolate(_req(WALK.read_text(), RUN.read_text(), frames=30)).self_check
    assert moving is not None and moving.base_error is None


def test_an_answer_of_the_base_is_the_still_pair_blend_s_base(pipeline: Pipeline, monkeypatch: pytest.MonkeyPatch) -> None:
    """Where the check takes the base, the answer is what the still-pair blend gives when it
    gives the pair wholly to the base (without IK, as there): the same frames."""
    import dmin.service.pipeline as pl

    m = read_bvh(IDLE)
    req = _req(m.slice(0, 40), m.slice(52, 96), frames=12)
    real = selfcheck.verdict
    monkeypatch.setattr(selfcheck, "verdict", lambda d, s, b=None: replace(real(d, s, b), method="base"))
    got = pipeline.interpolate(req)
    assert got.self_check is not None and got.self_check.method == "base"
    assert got.method == "dmin" and not got.ik_applied
    monkeypatch.undo()
    monkeypatch.setattr(pl, "gate_weights", lambda ctx, n, lay, fps: (np.zeros(len(n)), np.zeros(len(n))))
    want = Pipeline(pipeline.engine, self_check=False).interpolate(req)
    assert not want.ik_applied
    _same_rotations(got.transition.rotations, want.transition.rotations)
    np.testing.assert_allclose(got.transition.root_positions, want.transition.root_positions, atol=1e-6)


def test_the_ain_chosen_length_is_checked_too(pipeline: Pipeline) -> None:
    resp = pipeline.interpolate(_req(WALK.read_text(), RUN.read_text()))
    assert resp.frames_source == "ain"
    longest = max(read_bvh(WALK).num_frames, read_bvh(RUN).num_frames)
    assert (resp.self_check is not None) == (selfcheck.needed(pipeline.context, resp.frames) <= longest)


def test_a_foreign_rig_at_60_fps_is_checked_in_its_own_frames(pipeline: Pipeline) -> None:
    m = read_bvh(SALSA)
    before, after = m.slice(0, 60), m.slice(80, 150)
    resp = pipeline.interpolate(_req(before, after, frames=20))
    assert resp.self_check is not None
    assert resp.frames == 20 and np.asarray(resp.transition.rotations).shape == (20, m.num_joints, 4)
    if resp.method == "slerp":
        plain = pipeline.interpolate(_req(before, after, frames=20, method="slerp"))
        _same_rotations(resp.transition.rotations, plain.transition.rotations)
    assert resp.self_check.stretches == 2
    # one frame short of a stretch (two contexts of 19 frames at 60 fps and the gap): the after
    # clip's alone, then none
    one = pipeline.interpolate(_req(m.slice(0, 57), after, frames=20)).self_check
    assert one is not None and one.stretches == 1
    assert pipeline.interpolate(_req(m.slice(0, 57), m.slice(80, 137), frames=20)).self_check is None


def test_an_after_clip_at_another_rate_is_checked_at_the_before_clips(pipeline: Pipeline) -> None:
    """Walk -> run with the run at 60 fps (every second frame the 30 fps run's): its stretch is
    read at 30 fps from the 60 fps text, so the check and the answer are the 30 fps pair's."""
    run = read_bvh(RUN)
    at = np.arange(0.0, 2 * (run.num_frames - 1) + 1e-9) / 2
    r, p = resample(run.lrot, run.lpos, at)
    run60 = write_bvh(replace(run, lrot=r, lpos=p, frame_time=run.frame_time / 2))
    same = pipeline.interpolate(_req(WALK.read_text(), write_bvh(run), frames=30))
    mixed = pipeline.interpolate(_req(WALK.read_text(), run60, frames=30))
    assert same.self_check is not None and same.self_check.stretches == 2
    assert mixed.self_check == same.self_check and mixed.method == same.method
    np.testing.assert_allclose(mixed.transition.rotations, same.transition.rotations, atol=1e-9)


def test_a_batch_checks_each_item_as_alone(pipeline: Pipeline) -> None:
    """Items of one /interpolate/batch body (pipelined in chunks from 16 items) are checked and
    answered as each would be alone."""
    from dmin.service.pipeline import PIPELINE_MIN

    walk, run = WALK.read_text(), RUN.read_text()
    g = _geodesic(read_bvh(WALK), 200)
    kinds = [
        _req(walk, run, frames=30),
        _req(run, walk, frames=15, ik=False),
        _req(g.slice(0, 90), g.slice(120, 200), frames=20),
        _req(parse_bvh(walk).slice(0, 40), run, frames=30),  # too short to check
        _req(walk, run, frames=12, method="slerp"),
    ]
    reqs = (kinds * PIPELINE_MIN)[: PIPELINE_MIN + 2]
    batch = pipeline.interpolate_batch(reqs, batch_request=True)
    for req, got in zip(reqs, batch, strict=True):
        alone = pipeline.interpolate(req)
        assert not isinstance(got, Exception)
        assert got.method == alone.method
        assert (got.self_check is None) == (alone.self_check is None)
        if got.self_check is not None and alone.self_check is not None:
            assert got.self_check.method == alone.self_check.method
            assert got.self_check.dmin_error == pytest.approx(alone.self_check.dmin_error, rel=1e-3)
            assert got.self_check.slerp_error == pytest.approx(alone.self_check.slerp_error, rel=1e-6)
        _same_rotations(got.transition.rotations, alone.transition.rotations)
