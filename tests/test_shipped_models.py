"""The shipped default models: they load with their metadata, and on a real test-split clip
(walk_normal_010, never trained on) the generator beats interpolation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

ort = pytest.importorskip("onnxruntime")

from dmin.motion.bvh import read_bvh  # noqa: E402
from dmin.motion.image import Layout, make_window, read_transition  # noqa: E402
from dmin.motion.interp import interp  # noqa: E402
from dmin.motion.kinematics import fk  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
MODELS = ROOT / "service" / "models"
CLIP = Path(__file__).parent / "fixtures" / "bandai" / "dataset-2_walk_normal_010.bvh"


@pytest.fixture(scope="module")
def generator():
    return ort.InferenceSession(str(MODELS / "dmin-generator.onnx"), providers=["CPUExecutionProvider"])


def test_metadata(generator):
    meta = generator.get_modelmeta().custom_metadata_map
    layout = Layout.from_json(meta["dmin.layout"])
    assert layout.num_joints == 22 and layout.max_gap >= 90
    assert "CC BY-NC 4.0" in meta["dmin.license"] and "Bandai" in meta["dmin.training_data"]
    assert json.loads(meta["dmin.config"])["fps"] == 30
    ain = ort.InferenceSession(str(MODELS / "dmin-ain.onnx"), providers=["CPUExecutionProvider"])
    assert json.loads(ain.get_modelmeta().custom_metadata_map["dmin.classes"]) == [5, 25, 45, 65, 85]


@pytest.mark.parametrize("start, n", [(0, 30), (60, 15), (120, 45)])
def test_beats_interpolation_on_a_test_clip(generator, start, n):
    m = read_bvh(CLIP)
    layout = Layout.from_json(generator.get_modelmeta().custom_metadata_map["dmin.layout"])
    a, b = start + 10, start + 10 + n
    w = make_window(m.lrot[start:a], m.lpos[start:a], m.lrot[b : b + 10], m.lpos[b : b + 10], n, layout)
    mask = w.mask[None][..., : generator.get_inputs()[1].shape[-1]]
    (out,) = generator.run(None, {"motion": w.canvas[None], "mask": mask})
    lrot, lpos, _ = read_transition(w, out[0], layout)
    _, g_true = fk(m.lrot[a:b], m.lpos[a:b], m.parents)
    _, g_dmin = fk(lrot, lpos, m.parents)
    r_i, p_i = interp(m.lrot[None, start : b + 10], m.lpos[None, start : b + 10], slice(10, 10 + n))
    _, g_interp = fk(r_i[0], p_i[0], m.parents)
    err = lambda g: float(np.linalg.norm(g - g_true, axis=-1).mean())  # noqa: E731
    assert err(g_dmin) < err(g_interp), (err(g_dmin), err(g_interp))
    np.testing.assert_allclose(np.linalg.norm(lrot, axis=-1), 1.0, atol=1e-5)
