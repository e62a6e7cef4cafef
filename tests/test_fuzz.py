"""Fuzzing the two parsers a request reaches: motion.bvh (BVH text) and motion.clipjson (the
JSON clip form). Whatever the input, only BVHError / ClipError may come out, and each parse is
bounded in time.

tests/test_bvh.py already fuzzes the BVH reader with random bytes and single-character edits of
a tiny file; here the inputs are token-level: real Bandai clips (tests/fixtures/bandai) cut,
with tokens swapped, dropped, duplicated or replaced by huge numbers, braces nested deep, and
JSON clips generated or taken from a real file with one field broken. CI runs ~200 examples
in all; ``scripts/fuzz_long.py`` runs the same checks for as many cases as you ask.
"""

from __future__ import annotations

import copy
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from dmin.motion.bvh import BVHError, BVHLimits, parse_bvh
from dmin.motion.clipjson import ClipError, clip_to_motion, motion_to_clip
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parent.parent
BANDAI = Path(__file__).resolve().parent / "fixtures" / "bandai"
EXAMPLES = ROOT / "service" / "examples"
# Seconds one parse may take on a loaded CI machine; real clips parse in a few ms.
PARSE_BOUND_S = 2.0
LIMITS = BVHLimits()


def _real_texts() -> list[str]:
    files = sorted(BANDAI.glob("*.bvh")) or sorted(EXAMPLES.glob("*.bvh"))
    out = []
    for f in files[:3]:
        text = f.read_text()
        # Keep the hierarchy and the first 12 frames: the same grammar, a fraction of the time.
        head, motion = text.split("MOTION", 1)
        lines = motion.strip().splitlines()
        rows = lines[2:14]
        out.append(f"{head}MOTION\nFrames: {len(rows)}\n{lines[1]}\n" + "\n".join(rows) + "\n")
    return out


REAL = _real_texts()
REAL_CLIPS = [motion_to_clip(parse_bvh(t)) for t in REAL[:2]]

HUGE = ["1e308", "1e309", "-1e999", "9" * 400, "nan", "inf", "-0", "0x10", "1_000", "１２"]
KEYWORDS = [
    "{",
    "}",
    "ROOT",
    "JOINT",
    "End",
    "Site",
    "OFFSET",
    "CHANNELS",
    "MOTION",
    "Frames:",
    "Frame",
    "Time:",
]


# ---------------------------------------------------------------- strategies


@st.composite
def mutated_bvh(draw: st.DrawFn) -> str:
    """A real clip with 1-4 token-level edits, maybe cut short."""
    text = draw(st.sampled_from(REAL))
    tokens = text.split(" ")
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(tokens) - 1))
        op = draw(st.sampled_from(["swap", "drop", "dup", "huge", "keyword", "newline"]))
        if op == "swap":
            j = draw(st.integers(0, len(tokens) - 1))
            tokens[i], tokens[j] = tokens[j], tokens[i]
        elif op == "drop":
            del tokens[i]
        elif op == "dup":
            tokens.insert(i, tokens[i])
        elif op == "huge":
            tokens[i] = draw(st.sampled_from(HUGE))
        elif op == "keyword":
            tokens[i] = draw(st.sampled_from(KEYWORDS))
        else:
            tokens[i] = tokens[i] + "\n"
        if not tokens:
            break
    out = " ".join(tokens)
    if draw(st.booleans()):
        out = out[: draw(st.integers(0, len(out)))]
    return out


@st.composite
def nested_bvh(draw: st.DrawFn) -> str:
    """Joints nested deeper than any skeleton, or braces with nothing in them."""
    depth = draw(st.integers(1, 3000))
    if draw(st.booleans()):
        body = "".join(
            f"JOINT j{k}\n{{\nOFFSET 0 0 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n" for k in range(depth)
        )
        tail = "}\n" * draw(st.integers(0, depth + 1))
        return "HIERARCHY\nROOT r\n{\nOFFSET 0 0 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n" + body + tail
    return "HIERARCHY\nROOT r\n" + "{" * depth + "}" * draw(st.integers(0, depth))


_json_leaf = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
)
json_values = st.recursive(
    _json_leaf,
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=6), inner, max_size=5),
    max_leaves=40,
)

_CLIP_KEYS = ["skeleton", "fps", "root_positions", "rotations", "joint_positions", "end_sites"]


