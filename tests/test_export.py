"""export.onnx: onnxruntime vs torch parity at several batch sizes and gaps, a symbolic batch
axis, and the metadata the service reads."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")

from dmin.export.onnx import export_ain, export_generator  # noqa: E402
from dmin.motion.bvh import read_bvh  # noqa: E402
from dmin.motion.image import Layout, place  # noqa: E402
from dmin.training.model import AIN, AINConfig, Generator, GeneratorConfig  # noqa: E402

FIX = Path(__file__).parent / "fixtures" / "bandai"


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    m = read_bvh(FIX / "dataset-2_walk_normal_010.bvh")
    layout = Layout.from_skeleton(m.names, m.parents, m.offsets)
    torch.manual_seed(0)
    g = Generator(GeneratorConfig(width=layout.width, channels=16, max_channels=24, adain_channels=8))
    torch.nn.init.normal_(g.out.weight, std=1e-2)
    g.set_normalisation(torch.randn(layout.width) * 0.1, torch.rand(layout.width) + 0.5)
    a = AIN(AINConfig(width=layout.width, channels=8))
    a.eval()
    d = tmp_path_factory.mktemp("onnx")
    return layout, g.eval(), a, export_generator(g, layout, d / "g.onnx", "t1"), export_ain(a, layout, d / "a.onnx", "t1")


@pytest.fixture(scope="module", params=[(False, 0.0), (True, 0.0), (True, 0.15)], ids=["hint", "hint+prior", "hint+prior+sharp"])
def exported_hint(exported, tmp_path_factory, request):
    layout = exported[0]
    torch.manual_seed(1)
    cols = layout.position_columns
    a = AIN(AINConfig(width=layout.width, channels=8, hint=True, points=cols, prior=request.param[0], sharp_width=request.param[1])).eval()
    return a, export_ain(a, layout, tmp_path_factory.mktemp("onnx-hint") / "a.onnx", "t1")


def _batch(layout: Layout, gaps: list[int], seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    cs, ms = [], []
    for n in gaps:
        img = rng.normal(size=(20, layout.width)).astype(np.float32)
        c, m, _ = place(img[:10], img[10:], n, layout.canvas)
        cs.append(c)
        ms.append(m)
    return np.stack(cs), np.stack(ms)


@pytest.mark.parametrize("gaps", [[5], [1, 90], [15, 30, 45, 60, 7]])
def test_generator_parity(exported, gaps):
    layout, g, _, path, _ = exported
    x, m = _batch(layout, gaps)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (out,) = sess.run(None, {"motion": x, "mask": m})
    with torch.no_grad():
        ref = g(torch.from_numpy(x), torch.from_numpy(m)).numpy()
    assert out.shape == x.shape
    assert np.abs(out - ref).max() <= 1e-4


@pytest.mark.parametrize("batch", [1, 2, 7])
def test_ain_parity(exported, batch):
    layout, _, a, _, path = exported
    x = np.random.default_rng(batch).normal(size=(batch, 20, layout.width)).astype(np.float32)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (p,) = sess.run(None, {"context": x})
    with torch.no_grad():
        ref = torch.softmax(a(torch.from_numpy(x)), -1).numpy()
    assert np.abs(p - ref).max() <= 1e-4
    np.testing.assert_allclose(p.sum(-1), 1.0, atol=1e-5)


@pytest.mark.parametrize("batch", [1, 7])
def test_ain_with_the_hint_parity(exported, exported_hint, batch):
    """The distance/speed estimate is part of the graph: the service feeds the context only."""
    layout = exported[0]
    a, path = exported_hint
    rng = np.random.default_rng(batch)
    x = rng.normal(size=(batch, 20, layout.width)).astype(np.float32)
    lo, hi = layout.position_columns
    x[..., lo:hi] *= 30.0  # positions in centimetres
    x[0, :, lo:hi] = 0.0  # a still pair: no estimate
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (p,) = sess.run(None, {"context": x})
    with torch.no_grad():
        ref = torch.softmax(a(torch.from_numpy(x)), -1).numpy()
    assert np.isfinite(p).all()
    assert np.abs(p - ref).max() <= 1e-4


def test_symbolic_batch_and_metadata(exported):
    layout, _, _, gpath, apath = exported
    for path, names in ((gpath, ["motion", "mask", "motion_out"]), (apath, ["context", "probabilities"])):
        m = onnx.load(str(path))
        dims = {vi.name: vi.type.tensor_type.shape.dim[0] for vi in [*m.graph.input, *m.graph.output]}
        assert sorted(dims) == sorted(names)
        assert all(d.dim_param for d in dims.values()), "batch axis must stay symbolic"
    meta = ort.InferenceSession(str(gpath), providers=["CPUExecutionProvider"]).get_modelmeta().custom_metadata_map
    assert Layout.from_json(meta["dmin.layout"]) == layout
    assert meta["dmin.model_version"] == "t1" and "CC BY-NC 4.0" in meta["dmin.license"]
    assert "Bandai" in meta["dmin.training_data"]
    ameta = ort.InferenceSession(str(apath), providers=["CPUExecutionProvider"]).get_modelmeta().custom_metadata_map
    assert json.loads(ameta["dmin.classes"]) == [5, 25, 45, 65, 85]


def test_training_data_and_licence_follow_the_sources() -> None:
    from dmin.export.onnx import LICENSE, TRAINING_DATA, training_data

    assert training_data(None) == (TRAINING_DATA, LICENSE)
    both = {"sources": {"bandai": {"train_frames": 108000}, "reactidle": {"train_frames": 54000}}, "heldout": []}
    text, lic = training_data(both)
    assert "bandai: Bandai-Namco" in text and "1.00 h" in text and "reactidle: ReActIdle" in text and "MIT" in text
    assert lic == LICENSE  # the most restrictive: CC BY-NC while Bandai data is in it
    text, lic = training_data({"sources": {"reactidle": {"train_frames": 1}, "cmu": {"train_frames": 1}}, "heldout": ["source:cmu"]})
    assert lic.startswith("CMU terms") and "held out of training: source:cmu" in text
    assert training_data({"sources": {"reactidle": {"train_frames": 1}}})[1] == "MIT"
