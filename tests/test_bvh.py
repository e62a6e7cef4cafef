"""BVH reader and writer: hand-computed FK, layouts, round trips and every kind of bad input."""

from __future__ import annotations

import io
import itertools
from pathlib import Path

import numpy as np
import pytest
from dmin.motion import quat
from dmin.motion.bvh import BVHError, BVHLimits, parse_bvh, read_bvh, write_bvh
from dmin.motion.clip import Motion
from dmin.motion.kinematics import fk
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

FIXTURES = Path(__file__).parent / "fixtures"
BANDAI = sorted((FIXTURES / "bandai").glob("*.bvh"))
WALK = FIXTURES / "bandai" / "dataset-2_walk_normal_010.bvh"

# Three joints in a chain; frame 0 rest, frame 1 root Z +90 then mid X +90.
TINY = """HIERARCHY
ROOT root
{
\tOFFSET 0 0 0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\tJOINT mid
\t{
\t\tOFFSET 0 10 0
\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t\tJOINT tip
\t\t{
\t\t\tOFFSET 0 10 0
\t\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t\t\tEnd Site
\t\t\t{
\t\t\t\tOFFSET 0 5 0
\t\t\t}
\t\t}
\t}
}
MOTION
Frames:\t2
Frame Time:\t0.0333333
1 2 3 0 0 0 0 0 0 0 0 0
1 2 3 90 0 0 0 90 0 0 0 0
"""


def motion_values(text: str) -> np.ndarray:
    """The numbers of a BVH's motion block, (F, C)."""
    i = text.index("Frame Time")
    i = text.index("\n", i) + 1
    return np.loadtxt(io.StringIO(text[i:]), ndmin=2)


def world(m: Motion) -> np.ndarray:
    return fk(m.lrot, m.lpos, m.parents)[1]


@pytest.fixture(scope="module")
def walk() -> Motion:
    return read_bvh(WALK)


# ----------------------------------------------------------------------------- reading


def test_tiny_fk_hand_computed():
    m = parse_bvh(TINY)
    assert m.names == ["root", "mid", "tip"]
    assert m.parents.tolist() == [-1, 0, 1]
    assert m.frame_time == pytest.approx(0.0333333)
    assert m.channels[1] == ("Zrotation", "Xrotation", "Yrotation")
    np.testing.assert_allclose(m.end_sites[2], [0, 5, 0])
    g = world(m)
    np.testing.assert_allclose(g[0], [[1, 2, 3], [1, 12, 3], [1, 22, 3]], atol=1e-9)
    # Rz(90) takes the mid offset (0,10,0) to (-10,0,0); Rz(90) Rx(90) takes (0,10,0) to (0,0,10).
    np.testing.assert_allclose(g[1], [[1, 2, 3], [-9, 2, 3], [-9, 2, 13]], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(m.lrot, axis=-1), 1.0)


def test_position_channels_replace_offset():
    text = TINY.replace("CHANNELS 3 Zrotation Xrotation Yrotation\n\t\tJOINT tip",
                        "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n\t\tJOINT tip")
    text = text.replace("1 2 3 0 0 0 0 0 0 0 0 0", "1 2 3 0 0 0 0 7 0 0 0 0 0 0 0")
    text = text.replace("1 2 3 90 0 0 0 90 0 0 0 0", "1 2 3 0 0 0 0 7 0 0 0 0 0 0 0")
    m = parse_bvh(text)
    np.testing.assert_allclose(m.lpos[:, 1], [[0, 7, 0], [0, 7, 0]])  # not OFFSET + channels
    np.testing.assert_allclose(world(m)[0, 2], [1, 19, 3])


def test_partial_position_channels_keep_other_offset_axes():
    text = TINY.replace("CHANNELS 3 Zrotation Xrotation Yrotation\n\t\tJOINT tip",
                        "CHANNELS 4 Yposition Zrotation Xrotation Yrotation\n\t\tJOINT tip")
    text = TINY.replace("OFFSET 0 10 0\n\t\tCHANNELS 3", "OFFSET 4 10 0\n\t\tCHANNELS 3")
    text = text.replace("CHANNELS 3 Zrotation Xrotation Yrotation\n\t\tJOINT tip",
                        "CHANNELS 4 Yposition Zrotation Xrotation Yrotation\n\t\tJOINT tip")
    text = text.replace("1 2 3 0 0 0 0 0 0 0 0 0", "1 2 3 0 0 0 8 0 0 0 0 0 0")
    text = text.replace("1 2 3 90 0 0 0 90 0 0 0 0", "1 2 3 0 0 0 9 0 0 0 0 0 0")
    m = parse_bvh(text)
    np.testing.assert_allclose(m.lpos[:, 1], [[4, 8, 0], [4, 9, 0]])
    assert parse_bvh(write_bvh(m)).channels == m.channels


