"""The JSON clip form: lossless conversion and one clear ClipError per malformed input."""

from __future__ import annotations

import copy
import io
import json
from pathlib import Path

import numpy as np
import pytest
from dmin.motion import quat
from dmin.motion.bvh import BVHLimits, parse_bvh, read_bvh, write_bvh
from dmin.motion.clip import Motion
from dmin.motion.clipjson import ClipError, clip_to_motion, motion_to_clip
from dmin.motion.kinematics import fk
from hypothesis import given, settings
from hypothesis import strategies as st

FIXTURES = Path(__file__).parent / "fixtures" / "bandai"
BANDAI = sorted(FIXTURES.glob("*.bvh"))
WALK = FIXTURES / "dataset-2_walk_normal_010.bvh"


def motion_values(text: str) -> np.ndarray:
    i = text.index("Frame Time")
    i = text.index("\n", i) + 1
    return np.loadtxt(io.StringIO(text[i:]), ndmin=2)


def world(m: Motion) -> np.ndarray:
    return fk(m.lrot, m.lpos, m.parents)[1]


def small_clip() -> dict:
    """3 joints, 2 frames, written by hand."""
    return {
        "skeleton": {
            "joints": [
                {"name": "root", "parent": None, "offset": [0, 0, 0]},
                {"name": "mid", "parent": "root", "offset": [0, 10, 0]},
                {"name": "tip", "parent": "mid", "offset": [0, 10, 0]},
            ]
        },
        "fps": 30,
        "root_positions": [[1, 2, 3], [1, 2, 3]],
        "rotations": [
            [[1, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0]],
            [[0.7071067811865476, 0, 0, 0.7071067811865476], [0.7071067811865476, 0.7071067811865476, 0, 0], [1, 0, 0, 0]],
        ],
        "end_sites": {"tip": [0, 5, 0]},
    }


@pytest.fixture(scope="module")
def walk() -> Motion:
    return read_bvh(WALK)


@pytest.mark.parametrize("path", BANDAI, ids=lambda p: p.stem)
def test_bvh_clip_bvh_is_lossless(path):
    text = path.read_text()
    m = parse_bvh(text)
    clip = json.loads(json.dumps(motion_to_clip(m)))
    m2 = clip_to_motion(clip)
    out = write_bvh(m2)
    np.testing.assert_allclose(motion_values(out), motion_values(text), atol=1e-4)
    m3 = parse_bvh(out)
    assert m3.names == m.names and m3.channels == m.channels and m3.frame_time == m.frame_time
    assert sorted(m3.end_sites) == sorted(m.end_sites)
    np.testing.assert_allclose(world(m3), world(m), atol=1e-3)


def test_clip_shape_and_fields(walk):
    clip = motion_to_clip(walk)
    assert set(clip) == {"skeleton", "fps", "root_positions", "rotations", "joint_positions", "end_sites"}
    joints = clip["skeleton"]["joints"]
    assert [j["name"] for j in joints] == walk.names
    assert joints[0]["parent"] is None and joints[1]["parent"] == "joint_Root"
    assert joints[1]["channels"] == list(walk.channels[1])
    assert clip["fps"] == pytest.approx(30.0, rel=1e-5)
    assert np.array(clip["rotations"]).shape == (240, 22, 4)
    assert np.array(clip["root_positions"]).shape == (240, 3)
    # Every non-root Bandai joint has position channels, so every one is listed by default.
    assert sorted(clip["joint_positions"]) == sorted(walk.names[1:])
    assert set(clip["end_sites"]) == {"Head", "Hand_L", "Hand_R", "Toes_L", "Toes_R"}


def test_moving_option_keeps_only_animated_positions(walk):
    clip = motion_to_clip(walk, positions="moving", tol=1e-4)
    assert list(clip["joint_positions"]) == ["Hips"]
    m2 = clip_to_motion(json.loads(json.dumps(clip)))
    assert m2.channels == walk.channels
    np.testing.assert_allclose(world(m2), world(walk), atol=1e-3)
    with pytest.raises(ValueError):
        motion_to_clip(walk, positions="none")  # type: ignore[arg-type]


