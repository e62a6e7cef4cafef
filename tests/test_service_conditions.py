"""Inner keys and a root path (service.conditions) through the pipeline: the answer passes
through every key, follows the path, and bad keys or points are 422s naming them."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from dmin.motion.bvh import parse_bvh, write_bvh
from dmin.motion.fk_levels import joint_positions
from dmin.motion.interp import interp
from dmin.motion.resample import resample
from dmin.service import conditions
from dmin.service.engine import Engine
from dmin.service.errors import APIError
from dmin.service.pipeline import Pipeline
from dmin.service.schemas import BVHClip, InterpolateRequest
from scipy.spatial.transform import Rotation, Slerp

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "service" / "examples"
WALK_TEXT, WAVE_TEXT = (EXAMPLES / "walk.bvh").read_text(), (EXAMPLES / "wave.bvh").read_text()
WALK, WAVE = parse_bvh(WALK_TEXT), parse_bvh(WAVE_TEXT)
CMU = ROOT / "tests" / "fixtures" / "cmu" / "salsa_01_cut.bvh"


def _line(text: str, frame: int) -> str:
    """Frame ``frame`` of a BVH file as its frame line."""
    lines = text.split("MOTION", 1)[1].strip().split("\n")[2:]
    return lines[frame]


def _req(before: str = WALK_TEXT, after: str = WAVE_TEXT, **kw: object) -> InterpolateRequest:
    return InterpolateRequest(**{"before": BVHClip(bvh=before), "after": BVHClip(bvh=after), "frames": 30, **kw})


def _rot_err_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The largest angle between two arrays of rotations (the response rounds to 6 decimals,
    so both are normalised first)."""
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    d = np.clip(np.abs(np.sum(a * b, axis=-1)), 0.0, 1.0)
    return float(np.degrees(2.0 * np.arccos(d)).max())


@pytest.fixture(scope="module")
def keyed(onnx_pair: tuple[Path, Path]) -> Iterator[Pipeline]:
    with Engine(*onnx_pair) as e:
        if e.mask_channels < 3:
            pytest.skip("the test model takes no keys")
        yield Pipeline(e)


@pytest.mark.parametrize("method", ["dmin", "slerp"])
def test_the_answer_passes_through_a_key_given_as_a_frame_line(keyed: Pipeline, method: str) -> None:
    key_frame = 20  # a walk pose, far from both seams' poses
    req = _req(method=method, keys=[{"frame": 12, "bvh": _line(WALK_TEXT, key_frame)}])
    t = keyed.interpolate(req).transition
    rot = np.asarray(t.rotations)
    assert rot.shape == (30, WALK.num_joints, 4)
    assert _rot_err_deg(rot[11], WALK.lrot[key_frame]) < 1e-3
    np.testing.assert_allclose(t.root_positions[11], WALK.lpos[key_frame, 0], atol=1e-3)
    # A neighbour is not the key: the key is a pose inside a motion, not a held frame.
    assert _rot_err_deg(rot[10], WALK.lrot[key_frame]) > 1e-3


def test_slerp_through_keys_is_piecewise_slerp(keyed: Pipeline) -> None:
    """Method slerp with keys: on each side of the key, scipy's Slerp between its two ends."""
    k = WALK.lrot[20]
    req = _req(method="slerp", frames=20, keys=[{"frame": 8, "rotations": k.tolist(), "root_position": WALK.lpos[20, 0].tolist()}])
    rot = np.asarray(keyed.interpolate(req).transition.rotations)
    a, b = WALK.lrot[-1], WAVE.lrot[0]
    for j in (0, 5, 17):
        first = Slerp([0, 8], Rotation.from_quat(np.stack([a[j], k[j]])[:, [1, 2, 3, 0]], scalar_first=False))
        want = first(np.arange(1, 8)).as_quat()[:, [3, 0, 1, 2]]
        assert _rot_err_deg(rot[:7, j], want) < 1e-4
        second = Slerp([8, 21], Rotation.from_quat(np.stack([k[j], b[j]])[:, [1, 2, 3, 0]], scalar_first=False))
        want = second(np.arange(9, 21)).as_quat()[:, [3, 0, 1, 2]]
        assert _rot_err_deg(rot[8:, j], want) < 1e-4


