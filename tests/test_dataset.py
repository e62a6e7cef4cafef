"""The dataset cache: format, splits, skipped files and the ``dmin data prepare`` command."""

from __future__ import annotations

import argparse
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
from dmin.motion import quat
from dmin.motion.bvh import read_bvh
from dmin.motion.dataset import (
    HELDOUT,
    TEST,
    TRAIN,
    VALIDATION,
    Source,
    clip_key,
    content_of,
    load_cache,
    prepare,
    register,
    split_of,
    take_id,
)
from dmin.motion.kinematics import fk

FIXTURES = Path(__file__).parent / "fixtures" / "bandai"
BANDAI = sorted(FIXTURES.glob("*.bvh"))

OTHER_SKELETON = """HIERARCHY
ROOT root
{
\tOFFSET 0 0 0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\tJOINT a
\t{
\t\tOFFSET 0 1 0
\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t}
}
MOTION
Frames: 1
Frame Time: 0.0333333
0 0 0 0 0 0 0 0 0
"""


@pytest.fixture
def src(tmp_path: Path) -> Path:
    d = tmp_path / "src"
    d.mkdir()
    for p in BANDAI:
        shutil.copy(p, d / p.name)
    (d / "other_skeleton_003.bvh").write_text(OTHER_SKELETON)
    (d / "zz_broken_007.bvh").write_text("HIERARCHY\nROOT x\n{\n")
    (d / "notes.txt").write_text("not a bvh")
    return d


def test_take_ids_and_splits():
    assert take_id("dataset-2_walk_normal_010") == 10
    assert take_id("dataset-2_wave-left-hand_active_011") == 11
    assert take_id("no_number_here") is None
    assert split_of(10) == TEST and split_of(20) == TEST
    assert split_of(5) == VALIDATION and split_of(15) == VALIDATION
    assert all(split_of(i) == TRAIN for i in (1, 2, 3, 4, 6, 7, 8, 9, 11, 38, 48))


@pytest.mark.parametrize("workers", [1, 2])
def test_prepare_and_load(src, tmp_path, caplog, workers):
    out = tmp_path / "cache.npz"
    with caplog.at_level(logging.WARNING, logger="dmin.motion.dataset"):
        counts = prepare(src, out, workers=workers, progress=False)
    per = {"clips": 4, "frames": 414, "train": 3, "validation": 0, "test": 1, "held_out": 0}
    assert counts == {**per, "skipped": 2, "held_out": 0, "per_source": {"src": {**per, "retargeted": 0}}}
    assert "other_skeleton_003" in caplog.text and "zz_broken_007" in caplog.text

    # Exactly the arrays of docs/design.md, with their dtypes.
    with np.load(out, allow_pickle=False) as z:
        assert set(z.files) == {"names", "parents", "offsets", "channels", "frame_time", "lrot", "lpos",
                                "clip_start", "clip_len", "clip_name", "take_id", "split", "skipped",
                                "source", "group", "present", "retargeted", "heldout"}
        assert z["present"].dtype == np.bool_ and z["present"].shape == (4, 22) and z["present"].all()
        assert z["lrot"].dtype == np.float32 and z["lpos"].dtype == np.float32
        assert z["offsets"].dtype == np.float32 and z["frame_time"].shape == ()
        assert z["clip_start"].dtype == np.int64 and z["clip_len"].dtype == np.int64
        assert z["take_id"].dtype == np.int64 and z["split"].dtype == np.int8
        assert z["names"].dtype.kind == "U" and z["channels"].dtype.kind == "U"

    c = load_cache(out)
    assert c.clip_name == [p.stem for p in BANDAI]
    assert c.skipped == ["other_skeleton_003", "zz_broken_007"]
    assert c.names[:2] == ["joint_Root", "Hips"] and len(c.names) == 22
    assert c.channels[1] == "Xposition Yposition Zposition Zrotation Xrotation Yrotation"
    assert c.frame_time == pytest.approx(1 / 30, rel=1e-5)
    assert c.lrot.shape == (414, 22, 4) and c.lpos.shape == (414, 22, 3)
    assert c.clip_start.tolist() == np.concatenate([[0], np.cumsum(c.clip_len)[:-1]]).tolist()
    i = c.clip_name.index("dataset-2_walk_normal_010")
    assert c.split[i] == TEST and c.take_id[i] == 10
    assert c.clips_in(TEST).tolist() == [i]

    for k, p in enumerate(BANDAI):
        m = read_bvh(p)
        lrot, lpos = c.clip(k)
        assert len(lrot) == m.num_frames
        np.testing.assert_allclose(lrot, m.lrot, atol=1e-6)
        np.testing.assert_allclose(lpos, m.lpos, atol=1e-3)
        assert (quat.dot(lrot[1:], lrot[:-1]) >= 0).all()
        g = fk(c.motion(k).lrot, c.motion(k).lpos, c.parents)[1]
        np.testing.assert_allclose(g, fk(m.lrot, m.lpos, m.parents)[1], atol=1e-2)


def test_prepare_empty_folder(tmp_path):
    with pytest.raises(FileNotFoundError):
        prepare(tmp_path, tmp_path / "x.npz", progress=False)