def test_hand_written_clip():
    m = clip_to_motion(small_clip())
    assert m.names == ["root", "mid", "tip"] and m.parents.tolist() == [-1, 0, 1]
    assert m.frame_time == pytest.approx(1 / 30)
    # No channels given: 6 for the root, 3 (ZXY) for the others.
    assert m.channels[0][:3] == ("Xposition", "Yposition", "Zposition") and len(m.channels[1]) == 3
    np.testing.assert_allclose(world(m)[1], [[1, 2, 3], [-9, 2, 3], [-9, 2, 13]], atol=1e-9)
    np.testing.assert_allclose(m.end_sites[2], [0, 5, 0])
    m2 = parse_bvh(write_bvh(m))
    np.testing.assert_allclose(world(m2), world(m), atol=1e-6)


def test_non_unit_quaternions_are_normalised_and_unrolled():
    clip = small_clip()
    clip["rotations"][0][1] = [2, 0, 0, 0]
    clip["rotations"][1][2] = [-3, 0, 0, 0]
    m = clip_to_motion(clip)
    np.testing.assert_allclose(np.linalg.norm(m.lrot, axis=-1), 1.0)
    assert (quat.dot(m.lrot[1:], m.lrot[:-1]) >= 0).all()


def test_numpy_arrays_are_accepted(walk):
    clip = motion_to_clip(walk)
    clip["rotations"] = np.asarray(clip["rotations"], dtype=np.float32)
    clip["root_positions"] = np.asarray(clip["root_positions"])
    m = clip_to_motion(clip)
    np.testing.assert_allclose(np.abs(quat.dot(m.lrot, walk.lrot)), 1.0, atol=1e-6)


def test_children_before_parents_are_reordered():
    clip = small_clip()
    j = clip["skeleton"]["joints"]
    clip["skeleton"]["joints"] = [j[2], j[0], j[1]]
    clip["rotations"] = [[f[2], f[0], f[1]] for f in clip["rotations"]]
    m = clip_to_motion(clip)
    assert m.names == ["root", "mid", "tip"]
    np.testing.assert_allclose(world(m), world(clip_to_motion(small_clip())), atol=1e-12)
    assert sorted(m.end_sites) == [2]


def _set(clip: dict, path: list, value) -> dict:
    c = copy.deepcopy(clip)
    node = c
    for k in path[:-1]:
        node = node[k]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return c


_DELETE = object()