def test_without_keys_slerp_is_unchanged(keyed: Pipeline) -> None:
    rot = np.asarray(keyed.interpolate(_req(method="slerp")).transition.rotations)
    lrot = np.concatenate([WALK.lrot[-1:], np.zeros((30,) + WALK.lrot.shape[1:]), WAVE.lrot[:1]])[None]
    lpos = np.concatenate([WALK.lpos[-1:], np.zeros((30,) + WALK.lpos.shape[1:]), WAVE.lpos[:1]])[None]
    want, _ = interp(lrot, lpos, slice(1, 31))
    assert _rot_err_deg(rot, want[0]) < 1e-4


@pytest.mark.parametrize("method", ["dmin", "slerp"])
def test_the_root_follows_a_path(keyed: Pipeline, method: str) -> None:
    base = keyed.interpolate(_req(method=method))
    traj = np.asarray(base.transition.trajectory)
    shift = np.array([40.0, 0.0, -25.0])
    points = [{"frame": f, "position": (traj[f - 1] + shift).tolist()} for f in (10, 11, 12, 20)]
    got = keyed.interpolate(_req(method=method, root_path={"points": points}))
    t = np.asarray(got.transition.trajectory)
    for p in points:
        np.testing.assert_allclose(t[p["frame"] - 1], p["position"], atol=1e-3)  # type: ignore[index]
    # The correction fades toward the seams: the first frames stay near the base answer.
    assert np.linalg.norm(t[0] - traj[0]) < np.linalg.norm(shift) / 4
    half = keyed.interpolate(_req(method=method, root_path={"points": points, "weight": 0.5}))
    t2 = np.asarray(half.transition.trajectory)
    if method == "slerp":  # the same base answer: exactly half the way
        np.testing.assert_allclose(t2[9], traj[9] + shift / 2, atol=1e-3)
    else:  # soft: the answer without the path, moved half the way
        np.testing.assert_allclose(t2[9], traj[9] + (np.asarray(points[0]["position"]) - traj[9]) / 2, atol=1e-3)


def test_a_foreign_rig_at_its_own_rate_passes_through_its_keys(keyed: Pipeline) -> None:
    """The CMU rig at 120 fps: the key is pinned in the client's skeleton, and the joints the
    model does not drive go through it too."""
    text = CMU.read_text()
    m = parse_bvh(text)
    half = m.num_frames // 2
    before, after = m.slice(0, half - 40), m.slice(half + 40, m.num_frames)
    req = _req(
        before=write_bvh(before), after=write_bvh(after), frames=79, method="dmin",
        keys=[{"frame": 40, "bvh": _line(text, half - 1)}],
    )  # fmt: skip
    rot = np.asarray(keyed.interpolate(req).transition.rotations)
    assert rot.shape == (79, m.num_joints, 4)
    assert _rot_err_deg(rot[39], m.lrot[half - 1]) < 1e-3


def test_through_keys_matches_resampled_interpolation() -> None:
    """conditions.through_keys with no keys is SLERP from key to key; with a key it splits."""
    a, b = (WALK.lrot[-1], WALK.lpos[-1]), (WAVE.lrot[0], WAVE.lpos[0])
    r, p = conditions.through_keys(a, b, None, 9)
    want_r, want_p = resample(np.stack([a[0], b[0]]), np.stack([a[1], b[1]]), np.arange(1, 10) / 10)
    assert _rot_err_deg(r, want_r) < 1e-5
    np.testing.assert_allclose(p, want_p, atol=1e-9)


def test_follow_path_moves_the_joint_onto_the_points() -> None:
    lrot, lpos = WALK.lrot[:30], WALK.lpos[:30].copy()
    j = 1
    before = joint_positions(lrot, lpos, WALK.parents, [j])[:, 0]
    target = before[[5, 6]] + np.array([10.0, 0.0, 0.0])
    out = conditions.follow_path(lrot, lpos, WALK.parents, j, j, np.array([6, 7]), target, 1.0)
    after = joint_positions(lrot, out, WALK.parents, [j])[:, 0]
    np.testing.assert_allclose(after[[5, 6]], target, atol=1e-9)
    # Between a point and a seam the correction fades linearly (frames 0..29, seams -1 and 30).
    np.testing.assert_allclose(after[2, 0] - before[2, 0], 10.0 * 3 / 6, atol=1e-9)
    np.testing.assert_allclose(after[29, 0] - before[29, 0], 10.0 * 1 / 24, atol=1e-9)