def test_cli(src, tmp_path):
    parser = argparse.ArgumentParser(prog="dmin")
    register(parser.add_subparsers(dest="command", required=True))
    out = tmp_path / "sub" / "bandai.npz"
    args = parser.parse_args(["data", "prepare", "--src", str(src), "--out", str(out), "--workers", "1", "--no-progress"])
    assert args.func(args) == 0
    assert out.is_file() and load_cache(out).num_clips == 4


# sha256 (first 16 hex digits) of each array of the fixture folder's cache as written before the
# multi-source cache: a Bandai-only prepare must keep writing exactly these bytes.
GOLDEN = {
    "channels": "863fe9ff09b2a556", "clip_len": "658964be6322f321", "clip_name": "bd7c70a881a81fbf",
    "clip_start": "cec09ef17be5118a", "frame_time": "33da921391caed3b", "lpos": "777454180e881a62",
    "lrot": "e461f24b78b3e166", "names": "3d80c9d80a7f6ceb", "offsets": "f7acfb6606b0ab23",
    "parents": "9b80c5e03f7370fb", "skipped": "e3b0c44298fc1c14", "split": "313588ae36b23498",
    "take_id": "e42482419d2cf8f5",
}  # fmt: skip


def test_bandai_only_cache_is_bit_identical(tmp_path):
    import hashlib

    out = tmp_path / "c.npz"
    prepare(FIXTURES, out, workers=1, progress=False)
    with np.load(out) as z:
        for k, h in GOLDEN.items():
            assert hashlib.sha256(np.ascontiguousarray(z[k]).tobytes()).hexdigest()[:16] == h, k
        assert z["source"].tolist() == ["bandai"] * 4 and not z["retargeted"].any() and z["present"].all()
        assert z["heldout"].tolist() == [""] * 4


def test_clip_keys_keep_performers_and_dances_in_one_split():
    # ReActIdle: one performer, both files, one split.
    a, g = clip_key("010_acted"), clip_key("010_genuine")
    assert a is not None and g is not None and a.group == g.group == "performer-010" and a.split == g.split == TEST
    assert clip_key("003_acted").split == VALIDATION and clip_key("004_acted").split == TRAIN
    # CMU salsa: partners 01-15 and 16-30 dance the same dances.
    for n in range(1, 16):
        x, y = clip_key(f"salsa_{n:02d}"), clip_key(f"salsa_{n + 15:02d}")
        assert x.group == y.group == f"salsa-{n:02d}" and x.split == y.split
    assert clip_key("salsa_20").split == TEST and clip_key("salsa_18").split == VALIDATION
    assert clip_key("martial_10").group == "martial-10" and clip_key("martial_10").split == TEST
    # Bandai: by take id as before.
    k = clip_key("dataset-2_walk_normal_010")
    assert k.take == 10 and k.split == TEST and k.group == "take-010"
    assert clip_key("no_number_here") is None
    assert content_of("dataset-2_raise-up-both-hands_active_001") == "raise-up-both-hands"
    assert content_of("salsa_01") is None


def test_source_names():
    assert Source.parse("idle=/x/y") == Source("idle", Path("/x/y"))
    assert Source.parse("data/reactidle-idle/data").name == "reactidle-idle"
    assert Source.parse("/some/Bandai").name == "bandai"


def _foreign_bvh(frames: int = 40) -> str:
    """A three-joint clip at 24 fps: only its name and rig matter to the fake mapping."""
    rows = "\n".join("0 0 0 0 0 0 0 0 0" for _ in range(frames))
    return OTHER_SKELETON.replace("Frames: 1", f"Frames: {frames}").replace("0.0333333", "0.0416667").replace(
        "0 0 0 0 0 0 0 0 0\n", rows + "\n"
    )


@pytest.fixture
def fake_rig(monkeypatch):
    """A stand-in motion.rig: every foreign clip becomes 50 frames of a Bandai fixture clip
    without toes; a clip of 7 frames is "not a humanoid"."""
    import sys
    import types

    walk = read_bvh(FIXTURES / "dataset-2_walk_normal_010.bvh")
    calls = []

    class RigError(ValueError):
        pass

    def retarget_clip(m, layout, fps=30.0):
        calls.append((m.num_frames, fps, layout.names[layout.root]))
        if m.num_frames == 7:
            raise RigError("not a humanoid")
        present = np.ones(len(layout.names), dtype=bool)
        present[[layout.names.index("Toes_L"), layout.names.index("Toes_R")]] = False
        return walk.lrot[:50], walk.lpos[:50], present

    mod = types.ModuleType("dmin.motion.rig")
    mod.RigError, mod.retarget_clip = RigError, retarget_clip
    monkeypatch.setitem(sys.modules, "dmin.motion.rig", mod)
    return calls