BAD = [
    ("not an object", lambda c: [1, 2], ""),
    ("no skeleton", lambda c: _set(c, ["skeleton"], _DELETE), "skeleton: missing"),
    ("no rotations", lambda c: _set(c, ["rotations"], _DELETE), "rotations: missing"),
    ("no fps", lambda c: _set(c, ["fps"], _DELETE), "fps: missing"),
    ("joints not a list", lambda c: _set(c, ["skeleton", "joints"], "abc"), "skeleton.joints: expected a list"),
    ("no joints", lambda c: _set(c, ["skeleton", "joints"], []), "skeleton.joints: no joints"),
    ("joint not object", lambda c: _set(c, ["skeleton", "joints", 1], 5), "skeleton.joints[1]: expected an object"),
    ("nameless", lambda c: _set(c, ["skeleton", "joints", 1, "name"], ""), "skeleton.joints[1].name"),
    ("name with brace", lambda c: _set(c, ["skeleton", "joints", 1, "name"], "a{b"), "skeleton.joints[1].name"),
    ("duplicate name", lambda c: _set(c, ["skeleton", "joints", 2, "name"], "mid"), "skeleton.joints[2].name: duplicate"),
    ("no parent key", lambda c: _set(c, ["skeleton", "joints", 1, "parent"], _DELETE), "skeleton.joints[1].parent: missing"),
    ("unknown parent", lambda c: _set(c, ["skeleton", "joints", 2, "parent"], "nope"), "skeleton.joints[2].parent: unknown joint 'nope'"),
    ("parent not a string", lambda c: _set(c, ["skeleton", "joints", 2, "parent"], 1), "skeleton.joints[2].parent: expected a joint name"),
    ("self parent", lambda c: _set(c, ["skeleton", "joints", 2, "parent"], "tip"), "skeleton.joints[2].parent"),
    ("two roots", lambda c: _set(c, ["skeleton", "joints", 2, "parent"], None), "exactly one root"),
    ("cycle", lambda c: _set(_set(c, ["skeleton", "joints", 1, "parent"], "tip"), ["skeleton", "joints", 2, "parent"], "mid"), "cycle"),
    ("short offset", lambda c: _set(c, ["skeleton", "joints", 1, "offset"], [0, 1]), "skeleton.joints[1].offset: expected 3 numbers"),
    ("string offset", lambda c: _set(c, ["skeleton", "joints", 1, "offset"], [0, "1", 0]), "skeleton.joints[1].offset[1]: expected a number"),
    ("nan offset", lambda c: _set(c, ["skeleton", "joints", 1, "offset"], [0, float("nan"), 0]), "skeleton.joints[1].offset[1]: nan is not finite"),
    ("bad channel", lambda c: _set(c, ["skeleton", "joints", 1, "channels"], ["Zrotation", "Wrotation"]), "skeleton.joints[1].channels[1]: unknown channel"),
    ("twice channel", lambda c: _set(c, ["skeleton", "joints", 1, "channels"], ["Zrotation", "Zrotation"]), "skeleton.joints[1].channels: a channel appears twice"),
    ("zero fps", lambda c: _set(c, ["fps"], 0), "fps: expected a positive number"),
    ("string fps", lambda c: _set(c, ["fps"], "30"), "fps: expected a positive number"),
    ("bool fps", lambda c: _set(c, ["fps"], True), "fps: expected a positive number"),
    ("inf fps", lambda c: _set(c, ["fps"], float("inf")), "fps"),
    ("rotations not list", lambda c: _set(c, ["rotations"], {"a": 1}), "rotations: expected a list of frames"),
    ("no frames", lambda c: _set(_set(c, ["rotations"], []), ["root_positions"], []), "rotations: no frames"),
    ("missing joint", lambda c: _set(c, ["rotations", 1], [[1, 0, 0, 0]] * 2), "rotations[1]: expected 3 joints, got 2"),
    ("3-number quat", lambda c: _set(c, ["rotations", 1, 2], [1, 0, 0]), "rotations[1][2]: expected 4 numbers"),
    ("string in quat", lambda c: _set(c, ["rotations", 1, 2], [1, 0, "0", 0]), "rotations[1][2][2]: expected a number, got '0'"),
    ("bool in quat", lambda c: _set(c, ["rotations", 1, 2], [True, 0, 0, 0]), "rotations[1][2][0]: expected a number"),
    ("null in quat", lambda c: _set(c, ["rotations", 1, 2], [None, 0, 0, 0]), "rotations[1][2][0]: expected a number, got null"),
    ("nan quat", lambda c: _set(c, ["rotations", 0, 1], [float("nan"), 0, 0, 0]), "rotations[0][1][0]: nan is not finite"),
    ("inf quat", lambda c: _set(c, ["rotations", 0, 1], [1, float("inf"), 0, 0]), "rotations[0][1][1]: inf is not finite"),
    ("zero quat", lambda c: _set(c, ["rotations", 1, 1], [0, 0, 0, 0]), "rotations[1][1]: zero-length quaternion"),
    ("root positions frames", lambda c: _set(c, ["root_positions"], [[0, 0, 0]]), "root_positions: expected 2 frames, got 1"),
    ("root positions shape", lambda c: _set(c, ["root_positions", 1], [0, 0]), "root_positions[1]: expected 3 numbers"),
    ("joint positions not object", lambda c: _set(c, ["joint_positions"], [1]), "joint_positions: expected an object"),
    ("joint positions unknown", lambda c: _set(c, ["joint_positions"], {"nope": [[0, 0, 0]] * 2}), "joint_positions.nope: unknown joint"),
    ("joint positions root", lambda c: _set(c, ["joint_positions"], {"root": [[0, 0, 0]] * 2}), "joint_positions.root: the root"),
    ("joint positions shape", lambda c: _set(c, ["joint_positions"], {"mid": [[0, 0, 0], [0, 0]]}), "joint_positions.mid[1]: expected 3 numbers"),
    ("joint positions odd name", lambda c: _set(_set(c, ["skeleton", "joints", 1, "name"], "left arm"), ["skeleton", "joints", 2, "parent"], "left arm") | {"joint_positions": {"left arm": [[0, 0]]}}, "joint_positions['left arm']: expected 2 frames, got 1"),
    ("joint positions without channels", lambda c: _set(_set(c, ["skeleton", "joints", 1, "channels"], ["Zrotation", "Xrotation", "Yrotation"]), ["joint_positions"], {"mid": [[0, 0, 0]] * 2}), "joint_positions.mid: joint 'mid' has no position channels"),
    ("end sites unknown", lambda c: _set(c, ["end_sites"], {"x": [0, 0, 0]}), "end_sites.x: unknown joint"),
    ("end sites short", lambda c: _set(c, ["end_sites"], {"tip": [0, 0]}), "end_sites.tip: expected 3 numbers"),
]