def test_number_spellings():
    for v in ["+.5", "-5.", "1E5", "1e+05", "+0", ".5e-3", "00012"]:
        m = parse_bvh(TINY.replace("1 2 3 90 0 0 0 90", f"1 2 3 {v} 0 0 0 90"))
        expected = quat.from_euler(np.array([float(v), 0.0, 0.0]), "ZXY")
        assert abs(abs(float(quat.dot(m.lrot[1, 0], expected))) - 1.0) < 1e-12
    for v in ["1_0", "0x10", "5e", "1,5", "--1"]:
        assert "not a number" in _err(TINY.replace("1 2 3 90 0 0 0 90", f"1 2 3 {v} 0 0 0 90")).message


def test_formatting_variants_read_the_same():
    ref = parse_bvh(TINY)
    variants = [
        TINY.replace("\n", "\r\n"),
        TINY.replace("\n", "\r"),
        TINY.replace("Frames:\t2", "Frames: 2").replace("Frame Time:\t", "Frame Time: "),
        TINY.replace("Frames:\t2", "Frames:2").replace("\t", "    "),
        TINY.replace("1 2 3 90 0 0 0 90", "1.0E0 2e+00 3.000e-0 9e1 0 -0.0 +0 .9e2"),
        TINY.replace("1 2 3 0 0 0 0 0 0 0 0 0\n", "1 2 3 0 0 0 0 0 0 0 0 0  \n\n"),
        "\ufeff" + TINY,
        TINY.replace("ROOT root\n{", "ROOT root {").replace("End Site\n\t\t\t{", "End Site {"),
        TINY.replace("OFFSET 0 10 0\n\t\tCHANNELS 3", "OFFSET 0\n10 0\n\t\tCHANNELS 3"),
        TINY.rstrip("\n"),
    ]
    for text in variants:
        m = parse_bvh(text)
        np.testing.assert_allclose(world(m), world(ref), atol=1e-9)
        assert m.names == ref.names
    m = parse_bvh(TINY.encode("utf-8"))
    np.testing.assert_allclose(world(m), world(ref))


def test_joint_names_with_spaces_and_unicode():
    text = TINY.replace("JOINT mid", "JOINT left arm").replace("JOINT tip", "JOINT 手")
    m = parse_bvh(text.encode("utf-8"))
    assert m.names == ["root", "left arm", "手"]
    assert parse_bvh(write_bvh(m)).names == m.names


NO_CHANNELS = """HIERARCHY
ROOT root
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT mid
  {
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT tip
    {
      OFFSET 0 10 0
      CHANNELS 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.1
1 2 3 0 0 0 0 0 0
1 2 3 90 0 0 0 90 0
"""


def test_joint_without_channels_and_without_end_site():
    m = parse_bvh(NO_CHANNELS)
    assert m.channels[2] == () and m.end_sites == {}
    np.testing.assert_allclose(m.lrot[:, 2], quat.eye((2,)))
    np.testing.assert_allclose(world(m)[1, 2], [-9, 2, 13], atol=1e-9)
    m2 = parse_bvh(write_bvh(m))
    assert m2.channels == m.channels
    np.testing.assert_allclose(world(m2), world(m), atol=1e-9)


def test_read_sources(tmp_path, walk):
    text = WALK.read_text()
    for m in (parse_bvh(text), parse_bvh(text.encode()), read_bvh(WALK), read_bvh(str(WALK))):
        np.testing.assert_array_equal(m.lpos, walk.lpos)
    p = tmp_path / "x.bvh"
    p.write_text(TINY)
    assert read_bvh(p).num_frames == 2
    # Explicit: a path is always a path, content always content.
    with pytest.raises(OSError):
        read_bvh(TINY)
    with pytest.raises(BVHError, match="HIERARCHY"):
        parse_bvh(str(p))
    with pytest.raises(TypeError):
        read_bvh(TINY.encode())  # type: ignore[arg-type]