@pytest.mark.parametrize(
    "extra, code, named",
    [
        ({"keys": [{"frame": 0, "bvh": "0"}]}, None, None),  # pydantic: frame >= 1
        ({"keys": [{"frame": 31, "bvh": _line(WALK_TEXT, 0)}]}, "invalid_key", "keys[0]"),
        ({"keys": [{"frame": 3, "bvh": _line(WALK_TEXT, 0)}, {"frame": 3, "bvh": _line(WALK_TEXT, 1)}]}, "invalid_key", "keys[1]"),
        ({"keys": [{"frame": 3, "bvh": "1 2 3"}]}, "invalid_key", "channels"),
        ({"keys": [{"frame": 3, "bvh": _line(WALK_TEXT, 0).replace(" ", " x ", 1)}]}, "invalid_key", "keys[0]"),
        ({"keys": [{"frame": 3}]}, "invalid_key", "one of them"),
        ({"keys": [{"frame": 3, "rotations": [[1.0, 0.0, 0.0, 0.0]] * 3, "root_position": [0, 0, 0]}]}, "invalid_key", "(22, 4)"),
        ({"keys": [{"frame": 3, "rotations": [[2.0, 0.0, 0.0, 0.0]] * 22, "root_position": [0, 0, 0]}]}, "invalid_key", "not unit"),
        ({"keys": [{"frame": 3, "rotations": [[1.0, 0.0, 0.0, 0.0]] * 22}]}, "invalid_key", "root_position"),
        ({"root_path": {"points": [{"frame": 40, "position": [0, 0, 0]}]}}, "invalid_root_path", "points[0]"),
        ({"root_path": {"points": [{"frame": 4, "position": [0, 0]}]}}, "invalid_root_path", "3 finite"),
        ({"root_path": {"points": [{"frame": 4, "position": ["NaN", 0, 0]}]}}, "invalid_root_path", "3 finite"),
        ({"keys": [{"frame": 3, "rotations": [["NaN", 0, 0, 0]] + [[1.0, 0.0, 0.0, 0.0]] * 21, "root_position": [0, 0, 0]}]}, "invalid_key", "non-finite"),
        ({"root_path": {"points": [{"frame": 4, "position": [0, 0, 1e12]}]}}, "coordinates_out_of_range", "points[0]"),
        ({"frames": None, "keys": [{"frame": 3, "bvh": _line(WALK_TEXT, 0)}]}, "frames_required", "frames"),
    ],
)
def test_bad_keys_and_points_are_named(keyed: Pipeline, extra: dict, code: str | None, named: str | None) -> None:
    if code is None:
        with pytest.raises(ValueError):
            _req(**extra)
        return
    with pytest.raises(APIError) as err:
        keyed.interpolate(_req(**extra))
    assert err.value.status == 422 and err.value.code == code
    assert named in err.value.message


def test_a_model_without_keys_refuses_them(two_channel_pair: tuple[Path, Path], request: pytest.FixtureRequest) -> None:
    """An export from before keys (a two-channel mask): 422 keys_unsupported for dmin; slerp
    still goes through the keys."""
    e = Engine(*two_channel_pair)
    request.addfinalizer(e.close)
    p = Pipeline(e)
    assert p.engine is not None and p.engine.mask_channels == 2
    k = [{"frame": 5, "bvh": _line(WALK_TEXT, 20)}]
    with pytest.raises(APIError) as err:
        p.interpolate(_req(keys=k))
    assert err.value.code == "keys_unsupported"
    rot = np.asarray(p.interpolate(_req(keys=k, method="slerp")).transition.rotations)
    assert _rot_err_deg(rot[4], WALK.lrot[20]) < 1e-3
