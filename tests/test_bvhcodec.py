"""The service's BVH codec on any channel layout: every rotation order, partial and mixed layouts,
positions anywhere in a joint's list. Reading equals motion.bvh.read_bvh bit for bit (header
new or cached), writing equals write_bvh's frames, and the service's BVH output reads back."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
from dmin.motion.bvh import BVHLimits, parse_bvh, write_bvh
from dmin.service.bvhcodec import BVHCodec
from dmin.service.pipeline import Pipeline
from dmin.service.schemas import BVHClip, InterpolateRequest
from hypothesis import given, settings
from hypothesis import strategies as st

ORDERS = ["".join(p) for p in itertools.permutations("XYZ")]
POS = ("Xposition", "Yposition", "Zposition")


@st.composite
def layouts(draw: st.DrawFn) -> list[tuple[str, ...]]:
    """Per joint, a channel list: rotations in any order (1-3 axes, or none), sometimes with
    position channels before, after or between them."""
    out = []
    for j in range(draw(st.integers(2, 7))):
        rot = draw(st.sampled_from([*ORDERS, "ZX", "Y", "XZ", ""])) if j else draw(st.sampled_from(ORDERS))
        chans = [f"{a}rotation" for a in rot]
        if j == 0 or draw(st.integers(0, 3)) == 0:
            pos = list(draw(st.permutations(POS)))[: 3 if j == 0 else draw(st.integers(1, 3))]
            at = draw(st.integers(0, len(chans)))
            chans = chans[:at] + pos + chans[at:]
        out.append(tuple(chans))
    if not any(out[1:]) and len(out) > 1:
        out[1] = ("Zrotation", "Xrotation", "Yrotation")
    return out


def bvh_text(channels: list[tuple[str, ...]], frames: np.ndarray) -> str:
    """A chain with these channel lists, frames (F, C) written with %.6f and single spaces."""
    lines = ["HIERARCHY"]
    for j, chans in enumerate(channels):
        lines += [f"{'ROOT' if j == 0 else 'JOINT'} j{j}", "{", f"OFFSET {j} {1 + j} 0.5"]
        if chans:
            lines.append(f"CHANNELS {len(chans)} {' '.join(chans)}")
    lines += ["End Site", "{", "OFFSET 0 1 0", "}"] + ["}"] * len(channels)
    rows = [" ".join(f"{v:.6f}" for v in row) for row in frames]
    return "\n".join([*lines, "MOTION", f"Frames: {len(frames)}", "Frame Time: 0.0333333", *rows]) + "\n"


def frames_for(channels: list[tuple[str, ...]], n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    cols = [c for chans in channels for c in chans]
    # Angles within +-80 degrees: no gimbal lock, so a partial layout decomposes back to itself.
    return np.stack([rng.uniform(-50, 50, n) if c in POS else rng.uniform(-80, 80, n) for c in cols], axis=1)


@settings(max_examples=40, deadline=None, derandomize=True, database=None)
@given(layouts(), st.integers(1, 30), st.integers(0, 2**16))
def test_codec_reads_and_writes_any_layout(channels: list[tuple[str, ...]], n: int, seed: int) -> None:
    text = bvh_text(channels, frames_for(channels, n, seed))
    ref = parse_bvh(text)
    codec = BVHCodec()
    for p in (codec.read(text, BVHLimits()), codec.read(text, BVHLimits())):  # new header, then cached
        assert p.motion.channels == ref.channels
        np.testing.assert_array_equal(p.motion.lrot, ref.lrot)
        np.testing.assert_array_equal(p.motion.lpos, ref.lpos)
    k = min(n, 3)
    last = codec.read(text, BVHLimits(), ("last", k))
    np.testing.assert_array_equal(last.motion.lpos, ref.lpos[-k:])
    m = p.motion
    mine = codec.write(p.skeleton, m.frame_time, codec.frame_lines(p.skeleton, m.lrot, m.lpos))
    assert mine.split("MOTION", 1)[1] == write_bvh(m).split("MOTION", 1)[1]
    back = parse_bvh(mine)
    np.testing.assert_allclose(back.lpos, ref.lpos, atol=1e-5)
    np.testing.assert_allclose(np.abs(np.sum(back.lrot * ref.lrot, axis=-1)), 1.0, atol=1e-9)


@pytest.mark.parametrize("order", ORDERS)
def test_slerp_bvh_output_in_every_rotation_order(order: str) -> None:
    """The service's own answer in the client's layout: every joint in ``order`` (the root with
    its positions after the rotations), slerp with the clips echoed: the echoed frames are the
    client's, and the transition reads back as the JSON rotations say."""
    rot = tuple(f"{a}rotation" for a in order)
    channels = [rot + POS, rot, ("Yrotation",), rot + ("Xposition",), rot]
    before, after = (bvh_text(channels, frames_for(channels, 12, s)) for s in (1, 2))
    req = InterpolateRequest(
        before=BVHClip(bvh=before), after=BVHClip(bvh=after), frames=7, method="slerp", output="bvh", include_context=True
    )
    resp = Pipeline(None).interpolate(req)
    out = parse_bvh(resp.bvh)
    a, b = parse_bvh(before), parse_bvh(after)
    assert out.channels == a.channels and out.num_frames == 12 + 7 + 12
    np.testing.assert_array_equal(out.lpos[:12], a.lpos)
    np.testing.assert_array_equal(out.lrot[-12:], b.lrot)
    got = np.asarray(resp.transition.rotations)
    got = got / np.linalg.norm(got, axis=-1, keepdims=True)
    np.testing.assert_allclose(np.abs(np.sum(out.lrot[12:19] * got, axis=-1)), 1.0, atol=1e-9)


def test_a_longer_keep_where_the_clip_holds_it() -> None:
    """("last", k, fps, s): the span of s frames at fps where the clip has all of it, else k's."""
    from dmin.service.bvhcodec import keep_frames

    assert keep_frames(("last", 10, 30.0), 1 / 60) == 19  # 9 frames at 30 fps span 18 at 60
    assert keep_frames(("last", 10, 30.0, 112), 1 / 60, total=300) == 223
    assert keep_frames(("last", 10, 30.0, 112), 1 / 60, total=222) == 19
    assert keep_frames(("first", 10, 30.0, 112), 1 / 24, total=112) == 112  # a slower clip: frames as they are
    text = (Path(__file__).resolve().parents[1] / "service" / "examples" / "walk.bvh").read_text()  # 41 frames
    codec = BVHCodec()
    full = codec.read(text, BVHLimits())
    for keep, want in ((("last", 10, 30.0, 30), 30), (("last", 10, 30.0, 42), 10), (("first", 5, 30.0, 41), 41)):
        got = codec.read(text, BVHLimits(), keep).motion  # type: ignore[arg-type]
        assert got.num_frames == want
        lo = 0 if keep[0] == "first" else full.motion.num_frames - want
        np.testing.assert_array_equal(got.lrot, full.motion.lrot[lo : lo + want])