def test_bandai_layout(walk):
    assert walk.num_joints == 22 and walk.num_frames == 240
    assert walk.names[:2] == ["joint_Root", "Hips"]
    assert all(c == ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation") for c in walk.channels)
    assert sorted(walk.end_sites) == [5, 9, 13, 17, 21]
    # Hips carries the trajectory in its position channels; they replace its OFFSET.
    vals = motion_values(WALK.read_text())
    np.testing.assert_allclose(walk.lpos[:, 1], vals[:, 6:9])
    assert np.ptp(walk.lpos[:, 1, 2]) > 100.0


@pytest.mark.parametrize("path", BANDAI, ids=lambda p: p.stem)
def test_unit_and_unrolled(path):
    m = read_bvh(path)
    np.testing.assert_allclose(np.linalg.norm(m.lrot, axis=-1), 1.0, atol=1e-12)
    assert (quat.dot(m.lrot[1:], m.lrot[:-1]) >= 0.0).all()


# ----------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("path", BANDAI, ids=lambda p: p.stem)
def test_round_trip_channels_and_world(path):
    text = path.read_text()
    m = parse_bvh(text)
    out = write_bvh(m)
    np.testing.assert_allclose(motion_values(out), motion_values(text), atol=1e-4)
    m2 = parse_bvh(out)
    assert m2.names == m.names and m2.channels == m.channels
    assert m2.parents.tolist() == m.parents.tolist()
    assert m2.frame_time == m.frame_time
    assert sorted(m2.end_sites) == sorted(m.end_sites)
    for j in m.end_sites:
        np.testing.assert_allclose(m2.end_sites[j], m.end_sites[j], atol=1e-6)
    np.testing.assert_allclose(m2.offsets, m.offsets, atol=1e-6)
    np.testing.assert_allclose(world(m2), world(m), atol=1e-3)
    np.testing.assert_allclose(np.abs(quat.dot(m2.lrot, m.lrot)), 1.0, atol=1e-9)


def _relayout(m: Motion, layout) -> Motion:
    return Motion(m.names, m.parents, m.offsets, m.lrot, m.lpos, m.frame_time, [tuple(layout(j)) for j in range(m.num_joints)], m.end_sites)


POS = ("Xposition", "Yposition", "Zposition")


@pytest.mark.parametrize("order", ["".join(p) for p in itertools.permutations("XYZ")])
def test_reencode_in_every_rotation_order(walk, order):
    rot = tuple(f"{a}rotation" for a in order)
    m = _relayout(walk, lambda j: POS + rot)
    text = write_bvh(m)
    assert f"CHANNELS 6 Xposition Yposition Zposition {' '.join(rot)}" in text
    m2 = parse_bvh(text)
    np.testing.assert_allclose(world(m2), world(walk), atol=1e-3)
    # and the re-encoded channels survive another write exactly
    np.testing.assert_allclose(motion_values(write_bvh(m2)), motion_values(text), atol=1e-4)


def test_reencode_rotations_before_positions(walk):
    m = _relayout(walk, lambda j: ("Yrotation", "Xrotation", "Zrotation") + POS)
    m2 = parse_bvh(write_bvh(m))
    assert m2.channels[1] == ("Yrotation", "Xrotation", "Zrotation") + POS
    np.testing.assert_allclose(world(m2), world(walk), atol=1e-3)


def test_reencode_mixed_3_and_6_channels(walk):
    # joint_Root never moves and the Bandai non-trajectory position channels equal their OFFSETs
    # (to 1e-5), so those joints can drop them; alternate orders too.
    orders = ["ZXY", "XYZ", "YZX", "ZYX", "XZY", "YXZ"]

    def layout(j):
        rot = tuple(f"{a}rotation" for a in orders[j % 6])
        return POS + rot if j == 1 or j % 3 == 0 else rot

    m = _relayout(walk, layout)
    text = write_bvh(m)
    assert "CHANNELS 3" in text and "CHANNELS 6" in text
    m2 = parse_bvh(text)
    assert [len(c) for c in m2.channels] == [len(layout(j)) for j in range(m.num_joints)]
    np.testing.assert_allclose(world(m2), world(walk), atol=1e-3)


def test_default_layout_when_motion_has_no_channels(walk):
    m = Motion(walk.names, walk.parents, walk.offsets, walk.lrot, walk.lpos, walk.frame_time)
    m2 = parse_bvh(write_bvh(m))
    assert len(m2.channels[0]) == 6 and len(m2.channels[1]) == 6  # root, and Hips that moves
    np.testing.assert_allclose(world(m2), world(walk), atol=1e-3)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["".join(p) for p in itertools.permutations("XYZ")]))
def test_writer_round_trips_arbitrary_rotations(seed, order):
    rng = np.random.default_rng(seed)
    base = parse_bvh(TINY)
    lrot = quat.unroll(quat.normalize(rng.normal(size=(5, 3, 4))))
    lpos = np.repeat(base.offsets[None], 5, axis=0)
    lpos[:, 0] = rng.uniform(-100, 100, size=(5, 3))
    rot = tuple(f"{a}rotation" for a in order)
    m = Motion(base.names, base.parents, base.offsets, lrot, lpos, 0.05, [POS + rot, rot, rot], base.end_sites)
    m2 = parse_bvh(write_bvh(m))
    np.testing.assert_allclose(np.abs(quat.dot(m2.lrot, m.lrot)), 1.0, atol=1e-9)
    np.testing.assert_allclose(world(m2), world(m), atol=1e-3)