@pytest.mark.parametrize("case", BAD, ids=[b[0] for b in BAD])
def test_bad_clip(case):
    _, make, message = case
    with pytest.raises(ClipError) as info:
        clip_to_motion(make(small_clip()))
    assert isinstance(info.value, ValueError)
    assert message in str(info.value), str(info.value)
    assert str(info.value).startswith(info.value.path)


def test_clip_limits():
    with pytest.raises(ClipError, match="limit"):
        clip_to_motion(small_clip(), BVHLimits(max_joints=2))
    with pytest.raises(ClipError, match="limit"):
        clip_to_motion(small_clip(), BVHLimits(max_frames=1))


@pytest.mark.parametrize(
    "name",
    ["a\tb", "a\u00a0b", "a\u2028b", "a\x00b", "End", "MOTION", "ROOT", "End Site", "a  b", " a", "a{", "\u3000x"],
)
def test_names_that_cannot_survive_bvh_are_refused(name: str) -> None:
    """The JSON form takes only names a BVH file reads back as written: the service's own BVH
    output would otherwise be refused by the service."""
    from dmin.motion.bvh import parse_bvh, writable_name

    clip = small_clip()
    clip["skeleton"]["joints"][1]["name"] = name
    clip["skeleton"]["joints"][2]["parent"] = name
    with pytest.raises(ClipError, match="cannot be a BVH joint name"):
        clip_to_motion(clip)
    assert not writable_name(name)
    good = small_clip()
    good["skeleton"]["joints"][1]["name"] = "Left Arm 2"
    good["skeleton"]["joints"][2]["parent"] = "Left Arm 2"
    assert parse_bvh(write_bvh(clip_to_motion(good))).names[1] == "Left Arm 2"


@settings(max_examples=300, deadline=None, derandomize=True, database=None)
@given(
    st.lists(
        st.one_of(
            st.characters(categories=("L", "N", "P", "S", "Zs", "Zl", "Zp", "Cc", "Cf")),
            st.sampled_from([" ", "  ", "\t", "{", "}", "\u00a0", "\u2028", "\x00", "End", "ROOT", "MOTION", "Site"]),
        ),
        min_size=1,
        max_size=8,
    ).map("".join)
)
def test_any_json_name_is_refused_or_survives_bvh(name: str) -> None:
    """The JSON form's names against the BVH name grammar: a name is refused as one BVH cannot
    hold, or the service's BVH output of the clip reads back with that very name."""
    from dmin.motion.bvh import parse_bvh

    clip = small_clip()
    clip["skeleton"]["joints"][1]["name"] = name
    clip["skeleton"]["joints"][2]["parent"] = name
    try:
        m = clip_to_motion(clip)
    except ClipError as exc:
        assert exc.path.startswith("skeleton.joints["), str(exc)  # refused as a name, never elsewhere
        return
    assert parse_bvh(write_bvh(m)).names == m.names