@st.composite
def broken_clip(draw: st.DrawFn) -> Any:
    """A real clip (JSON form) with one field, somewhere down its tree, replaced or removed."""
    clip = copy.deepcopy(draw(st.sampled_from(REAL_CLIPS)))
    node: Any = clip
    key: Any = draw(st.sampled_from([k for k in _CLIP_KEYS if k in clip]))
    parent: Any = clip
    for _ in range(draw(st.integers(0, 4))):
        child = parent[key]
        if isinstance(child, dict) and child:
            parent, key = child, draw(st.sampled_from(sorted(child)))
        elif isinstance(child, list) and child:
            parent, key = child, draw(st.integers(0, len(child) - 1))
        else:
            break
    node = parent
    if draw(st.integers(0, 4)) == 0 and isinstance(node, dict):
        del node[key]
    else:
        node[key] = draw(
            st.one_of(
                json_values,
                st.sampled_from([float("nan"), float("inf"), -1e308, 1e308, 0, [], {}, "", [[[]]]]),
                st.just(_deep(draw(st.integers(50, 2000)))),
            )
        )
    return clip


def _deep(n: int) -> Any:
    v: Any = [1.0, 0.0, 0.0, 0.0]
    for _ in range(n):
        v = [v]
    return v


# ---------------------------------------------------------------- checks (shared with scripts/fuzz_long.py)


def check_bvh(text: str | bytes) -> None:
    t0 = time.perf_counter()
    try:
        m = parse_bvh(text, limits=LIMITS) if isinstance(text, str) else parse_bvh(text)
    except BVHError as e:
        assert e.message
    else:
        assert np.isfinite(m.lrot).all() and np.isfinite(m.lpos).all()
        assert m.num_frames >= 1 and m.frame_time > 0
    dt = time.perf_counter() - t0
    assert dt < PARSE_BOUND_S, f"parse took {dt:.2f} s"


def check_clip(obj: Any) -> None:
    t0 = time.perf_counter()
    try:
        m = clip_to_motion(obj)
    except ClipError as e:
        assert str(e)
    else:
        assert np.isfinite(m.lrot).all() and np.isfinite(m.lpos).all()
        np.testing.assert_allclose(np.linalg.norm(m.lrot, axis=-1), 1.0, atol=1e-6)
        assert math.isfinite(m.frame_time) and m.frame_time > 0
    dt = time.perf_counter() - t0
    assert dt < PARSE_BOUND_S, f"validation took {dt:.2f} s"


def check_clip_json(raw: str) -> None:
    """The way the service sees a clip: JSON text first (orjson/json), then the validator."""
    try:
        obj = json.loads(raw)
    except (ValueError, RecursionError):
        return
    check_clip(obj)


# ---------------------------------------------------------------- CI tests (~200 examples)

_FAST = settings(
    max_examples=50,
    deadline=int(PARSE_BOUND_S * 1000),
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    database=None,
)


def test_real_texts_parse() -> None:
    assert REAL and REAL_CLIPS
    for t in REAL:
        assert parse_bvh(t).num_frames == 12


@_FAST
@given(mutated_bvh())
def test_mutated_real_bvh(text: str) -> None:
    check_bvh(text)


@settings(_FAST, max_examples=20)
@given(nested_bvh())
def test_nested_bvh(text: str) -> None:
    check_bvh(text)


@settings(_FAST, max_examples=30)
@given(json_values)
def test_generated_json_clip(obj: Any) -> None:
    check_clip(obj)
    check_clip({"skeleton": obj, "fps": 30, "root_positions": obj, "rotations": obj})


@_FAST
@given(broken_clip())
def test_real_clip_one_field_broken(obj: Any) -> None:
    check_clip(obj)


@settings(_FAST, max_examples=20)
@given(st.binary(max_size=400), st.sampled_from(REAL))
def test_bytes_spliced_into_real_bvh(junk: bytes, text: str) -> None:
    raw = text.encode()
    at = len(raw) // 3
    check_bvh(raw[:at] + junk + raw[at:])


def test_huge_deep_inputs_are_bounded() -> None:
    check_bvh("HIERARCHY\nROOT r\n" + "{" * 200_000)
    check_clip({"skeleton": {"joints": _deep(5000)}, "fps": 30, "root_positions": [], "rotations": []})
    check_clip({**REAL_CLIPS[0], "rotations": _deep(5000)})
    with pytest.raises(ClipError):
        clip_to_motion({**REAL_CLIPS[0], "fps": 10**400})


# ---------------------------------------------------------------- the service's frame reader

FRAME_TOKENS = [
    "+1.5", ".5", "5.", "-0", "0", "-0.0", "1e-0", "1E5", "00.5", "12345678901234567890123",
    "1.2.3", "--1", "1e", "e5", "-", ".", "nan", "inf", "1e400", "1e-400", "0x1", "1,5", "[1]",
    "true", "\t", "  ", " \n", "\n\n", "", "7",
]