def test_writer_reorders_non_dfs_joint_order():
    # Joints numbered breadth-first: 0 root, 1 a, 2 b, 3 a's child. DFS writes root, a, a1, b.
    lrot = quat.from_euler(np.array([[[0, 0, 0], [90, 0, 0], [0, 45, 0], [0, 0, 30]]], float), "ZXY")
    offsets = np.array([[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 2, 0]], float)
    m = Motion(["root", "a", "b", "a1"], np.array([-1, 0, 0, 1]), offsets, lrot, offsets[None].copy(), 0.1)
    m2 = parse_bvh(write_bvh(m))
    assert m2.names == ["root", "a", "a1", "b"]
    perm = [0, 1, 3, 2]
    np.testing.assert_allclose(world(m2), world(m)[:, perm], atol=1e-6)


# ----------------------------------------------------------------------------- bad input


def _err(text, limits=None) -> BVHError:
    with pytest.raises(BVHError) as info:
        parse_bvh(text, limits)
    assert isinstance(info.value, ValueError)
    return info.value


def _line_of(text: str, needle: str) -> int:
    return text[: text.index(needle)].count("\n") + 1


BAD = {
    "missing close brace": (TINY.replace("\t\t}\n\t}\n}\n", "\t\t}\n\t}\n"), "'}'"),
    "extra close brace": (TINY.replace("\t}\n}\n", "\t}\n}\n}\n"), "unbalanced"),
    "unknown channel": (TINY.replace("CHANNELS 3 Zrotation Xrotation Yrotation\n\t\tJOINT", "CHANNELS 3 Zrotation Wrotation Yrotation\n\t\tJOINT"), "unknown channel name 'Wrotation'"),
    "too few values": (TINY.replace("1 2 3 90 0 0 0 90 0 0 0 0", "1 2 3 90 0 0 0 90 0 0 0"), "too few values: expected 12"),
    "too many values": (TINY.replace("1 2 3 90 0 0 0 90 0 0 0 0", "1 2 3 90 0 0 0 90 0 0 0 0 5"), "too many values: expected 12"),
    "non-numeric": (TINY.replace("1 2 3 90 0 0 0 90", "1 2 3 abc 0 0 0 90"), "'abc' is not a number"),
    "nan": (TINY.replace("1 2 3 90 0 0 0 90", "1 2 3 nan 0 0 0 90"), "NaN and infinity"),
    "inf": (TINY.replace("1 2 3 90 0 0 0 90", "1 2 3 -inf 0 0 0 90"), "NaN and infinity"),
    "overflow": (TINY.replace("1 2 3 90 0 0 0 90", "1 2 3 1e999 0 0 0 90"), "too large"),
    "overflow offset": (TINY.replace("OFFSET 0 10 0", "OFFSET 0 -1e400 0", 1), "too large"),
    "nan offset": (TINY.replace("OFFSET 0 10 0", "OFFSET 0 NaN 0", 1), "NaN and infinity"),
    "zero frames": (TINY.replace("Frames:\t2", "Frames:\t0"), "zero frames"),
    "negative frames": (TINY.replace("Frames:\t2", "Frames:\t-2"), "not a non-negative integer"),
    "zero frame time": (TINY.replace("0.0333333", "0"), "must be positive"),
    "negative frame time": (TINY.replace("0.0333333", "-0.1"), "must be positive"),
    "nan frame time": (TINY.replace("0.0333333", "nan"), "NaN"),
    "duplicate names": (TINY.replace("JOINT tip", "JOINT mid"), "duplicate joint name 'mid'"),
    "fewer frames than declared": (TINY.replace("Frames:\t2", "Frames:\t3"), "only 2 motion lines"),
    "more frames than declared": (TINY.replace("Frames:\t2", "Frames:\t1"), "more motion lines"),
    "no motion": (TINY[: TINY.index("MOTION")], "no MOTION"),
    "no frames line": (TINY[: TINY.index("Frames")], "Frames"),
    "no frame time line": (TINY[: TINY.index("Frame Time")], "Frame Time"),
    "not bvh": ("hello\nworld\n", "HIERARCHY"),
    "empty": ("\n", "HIERARCHY"),
    "channel count mismatch": (TINY.replace("CHANNELS 3 Zrotation Xrotation Yrotation\n\t\tJOINT", "CHANNELS 4 Zrotation Xrotation Yrotation\n\t\tJOINT"), "declares 4 channels but lists 3"),
    "duplicate channel": (TINY.replace("CHANNELS 3 Zrotation Xrotation Yrotation\n\t\tJOINT", "CHANNELS 3 Zrotation Xrotation Zrotation\n\t\tJOINT"), "appears twice"),
    "too many channels": (TINY.replace("CHANNELS 6", "CHANNELS 7"), "at most 6"),
    "short offset": (TINY.replace("OFFSET 0 10 0", "OFFSET 0 10", 1), "OFFSET needs 3 numbers"),
    "missing offset": (TINY.replace("\t\t\tOFFSET 0 10 0\n", "", 1), "no OFFSET"),
    "two roots": (TINY.replace("MOTION", "ROOT other\n{\n\tOFFSET 0 0 0\n}\nMOTION"), "more than one ROOT"),
    "junk in joint": (TINY.replace("\t\tCHANNELS 3 Zrotation Xrotation Yrotation\n\t\tJOINT", "\t\tFOO\n\t\tCHANNELS 3 Zrotation Xrotation Yrotation\n\t\tJOINT"), "unexpected 'FOO'"),
    "nameless joint": (TINY.replace("JOINT mid", "JOINT"), "joint without a name"),
    "nul bytes": (TINY.replace("0.0333333", "0.03\x00"), "NUL"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_bvh(case):
    text, message = BAD[case]
    e = _err(text)
    assert message in e.message, e.message
    assert e.line is None or 1 <= e.line <= text.count("\n") + 1
    assert str(e).startswith(f"line {e.line}: ") if e.line is not None else True
    _err(text.encode("utf-8"))  # the same from bytes


def test_bad_bvh_line_numbers():
    cases = [
        (BAD["unknown channel"][0], "Wrotation"),
        (BAD["too few values"][0], "1 2 3 90"),
        (BAD["non-numeric"][0], "1 2 3 abc"),
        (BAD["nan"][0], "1 2 3 nan"),
        (BAD["duplicate names"][0], "JOINT mid\n\t\t{\n\t\t\tOFFSET 0 10 0\n\t\t\tCHANNELS 3 Zrotation Xrotation Yrotation\n\t\t\tEnd"),
        (BAD["zero frames"][0], "Frames"),
        (BAD["zero frame time"][0], "Frame Time"),
        (BAD["more frames than declared"][0], "1 2 3 90"),
        (BAD["extra close brace"][0], "}\n}\nMOTION"),
    ]
    for text, needle in cases:
        expected = _line_of(text, needle)
        if needle.startswith("}\n}"):
            expected += 1
        assert _err(text).line == expected, (needle, _err(text))


# ----------------------------------------------------------------------------- header numbers

# Every numeric field of TINY's header: (its text, the same with {} for the number, the number).
HEADER_FIELDS = {
    "frames": ("Frames:\t2", "Frames:\t{}", "2"),
    "frame time": ("Frame Time:\t0.0333333", "Frame Time:\t{}", "0.0333333"),
    "channels": ("CHANNELS 3 Zrotation Xrotation Yrotation\n\t\tJOINT tip", "CHANNELS {} Zrotation Xrotation Yrotation\n\t\tJOINT tip", "3"),
    "root offset": ("OFFSET 0 0 0", "OFFSET 0 {} 0", "0"),
    "joint offset": ("OFFSET 0 10 0", "OFFSET 0 {} 0", "10"),
    "end site offset": ("OFFSET 0 5 0", "OFFSET 0 {} 0", "5"),
}


def with_field(field: str, number: str) -> tuple[str, int]:
    """TINY with one header field's number replaced; (the text, the field's line)."""
    old, template, _ = HEADER_FIELDS[field]
    return TINY.replace(old, template.format(number), 1), _line_of(TINY, old)


# Digits Python's int/float read but a BVH reader must not: Arabic-Indic, extended
# Arabic-Indic, fullwidth, Devanagari, NKo, mathematical bold (Nd); superscripts, circled,
# fractions (No); Roman numerals (Nl); and float()'s underscore.
ODD_DIGITS = "١٢۳４०߃𝟑²³¹①½ⅫⅣ_"
unicode_digits = st.one_of(
    st.sampled_from(ODD_DIGITS),
    st.characters(categories=("Nd", "No", "Nl"), exclude_characters="0123456789"),
)


@settings(max_examples=150, deadline=None, database=None)
@given(st.sampled_from(sorted(HEADER_FIELDS)), st.data())
def test_header_numbers_in_unicode_digits_are_refused(field: str, data: st.DataObject) -> None:
    """A digit of any header number replaced by (or a character inserted as) a non-ASCII
    digit: a BVHError on that field's line, never a ValueError of int() or a value read."""
    _, _, number = HEADER_FIELDS[field]
    odd = data.draw(unicode_digits)
    at = data.draw(st.integers(0, len(number)))
    replace = data.draw(st.booleans()) and at < len(number)
    spelled = number[:at] + odd + number[at + replace :]
    text, line = with_field(field, spelled)
    for source in (text, text.encode("utf-8")):
        e = _err(source)
        assert e.line == line, (field, spelled, e)
        assert f"line {line}: " in str(e)


@pytest.mark.parametrize("field", sorted(HEADER_FIELDS))
def test_header_numbers_in_ascii_read(field: str) -> None:
    """The control of the test above: each field as spelled reads, with leading zeros too."""
    _, _, number = HEADER_FIELDS[field]
    ref = parse_bvh(TINY)
    m = parse_bvh(with_field(field, "000" + number)[0])
    np.testing.assert_allclose(world(m), world(ref))
    assert m.frame_time == ref.frame_time


def test_header_counts_with_thousands_of_digits() -> None:
    """Beyond Python's int-string limit (4300 digits): refused as over the limit, by line."""
    for field, words in (("frames", "more than the limit of 100000"), ("channels", "at most 6")):
        text, line = with_field(field, "9" * 5000)
        e = _err(text)
        assert words in e.message and e.line == line, e
        assert len(str(e)) < 200  # the count is not echoed in full
    # Leading zeros do not count towards the limit: it is still the number 2.
    assert parse_bvh(with_field("frames", "0" * 5000 + "2")[0]).num_frames == 2
    text, line = with_field("joint offset", "1" + "0" * 5000)
    assert "too large" in _err(text).message and _err(text).line == line


def test_long_joint_names_are_clipped_in_errors() -> None:
    long = "x" * 100_000
    for text in (
        TINY.replace("JOINT tip", f"JOINT {long}").replace("CHANNELS 3 Zrotation Xrotation Yrotation\n\t\t\tEnd", "CHANNELS 7 Zrotation Xrotation Yrotation\n\t\t\tEnd"),
        TINY.replace("JOINT mid", f"JOINT {long}").replace("JOINT tip", f"JOINT {long}"),
        TINY.replace("JOINT tip", f"JOINT {long}").replace("\t\t\tOFFSET 0 5 0\n", ""),
    ):
        e = _err(text)
        assert len(str(e)) < 200, str(e)[:300]


def test_limits():
    assert "joints" in _err(TINY, BVHLimits(max_joints=2)).message
    assert parse_bvh(TINY, BVHLimits(max_joints=3)).num_joints == 3
    assert "frames" in _err(TINY, BVHLimits(max_frames=1)).message
    assert "bytes" in _err(TINY, BVHLimits(max_bytes=100)).message
    assert "bytes" in _err(TINY.encode(), BVHLimits(max_bytes=100)).message
    assert BVHLimits().max_joints == 256 and BVHLimits().max_frames == 100_000


def test_limits_on_a_file(tmp_path):
    p = tmp_path / "x.bvh"
    p.write_text(TINY)
    with pytest.raises(BVHError, match="bytes"):
        read_bvh(p, BVHLimits(max_bytes=100))


def test_deep_hierarchy_hits_joint_limit_not_recursion():
    text = "HIERARCHY\nROOT r\n{\nOFFSET 0 0 0\n" + "".join(f"JOINT j{i}\n{{\nOFFSET 0 1 0\n" for i in range(5000))
    e = _err(text)
    assert "256 joints" in e.message


def test_invalid_utf8():
    data = TINY.encode().replace(b"JOINT tip", b"JOINT \xff\xfe")
    e = _err(data)
    assert "UTF-8" in e.message and e.line == _line_of(TINY, "JOINT tip")


def test_every_truncation_is_a_bvh_error_or_complete():
    full = parse_bvh(TINY)
    for cut in range(len(TINY)):
        text = TINY[:cut]
        try:
            m = parse_bvh(text)
        except BVHError:
            continue
        # Only cuts inside the last line's trailing part may still parse: the last value shortened.
        assert m.num_frames == 2 and cut >= TINY.rindex("\n", 0, len(TINY) - 1)
        np.testing.assert_allclose(world(m)[0], world(full)[0])


def test_truncated_real_file():
    text = WALK.read_text()
    for frac in (0.1, 0.5, 0.9, 0.999):
        e = _err(text[: int(len(text) * frac)])
        assert "truncated" in e.message or "expected" in e.message


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=2000))
def test_binary_garbage(data):
    with pytest.raises(BVHError):
        parse_bvh(data)


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_mutations_raise_only_bvh_error(data):
    text = TINY
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(text) - 1))
        kind = data.draw(st.sampled_from(["delete", "insert", "replace"]))
        ch = data.draw(st.sampled_from(list("{}\n\t -.e0123456789xnaNIfABZ\x00é")))
        if kind == "delete":
            text = text[:i] + text[i + 1 :]
        elif kind == "insert":
            text = text[:i] + ch + text[i:]
        else:
            text = text[:i] + ch + text[i + 1 :]
    try:
        m = parse_bvh(text)
    except BVHError as e:
        # the line-by-line diagnosis names the problem; the generic fallback is never needed
        assert e.message and "could not be parsed" not in e.message, e.message
        return
    assert np.isfinite(m.lrot).all() and np.isfinite(m.lpos).all()
    np.testing.assert_allclose(np.linalg.norm(m.lrot, axis=-1), 1.0, atol=1e-9)


