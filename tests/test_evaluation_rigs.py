"""evaluation.rigs: windows on foreign rigs and the scores of the service's own pipeline."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from dmin.evaluation import rigs as er
from dmin.motion.bvh import read_bvh
from dmin.service.engine import Engine
from dmin.service.pipeline import Pipeline

FIX = Path(__file__).resolve().parent / "fixtures"



def test_windows_cut_context_gap_context() -> None:
    m = read_bvh(FIX / "cmu" / "salsa_01_cut.bvh")  # 150 frames at 60 fps
    ws = er.windows(m, "salsa", 0.5)
    assert len(ws) == 1  # 60 + 30 + 60 = 150 frames, one window
    w = ws[0]
    assert (w.before.num_frames, w.truth.num_frames, w.after.num_frames) == (60, 30, 60)
    np.testing.assert_array_equal(w.truth.lrot[0], m.lrot[60])
    np.testing.assert_array_equal(w.after.lrot[0], m.lrot[90])


def test_scores_on_fixture_rigs(engine: Engine, tmp_path: Path) -> None:
    """Both methods run through the rig path on a 60 fps and a 24 fps rig; the ground truth
    itself scores zero L2P, so the metric measures the transition and nothing else."""
    for f in ("cmu/salsa_01_cut.bvh", "reactidle/001_acted_cut.bvh"):
        shutil.copy(FIX / f, tmp_path / Path(f).name)
    pipeline = Pipeline(engine)
    res = er.evaluate_folder(pipeline, sorted(tmp_path.glob("*.bvh")), (0.5,))
    row = res["0.5"]
    assert row["dmin"]["windows"] == row["slerp"]["windows"] >= 2
    for method in ("dmin", "slerp"):
        assert 0.0 < row[method]["l2p"] < 1.0 and row[method]["skate"] >= 0.0
    m = read_bvh(tmp_path / "salsa_01_cut.bvh")
    w = er.windows(m, "salsa", 0.5)[0]
    body = list(range(m.num_joints))
    e, _, _ = er._scores(w, w.truth.lrot, w.truth.lpos, body, [16], np.array([1.0, 0, 0, 0]), 1.0, 80.0)
    assert e == pytest.approx(0.0, abs=1e-12)
    assert "| 0.5 |" in er.markdown(res)


def test_dmin_evaluate_rig_writes_the_table(onnx_pair: tuple[Path, Path], tmp_path: Path) -> None:
    import json

    from dmin.cli import main

    clips = tmp_path / "clips"
    clips.mkdir()
    shutil.copy(FIX / "cmu" / "salsa_01_cut.bvh", clips / "salsa_01.bvh")
    gen, ain = onnx_pair
    out = tmp_path / "out"
    rc = main(["evaluate", "--rig", str(clips), "--split", "all", "--model", str(gen), "--ain", str(ain),
               "--ik", "--gaps-seconds", "0.5", "--out", str(out)])  # fmt: skip
    assert rc == 0
    res = json.loads((out / "rig.json").read_text())
    assert res["clips"] == ["salsa_01"] and res["results"]["0.5"]["dmin"]["windows"] == 1
    # a path ending in .json is the file, as the docs' commands write it
    file = tmp_path / "named" / "idle.json"
    rc = main(["evaluate", "--rig", str(clips), "--split", "all", "--model", str(gen), "--ain", str(ain),
               "--ik", "--gaps-seconds", "0.5", "--out", str(file)])  # fmt: skip
    assert rc == 0 and file.is_file()
    assert json.loads(file.read_text())["results"] == res["results"]
