"""``dmin render``: the data behind the three panels, and the GIF itself (frames, colours, size)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from dmin.evaluation.render import render_data
from dmin.motion.bvh import read_bvh
from dmin.motion.kinematics import fk

from dmin.cli import main

ROOT = Path(__file__).resolve().parent.parent
CLIP = ROOT / "tests" / "fixtures" / "bandai" / "dataset-2_walk_normal_010.bvh"


def test_render_data(onnx_pair: tuple[Path, Path]) -> None:
    d = render_data(CLIP, start=100, gap=12, model=onnx_pair[0], context=6)
    m = read_bvh(CLIP)
    assert d.first_frame == 94 and d.gap == (6, 18) and d.ik_applied
    truth = fk(m.lrot[94:118], m.lpos[94:118], m.parents)[1]
    np.testing.assert_allclose(d.positions["truth"], truth)
    for method in ("interp", "dmin"):
        p = d.positions[method]
        assert p.shape == truth.shape
        # The context frames are the clip's own; the gap is generated.
        np.testing.assert_allclose(p[:6], truth[:6], atol=1e-9)
        np.testing.assert_allclose(p[18:], truth[18:], atol=1e-9)
        assert np.abs(p[6:18] - truth[6:18]).max() > 1e-3
    assert np.abs(d.positions["interp"][6:18] - d.positions["dmin"][6:18]).max() > 1e-3


def _counts(frame) -> tuple[int, int, int]:
    a = np.asarray(frame.convert("RGB")).astype(int)
    r, g, b = a[..., 0], a[..., 1], a[..., 2]
    orange = int(((r > 200) & (g > 90) & (g < 160) & (b < 80)).sum())
    green = int(((g > 130) & (r < 80) & (b > 70) & (b < 140)).sum())
    blue = int(((b > 200) & (r < 90) & (g > 100) & (g < 160)).sum())
    return orange, green, blue


def test_render_gif(onnx_pair: tuple[Path, Path], tmp_path: Path) -> None:
    from PIL import Image

    out = tmp_path / "preview.gif"
    rc = main(["render", str(CLIP), "-o", str(out), "--start", "100", "--gap", "10", "--context", "4",
               "--model", str(onnx_pair[0]), "--size", "6", "2.4"])
    assert rc == 0
    assert out.stat().st_size < 2_000_000
    im = Image.open(out)
    assert im.format == "GIF" and im.n_frames == 4 + 10 + 4 and im.size == (600, 240)
    im.seek(1)
    before = _counts(im)
    im.seek(4 + 5)
    inside = _counts(im)
    # Transition frames: orange (DMIN), green (Interp), blue (truth, and its ghost); context
    # frames: only the short coloured stretch of each panel's ground path.
    assert min(inside) > 150
    assert all(i > 3 * b for i, b in zip(inside, before, strict=True)), (inside, before)


def test_render_refuses_a_gap_past_the_end(onnx_pair: tuple[Path, Path], tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["render", str(CLIP), "-o", str(tmp_path / "x.gif"), "--start", "230", "--gap", "10",
               "--model", str(onnx_pair[0])])
    assert rc == 2 and "leaves no frame" in capsys.readouterr().err
    assert not (tmp_path / "x.gif").exists()