@pytest.fixture(params=[True, False], ids=["compiled", "numpy"])
def spelling(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> None:
    """format_rows with motion.fast_digits' compiled spelling, and with numpy's."""
    from dmin.motion import jit

    if request.param and not jit.enable():
        pytest.skip("numba is not installed (the jit extra)")
    monkeypatch.setattr(jit, "ENABLED", request.param)


@pytest.mark.parametrize("scale", [1e-7, 1e-3, 1.0, 180.0, 1e4, 3e6, 1e11])
@pytest.mark.parametrize("precision", [0, 3, 6, 9])
def test_format_rows_is_printf(scale: float, precision: int, spelling: None) -> None:
    from dmin.motion.bvh import format_rows

    rng = np.random.default_rng(int(scale * 7) % 1000 + precision)
    v = rng.normal(size=(23, 57)) * scale
    v[0, :8] = [-0.0, 0.0, -1e-9, 1e-9, 0.5, -0.5, 2.5e-7, -999999.9999995]
    v[1] = np.round(v[1] * 2 * 10**precision) / (2 * 10**precision)  # exact binary ties
    v[2] = np.round(v[2])
    row = " ".join([f"%.{precision}f"] * v.shape[1])
    assert format_rows(v, precision) == [row % tuple(r) for r in v.tolist()]


def test_format_rows_edges(spelling: None) -> None:
    from dmin.motion.bvh import format_rows

    assert format_rows(np.array([[-0.5, 0.25], [1.0, -2.0]])) == ["-0.500000 0.250000", "1.000000 -2.000000"]
    assert format_rows(np.array([[-0.25]]), 0) == ["-0"]
    assert format_rows(np.zeros((0, 4))) == []
    assert format_rows(np.zeros((2, 0))) == ["", ""]
    assert format_rows(np.array([[np.nan, np.inf, -np.inf, 1e300]])) == ["nan inf -inf " + f"{1e300:.6f}"]
    with pytest.raises(ValueError):
        format_rows(np.zeros(3))


@pytest.mark.parametrize("scale", [1e-7, 0.3, 3.0])
def test_format_rows_small_numbers_only(scale: float, spelling: None) -> None:
    from dmin.motion.bvh import format_rows

    v = np.random.default_rng(3).normal(size=(9, 31)) * scale  # one integer digit everywhere
    row = " ".join(["%.6f"] * v.shape[1])
    assert format_rows(v) == [row % tuple(r) for r in v.tolist()]


@pytest.mark.parametrize("name", ["Left  Arm", "a \t b", "x   y z"])
def test_spaces_inside_a_joint_name_survive(name: str) -> None:
    """A name is the line's text from its first word to its last, as written: joining the words
    made "Left  Arm" "Left Arm", a name the client's file does not have."""
    from dmin.service.bvhcodec import BVHCodec

    text = f"""HIERARCHY
ROOT Hips
{{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT {name}  {{
    OFFSET 1 0 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {{
      OFFSET 0 1 0
    }}
  }}
}}
MOTION
Frames: 1
Frame Time: 0.0333333
0 0 0 0 0 0 10 20 30
"""
    m = parse_bvh(text)
    assert m.names == ["Hips", name]
    assert parse_bvh(write_bvh(m)).names == ["Hips", name]
    codec = BVHCodec()
    for _ in range(2):  # new header, then cached
        assert codec.read(text, BVHLimits()).motion.names == ["Hips", name]


# ---------------------------------------------------------------- mutants the suite did not notice


@pytest.mark.parametrize(
    "name, ok",
    [("Left Arm 2", True), ("Hips", True), ("a  b", False), ("a{", False), ("b}", False), ("End Site", False),
     ("MOTION", False), (" a", False), ("", False), ("a\tb", False)],
)
def test_writable_name(name: str, ok: bool) -> None:
    from dmin.motion.bvh import writable_name

    assert writable_name(name) is ok


def test_error_lines_and_messages_at_the_edges() -> None:
    head = TINY.split("MOTION")[0]
    # A hierarchy cut short: the error is on the line after the last one.
    e = _err(head[: head.index("\tJOINT tip")])
    assert e.line == head[: head.index("\tJOINT tip")].count("\n") + 1 and "truncated" in e.message
    e = _err(head)  # no MOTION at all
    assert e.line == head.count("\n") + 1 and "no MOTION" in e.message
    nul = TINY.replace("JOINT tip", "JOINT t\x00ip")
    assert _err(nul).line == _line_of(nul, "t\x00ip")
    e = _err(TINY.replace("Frames:\t2", "Frames: " + "9" * 30))
    assert "9" * 20 + "... frames" in str(e) and "9" * 21 not in str(e)
    e = _err(TINY.replace("Frames:\t2", "Frames: " + "9" * 20))  # exactly the clip's length: whole
    assert "9" * 20 + " frames" in str(e)
    e = _err(TINY.replace("\t\t}\n\t}\n}\n", "\t\t}\n\t}\n"))  # the root never closed
    assert f"(opened on line {_line_of(TINY, '{')})" in str(e)


def test_blank_lines_around_the_motion_header_are_skipped() -> None:
    text = TINY.replace("MOTION\n", "MOTION\n\n  \n").replace("Frames:\t2\n", "Frames:\t2\n\n")
    np.testing.assert_array_equal(parse_bvh(text).lpos, parse_bvh(TINY).lpos)


def test_size_limits_at_the_boundary(tmp_path: Path) -> None:
    n = len(TINY.encode())
    assert parse_bvh(TINY, BVHLimits(max_bytes=n)).num_frames == 2  # exactly the limit: read
    assert "more than the limit" in _err(TINY, BVHLimits(max_bytes=n - 1)).message
    f = tmp_path / "tiny.bvh"
    f.write_bytes(TINY.rstrip("\n").encode())  # its last byte is its last value's
    n = f.stat().st_size
    np.testing.assert_array_equal(read_bvh(f, BVHLimits(max_bytes=n)).lpos, parse_bvh(TINY).lpos)
    with pytest.raises(BVHError, match="more than the limit"):
        read_bvh(f, BVHLimits(max_bytes=n - 1))


def test_parse_hierarchy_alone() -> None:
    from dmin.motion.bvh import parse_hierarchy

    m = parse_hierarchy(TINY.split("MOTION")[0])  # default limits
    ref = parse_bvh(TINY)
    assert m.num_frames == 0 and m.names == ref.names and m.channels == ref.channels
    np.testing.assert_array_equal(m.offsets, ref.offsets)
    with pytest.raises(BVHError, match="NUL"):
        parse_hierarchy(TINY.split("MOTION")[0].replace("mid", "m\x00id"))


@pytest.mark.parametrize("slice_", [1, 5, 17, 1 << 18])
def test_load_values_in_slices_reads_as_one_call(monkeypatch: pytest.MonkeyPatch, slice_: int) -> None:
    """Long motion blocks are read in slices cut at line ends (the GIL is let go between them):
    every block reads as one np.loadtxt call of the whole block does, refusals included."""
    import io
    import warnings

    import dmin.motion.bvh as bvh_mod

    def whole(block: str, f: int, c: int) -> np.ndarray | None:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                v = np.loadtxt(io.StringIO(block), dtype=np.float64, comments=None, ndmin=2)
        except ValueError:
            return None
        return v if v.shape == (f, c) and np.isfinite(v).all() else None

    monkeypatch.setattr(bvh_mod, "_SLICE_CHARS", slice_)
    cases = [
        ("1 2 3\n4 5 6\n7 8 9", 3, 3),
        ("1 2 3\n\n4 5 6\n   \n7 8 9\n", 3, 3),  # blank lines, a trailing newline
        ("-0 -0.0 1e-3\n2.5 -7 .5", 2, 3),
        ("1 2 3\n4 5 6\n7 8", 3, 3),  # a short last line
        ("1 2\n3 4\n5 6 7", 3, 2),  # a long last line
        ("1 2 3\n4 nan 6", 2, 3),
        ("1 2 3\n4 x 6", 2, 3),
        ("1 2 3\n4 5 6", 3, 3),  # fewer lines than frames
        ("1\n2\n3\n4", 3, 1),  # more
        ("", 1, 1),
    ]
    for block, f, c in cases:
        got, want = bvh_mod.load_values(block, f, c), whole(block, f, c)
        assert (got is None) == (want is None), block
        if want is not None:
            assert got is not None
            np.testing.assert_array_equal(got, want)
            assert np.array_equal(np.signbit(got), np.signbit(want))
