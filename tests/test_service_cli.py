"""``dmin serve | interpolate | predict-length``: offline, the same path as the routes."""

from __future__ import annotations

import json
import re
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
    # clips long enough for the self-check: the summary says what it found, unless it is off
    walk, run = (ROOT / "tests" / "fixtures" / "bandai" / f for f in ("dataset-2_walk_normal_010.bvh", "dataset-2_run_active_048.bvh"))
    assert main(["interpolate", str(walk), str(run), "-o", str(out), "--frames", "30"]) == 0
    assert re.search(r"self-check: (dmin|slerp) \(dmin [0-9.e+-]+, slerp [0-9.e+-]+\)", capsys.readouterr().out)
    assert main(["interpolate", str(walk), str(run), "-o", str(out), "--frames", "30", "--no-self-check"]) == 0
    assert "self-check" not in capsys.readouterr().out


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


def _frame_line(path: Path, frame: int) -> str:
    return path.read_text().split("MOTION", 1)[1].strip().split("\n")[2 + frame]


def _rot_err_deg(a: np.ndarray, b: np.ndarray) -> float:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return float(np.degrees(2.0 * np.arccos(np.clip(np.abs(np.sum(a * b, axis=-1)), 0.0, 1.0))).max())


@pytest.mark.parametrize("method", ["dmin", "slerp"])
def test_interpolate_through_keys(models: None, tmp_path: Path, method: str) -> None:
    """--key FRAME:BVH[:CLIP_FRAME]: the written transition holds the clip frame's pose at FRAME
    (first frame by default, negative from the end)."""
    walk, wave = read_bvh(WALK), read_bvh(WAVE)
    out = tmp_path / "k.bvh"
    argv = ["interpolate", str(WALK), str(WAVE), "-o", str(out), "--frames", "30", "--method", method,
            "--key", f"10:{WALK}:20", "--key", f"25:{WAVE}", "--key", f"5:{WALK}:-1"]  # fmt: skip
    assert main(argv) == 0
    m = read_bvh(out)
    assert m.num_frames == 30
    for frame, clip, k in ((10, walk, 20), (25, wave, 0), (5, walk, walk.num_frames - 1)):
        assert _rot_err_deg(m.lrot[frame - 1], clip.lrot[k]) < 1e-3
        np.testing.assert_allclose(m.lpos[frame - 1, 0], clip.lpos[k, 0], atol=1e-3)
    assert _rot_err_deg(m.lrot[8], walk.lrot[20]) > 1e-3  # the key is a frame, not a hold


def test_key_request_is_the_files_frame_line(tmp_path: Path) -> None:
    """A key clip in BEFORE's channel layout goes as its own frame line; one with another
    channel order (same joints) as rotations, which the service checks alike."""
    from dmin.motion.bvh import write_bvh
    from dmin.service.cli import _keys, _parse_key

    assert _parse_key(f"7:{WALK}") == (7, WALK, 0)
    assert _parse_key(f"7:{WALK}:-2") == (7, WALK, -2)
    text = WALK.read_text()
    (key,) = _keys([f"3:{WALK}:12"], text) or []
    assert key == {"frame": 3, "bvh": _frame_line(WALK, 12)}
    walk = read_bvh(WALK)
    swapped = tmp_path / "xyz.bvh"  # the same skeleton with Xrotation Yrotation Zrotation
    m = walk.slice(0, walk.num_frames)
    m.channels = [tuple(c for c in ch if c.endswith("position")) + ("Xrotation", "Yrotation", "Zrotation") for ch in m.channels]
    swapped.write_text(write_bvh(m))
    (key,) = _keys([f"3:{swapped}:12"], text) or []
    assert "bvh" not in key and key["frame"] == 3
    np.testing.assert_allclose(key["root_position"], walk.lpos[12, 0], atol=1e-9)
    assert _rot_err_deg(np.asarray(key["rotations"]), walk.lrot[12]) < 1e-4


def test_interpolate_along_a_root_path(models: None, tmp_path: Path) -> None:
    """--root-path: a list of points, or {"points", "weight"}; the root passes through them."""
    from dmin.motion.kinematics import fk

    base = tmp_path / "base.bvh"
    assert main(["interpolate", str(WALK), str(WAVE), "-o", str(base), "--frames", "20", "--method", "slerp"]) == 0
    b = read_bvh(base)
    hips = b.names.index("Hips")  # the trajectory joint of a Bandai clip (its root stays put)
    traj = fk(b.lrot, b.lpos, b.parents)[1][:, hips]
    points = [{"frame": f, "position": (traj[f - 1] + [30.0, 0.0, 0.0]).tolist()} for f in (8, 9, 10)]
    for form in (points, {"points": points, "weight": 1.0}):
        path = tmp_path / "path.json"
        path.write_text(json.dumps(form))
        out = tmp_path / "p.bvh"
        argv = ["interpolate", str(WALK), str(WAVE), "-o", str(out), "--frames", "20", "--method", "slerp",
                "--root-path", str(path)]  # fmt: skip
        assert main(argv) == 0
        m = read_bvh(out)
        got = fk(m.lrot, m.lpos, m.parents)[1][:, hips]
        for p in points:
            np.testing.assert_allclose(got[p["frame"] - 1], p["position"], atol=1e-3)


def test_bad_keys_and_paths_exit_2(models: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "o.bvh")
    base = ["interpolate", str(WALK), str(WAVE), "-o", out]
    assert main([*base, "--key", f"3:{WALK}"]) == 2  # no --frames
    assert "need frames" in capsys.readouterr().err
    assert main([*base, "--frames", "10", "--key", f"11:{WALK}"]) == 2
    assert "keys[0]: frame 11 is outside" in capsys.readouterr().err
    assert main([*base, "--frames", "10", "--key", f"0:{WALK}"]) == 2
    assert "keys[0].frame:" in capsys.readouterr().err
    path = tmp_path / "path.json"
    path.write_text(json.dumps([{"frame": 4, "position": [0, 0]}]))
    assert main([*base, "--frames", "10", "--root-path", str(path)]) == 2
    assert "root_path.points[0].position: expected 3 finite numbers" in capsys.readouterr().err
    path.write_text(json.dumps({"points": [{"frame": 4, "position": [0, 0, 0]}], "weight": 2}))
    assert main([*base, "--frames", "10", "--root-path", str(path)]) == 2
    assert "root_path.weight:" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="FRAME:BVH_FILE"):
        main([*base, "--frames", "10", "--key", str(WALK)])
    with pytest.raises(SystemExit, match="has 41 frames"):
        main([*base, "--frames", "10", "--key", f"3:{WALK}:41"])
    cmu = ROOT / "tests" / "fixtures" / "cmu" / "salsa_01_cut.bvh"
    with pytest.raises(SystemExit, match="not in BEFORE's skeleton"):
        main([*base, "--frames", "10", "--key", f"3:{cmu}"])
