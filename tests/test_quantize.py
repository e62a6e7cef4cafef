"""scripts/quantize_generator.py on the small test generator: the int8 file (static QDQ, the
first and last convolutions kept fp32, the variant docs/model-card.md measures) keeps the
metadata the service needs, loads in the Engine, and its output stays close to fp32."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import onnx
import pytest
from dmin.motion.bvh import read_bvh
from dmin.motion.image import make_window
from dmin.service.engine import Engine

ROOT = Path(__file__).resolve().parent.parent
MODELS = ROOT / "tests" / "fixtures" / "models"
BANDAI = ROOT / "tests" / "fixtures" / "bandai"


def _script():
    spec = importlib.util.spec_from_file_location(
        "quantize_generator", ROOT / "scripts" / "quantize_generator.py"
    )
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _canvases(layout, n: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """Canvases of the Bandai fixture clips, gaps of 5..45 frames, as the service makes them."""
    c = layout.context
    clips = [m for m in (read_bvh(p) for p in sorted(BANDAI.glob("*.bvh"))) if len(m.lrot) >= 2 * c + 5]
    rng = np.random.default_rng(0)
    canv, mask = [], []
    for i in range(n):
        m = clips[i % len(clips)]
        g = int(rng.integers(5, min(45, len(m.lrot) - 2 * c - 1) + 1))
        s = int(rng.integers(c, len(m.lrot) - g - c + 1))
        w = make_window(
            m.lrot[s - c : s],
            m.lpos[s - c : s],
            m.lrot[s + g : s + g + c],
            m.lpos[s + g : s + g + c],
            g,
            layout,
        )
        canv.append(w.canvas)
        mask.append(w.mask)
    return np.stack(canv).astype(np.float32), np.stack(mask).astype(np.float32)


@pytest.fixture(scope="module")
def quantised(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray, np.ndarray]:
    pytest.importorskip("onnxruntime.quantization")
    if not (MODELS / "dmin-generator.onnx").is_file() or len(list(BANDAI.glob("*.bvh"))) < 2:
        pytest.skip("no test generator or Bandai fixtures")
    q = _script()
    src = MODELS / "dmin-generator.onnx"
    canvas, mask = _canvases(q.layout_of(q.session(src)))
    out = q.quantize(src, tmp_path_factory.mktemp("int8"), ["static-inner"], canvas[:32], mask[:32])
    return out["static-inner"], canvas[32:], mask[32:]


def test_int8_keeps_the_metadata(quantised) -> None:
    path, _, _ = quantised
    src = {p.key: p.value for p in onnx.load(str(MODELS / "dmin-generator.onnx")).metadata_props}
    got = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert {k: got[k] for k in src} == src
    assert got["dmin.quantization"].startswith("int8 static QDQ")
    ops = {n.op_type for n in onnx.load(str(path)).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear", "Conv"} <= ops


def test_engine_loads_int8_and_its_output_is_close_to_fp32(quantised) -> None:
    path, canvas, mask = quantised
    with (
        Engine(MODELS / "dmin-generator.onnx", MODELS / "dmin-ain.onnx") as fp32,
        Engine(path, MODELS / "dmin-ain.onnx") as int8,
    ):
        assert int8.layout == fp32.layout and int8.max_gap == fp32.max_gap
        ref = fp32.generate(canvas, mask)
        out = int8.generate(canvas, mask)
    assert out.shape == ref.shape and np.isfinite(out).all()
    gap = mask[..., 0] > 0.5
    err = np.abs(out - ref)[gap].mean()
    spread = np.abs(ref[gap] - ref[gap].mean(axis=0)).mean()
    assert err < 0.01 * spread, (err, spread)
