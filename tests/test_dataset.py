"""The dataset cache: format, splits, skipped files and the ``dmin data prepare`` command."""

from __future__ import annotations

import argparse
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
from dmin.motion import quat
from dmin.motion.bvh import read_bvh_file
from dmin.motion.dataset import TEST, TRAIN, VALIDATION, load_cache, prepare, register, split_of, take_id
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
    assert counts == {"clips": 4, "frames": 414, "skipped": 2, "train": 3, "validation": 0, "test": 1}
    assert "other_skeleton_003" in caplog.text and "zz_broken_007" in caplog.text

    # Exactly the arrays of docs/design.md, with their dtypes.
    with np.load(out, allow_pickle=False) as z:
        assert set(z.files) == {"names", "parents", "offsets", "channels", "frame_time", "lrot", "lpos",
                                "clip_start", "clip_len", "clip_name", "take_id", "split", "skipped"}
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
        m = read_bvh_file(p)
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