@st.composite
def mutated_frames(draw: st.DrawFn) -> str:
    """A real clip with 1-3 tokens of its frame block replaced by number-like or broken text."""
    text = draw(st.sampled_from(REAL))
    head, block = text.split("Frame Time:", 1)
    time_line, frames = block.split("\n", 1)
    tokens = frames.split(" ")
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(tokens) - 1))
        tokens[i] = draw(st.sampled_from(FRAME_TOKENS)) + ("\n" if tokens[i].endswith("\n") else "")
    return f"{head}Frame Time:{time_line}\n" + " ".join(tokens)


@_FAST
@given(mutated_frames(), st.sampled_from([None, ("last", 5), ("first", 5)]))
def test_codec_frames_read_like_read_bvh(text: str, keep: Any) -> None:
    """The service's fast frame reader (orjson, np.loadtxt) accepts and rejects exactly what
    read_bvh does, with its message, and reads the same numbers."""
    from dmin.service.bvhcodec import BVHCodec

    codec = BVHCodec()
    codec.read(REAL[0], LIMITS)  # cache the header: the fast path
    codec.read(REAL[1], LIMITS)
    codec.read(REAL[2], LIMITS)
    try:
        ref = parse_bvh(text)
    except BVHError as exc:
        with pytest.raises(BVHError) as got:
            codec.read(text, LIMITS, keep)
        assert str(got.value) == str(exc)
        return
    p = codec.read(text, LIMITS, keep)
    lo, hi = p.start, p.start + p.motion.num_frames
    np.testing.assert_array_equal(p.motion.lpos.view(np.int64), ref.lpos[lo:hi].view(np.int64))
    dots = np.abs(np.sum(p.motion.lrot * ref.lrot[lo:hi], axis=-1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-12)  # the same rotations (sign unrolled per read)


# ---------------------------------------------------------------- header numbers, cached header

# Digits int()/float() read but the BVH grammar does not (tests/test_bvh.py fuzzes every header
# field of a fresh header with the same alphabet): here the fields a cached header leaves to the
# service's codec to read, ``Frames:`` and ``Frame Time:``.
ODD_DIGITS = st.one_of(
    st.sampled_from("١٢۳４०߃𝟑²³¹①½ⅫⅣ_"),
    st.characters(categories=("Nd", "No", "Nl"), exclude_characters="0123456789"),
)
_COUNT_AT = REAL[0].index("Frames: 12") + len("Frames: ")
_TIME_AT = REAL[0].index("Frame Time:\t0.0333333") + len("Frame Time:\t")


def _respelled(field: str, spelled: str) -> str:
    t = REAL[0]
    at, n = (_COUNT_AT, len("12")) if field == "frames" else (_TIME_AT, len("0.0333333"))
    return t[:at] + spelled + t[at + n :]


def _codec_agrees(text: str) -> None:
    """The codec, with the header cached, refuses ``text`` exactly as read_bvh does (or reads
    the same frames)."""
    from dmin.service.bvhcodec import BVHCodec

    codec = BVHCodec()
    codec.read(REAL[0], LIMITS)  # cache the header: the fast path
    try:
        ref = parse_bvh(text)
    except BVHError as exc:
        with pytest.raises(BVHError) as got:
            codec.read(text, LIMITS)
        assert str(got.value) == str(exc)
        return
    p = codec.read(text, LIMITS)
    np.testing.assert_array_equal(p.motion.lpos, ref.lpos)
    assert p.motion.frame_time == ref.frame_time


@settings(_FAST, max_examples=60)
@given(st.sampled_from(["frames", "frame time"]), ODD_DIGITS, st.data())
def test_codec_header_numbers_in_unicode_digits(field: str, odd: str, data: st.DataObject) -> None:
    number = "12" if field == "frames" else "0.0333333"
    at = data.draw(st.integers(0, len(number)))
    replace = data.draw(st.booleans()) and at < len(number)
    text = _respelled(field, number[:at] + odd + number[at + replace :])
    with pytest.raises(BVHError):
        parse_bvh(text)
    _codec_agrees(text)


@pytest.mark.parametrize(
    "field, spelled, ok",
    [
        ("frame time", "0.033_3333", False),  # float() reads it; was accepted once cached
        ("frame time", "0.0333333", True),
        ("frame time", "0.0333333" + "0" * 5000, True),
        ("frame time", "0." + "0" * 5000 + "1", False),  # zero as a float: not positive
        ("frames", "9" * 5000, False),  # past int()'s 4300-digit limit: was a ValueError (a 500)
        ("frames", "0" * 5000 + "12", True),
        ("frames", "１２", False),  # fullwidth: int() reads 12
    ],
)
def test_codec_header_numbers(field: str, spelled: str, ok: bool) -> None:
    text = _respelled(field, spelled)
    if ok:
        parse_bvh(text)
    else:
        with pytest.raises(BVHError) as info:
            parse_bvh(text)
        assert len(str(info.value)) < 200  # the number is not echoed in full
    _codec_agrees(text)
