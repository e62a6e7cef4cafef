"""``dmin serve | interpolate | predict-length``: offline, the same path as the routes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from dmin.motion.bvh import read_bvh

from dmin.cli import main

ROOT = Path(__file__).resolve().parent.parent
WALK = ROOT / "service" / "examples" / "walk.bvh"
WAVE = ROOT / "service" / "examples" / "wave.bvh"


@pytest.fixture
def models(onnx_pair: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DMIN_GENERATOR_PATH", str(onnx_pair[0]))
    monkeypatch.setenv("DMIN_AIN_PATH", str(onnx_pair[1]))


def test_interpolate(models: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "t.bvh"
    assert main(["interpolate", str(WALK), str(WAVE), "-o", str(out), "--frames", "24"]) == 0
    m = read_bvh(out)
    assert m.num_frames == 24 and m.names == read_bvh(WALK).names
    assert "24 transition frames (request, dmin, IK)" in capsys.readouterr().out
    joined = tmp_path / "j.bvh"
    assert main(["interpolate", str(WALK), str(WAVE), "-o", str(joined), "--include-context", "--no-ik"]) == 0
    j, a = read_bvh(joined), read_bvh(WALK)
    assert j.num_frames > 82
    np.testing.assert_allclose(j.lpos[: a.num_frames], a.lpos, atol=1e-4)


def test_slerp_needs_no_model(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DMIN_GENERATOR_PATH", str(tmp_path / "missing.onnx"))
    out = tmp_path / "s.bvh"
    assert (
        main(["interpolate", str(WALK), str(WAVE), "-o", str(out), "--frames", "5", "--method", "slerp"]) == 0
    )
    assert read_bvh(out).num_frames == 5
    with pytest.raises(SystemExit, match="model file not found"):
        main(["interpolate", str(WALK), str(WAVE), "-o", str(out)])


def test_predict_length(models: None, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["predict-length", str(WALK), str(WAVE)]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["frames"] in d["classes"]


def test_client_mistakes_exit_2(models: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.bvh"
    bad.write_text("HIERARCHY\nROOT x\n")
    assert main(["interpolate", str(bad), str(WAVE), "-o", str(tmp_path / "o.bvh")]) == 2
    assert "before:" in capsys.readouterr().err
    assert main(["interpolate", str(WALK), str(WAVE), "-o", str(tmp_path / "o.bvh"), "--frames", "500"]) == 2
    assert "maximum gap" in capsys.readouterr().err


def test_serve_help_and_no_torch() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "dmin.cli", "serve", "--help"], capture_output=True, text=True, cwd=ROOT
    )
    assert r.returncode == 0 and "--host" in r.stdout and "--port" in r.stdout
    # The service's import graph never reaches torch (training/export are imported lazily).
    code = (
        "import sys, service.app, service.cli, service.pipeline; "
        "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'training', 'export')]; "
        "sys.exit(1 if bad else 0)"
    )
    assert subprocess.run([sys.executable, "-c", code], cwd=ROOT).returncode == 0