def _sources(tmp_path: Path) -> list[str]:
    bandai = tmp_path / "bandai"
    shutil.copytree(FIXTURES, bandai)
    idle, cmu = tmp_path / "idle", tmp_path / "cmu"
    idle.mkdir()
    cmu.mkdir()
    for stem in ("001_acted", "001_genuine", "003_acted", "010_acted", "010_genuine"):
        (idle / f"{stem}.bvh").write_text(_foreign_bvh())
    for stem in ("salsa_01", "salsa_16", "salsa_05", "salsa_20", "salsa_03", "martial_04"):
        (cmu / f"{stem}.bvh").write_text(_foreign_bvh())
    (cmu / "indian_04.bvh").write_text(_foreign_bvh(7))
    return [f"bandai={bandai}", f"idle={idle}", f"cmu={cmu}"]


def test_prepare_several_sources(tmp_path, fake_rig):
    out = tmp_path / "multi.npz"
    counts = prepare(_sources(tmp_path), out, workers=1, progress=False)
    assert counts["per_source"]["bandai"]["retargeted"] == 0
    assert counts["per_source"]["idle"] == {"clips": 5, "frames": 250, "train": 2, "validation": 1, "test": 2, "held_out": 0, "retargeted": 5}
    assert counts["per_source"]["cmu"]["clips"] == 6 and counts["skipped"] == 1
    assert len(fake_rig) == 12 and {c[0] for c in fake_rig} == {7, 40}
    assert all(c[1] == pytest.approx(30.0, rel=1e-5) and c[2] == "Hips" for c in fake_rig)
    c = load_cache(out)
    assert c.sources == ["bandai", "idle", "cmu"] and "indian_04" in c.skipped
    # The Bandai clips went in unchanged, with every joint.
    for k, p in enumerate(BANDAI):
        np.testing.assert_array_equal(c.clip(k)[0], read_bvh(p).lrot.astype(np.float32))
    toes = [c.names.index("Toes_L"), c.names.index("Toes_R")]
    for i in range(c.num_clips):
        assert c.present[i, toes].any() == (c.source[i] == "bandai")
        assert c.retargeted[i] == (c.source[i] != "bandai")
    # Leak-free: no group in two splits, and a performer's or a dance's clips side by side.
    by_group: dict[str, set[int]] = {}
    for g, s in zip(c.group, c.split, strict=True):
        by_group.setdefault(g, set()).add(int(s))
    assert all(len(v) == 1 for v in by_group.values())
    grp = dict(zip(c.clip_name, c.group, strict=True))
    assert grp["001_acted"] == grp["001_genuine"] == "idle:performer-001"
    assert grp["salsa_01"] == grp["salsa_16"] and grp["salsa_05"] == grp["salsa_20"]
    split = dict(zip(c.clip_name, c.split.tolist(), strict=True))
    assert split["salsa_05"] == split["salsa_20"] == TEST and split["salsa_03"] == VALIDATION


def test_hold_out_contents_and_sources(tmp_path, fake_rig):
    out = tmp_path / "held.npz"
    counts = prepare(
        _sources(tmp_path), out, workers=1, progress=False,
        hold_out_contents=["wave-left-hand", "run"], hold_out_sources=["cmu"],
    )  # fmt: skip
    c = load_cache(out)
    assert counts["held_out"] == 2 + 6
    assert c.heldout_groups == ["content:run", "content:wave-left-hand", "source:cmu"]
    for name, s, h, src in zip(c.clip_name, c.split, c.heldout, c.source, strict=True):
        held = src == "cmu" or content_of(name) in ("wave-left-hand", "run")
        assert (s == HELDOUT) == held and (h != "") == held
    assert c.heldout_mask("source:cmu").sum() == 6
    assert (c.split[c.source_mask("idle")] != HELDOUT).all()
    with pytest.raises(ValueError, match="no clip's content"):
        prepare(_sources(tmp_path / "b"), out, workers=1, progress=False, hold_out_contents=["dance"])
    with pytest.raises(ValueError, match="names no source"):
        prepare(_sources(tmp_path / "c"), out, workers=1, progress=False, hold_out_sources=["mocap"])


def test_cli_several_sources_and_hold_out(tmp_path, fake_rig):
    parser = argparse.ArgumentParser(prog="dmin")
    register(parser.add_subparsers(dest="command", required=True))
    out = tmp_path / "m.npz"
    argv = ["data", "prepare", "--out", str(out), "--workers", "1", "--no-progress",
            "--hold-out-content", "wave-left-hand", "--hold-out-source", "idle"]  # fmt: skip
    for s in _sources(tmp_path):
        argv += ["--src", s]
    args = parser.parse_args(argv)
    assert args.func(args) == 0
    c = load_cache(out)
    assert c.sources == ["bandai", "idle", "cmu"]
    assert c.heldout_groups == ["content:wave-left-hand", "source:idle"]


def test_old_cache_loads_with_defaults(tmp_path):
    out = tmp_path / "c.npz"
    prepare(FIXTURES, out, workers=1, progress=False)
    old = tmp_path / "old.npz"
    with np.load(out) as z:
        np.savez(old, **{k: z[k] for k in GOLDEN})
    c = load_cache(old)
    assert c.sources == ["default"] and c.present.shape == (4, 22) and c.present.all()
    assert c.heldout_groups == [] and not c.retargeted.any()
