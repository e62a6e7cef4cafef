"""Shared fixtures: paths to the bundled data, a free loopback port, and an ONNX model pair.

The model pair is the lead's small random-weights export in tests/fixtures/models/ when it is
there; otherwise a stand-in with the same I/O and metadata contract (docs/design.md) is built
with the ``onnx`` package: an identity generator (it returns its input canvas, whose gap rows
hold the last context frame) and a linear AIN. Both are only for plumbing tests.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from dmin.motion import jit
from dmin.service.engine import Engine
from dmin.service.pipeline import Pipeline

# One rig path for the whole run, whatever order the tests run in: the compiled kernels where
# the jit extra is installed (as the service runs them), tested against numpy in test_fast_rig
# and test_fast_rows.
jit.enable()

ROOT = Path(__file__).resolve().parent.parent
FIXTURES = Path(__file__).resolve().parent / "fixtures"
BANDAI_DIR = FIXTURES / "bandai"
MODEL_DIRS = (FIXTURES / "models", ROOT / "service" / "models")
GENERATOR = "dmin-generator.onnx"
AIN = "dmin-ain.onnx"


@pytest.fixture(params=[False, True], ids=["numpy", "compiled"])
def compiled(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> bool:
    """A test with the plain numpy functions, then with the compiled kernels (dmin.motion.jit;
    skipped without numba, the jit extra). The switch is restored afterwards."""
    monkeypatch.setattr(jit, "ENABLED", jit.ENABLED)
    if request.param and not jit.enable():
        pytest.skip("numba is not installed (the jit extra)")
    monkeypatch.setattr(jit, "ENABLED", bool(request.param))
    return bool(request.param)


@pytest.fixture
def kernels(monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled kernels ready (dmin.motion.jit), for a test that compares them with the
    numpy functions by switching ``jit.ENABLED``; skipped without numba. The switch is restored
    afterwards."""
    monkeypatch.setattr(jit, "ENABLED", jit.ENABLED)
    if not jit.enable():
        pytest.skip("numba is not installed (the jit extra)")


@pytest.fixture(scope="session")
def bandai_dir() -> Path:
    if not any(BANDAI_DIR.glob("*.bvh")):
        pytest.skip("no Bandai fixtures in tests/fixtures/bandai")
    return BANDAI_DIR


@pytest.fixture
def free_port() -> int:
    from localserver import free_port as pick

    return pick()


def _stand_in_pair(folder: Path, skeleton_bvh: Path) -> tuple[Path, Path]:
    onnx = pytest.importorskip("onnx")
    from dmin.motion.bvh import read_bvh
    from dmin.motion.image import Layout
    from onnx import TensorProto, helper, numpy_helper

    m = read_bvh(skeleton_bvh)
    layout = Layout.from_skeleton(m.names, m.parents, m.offsets)
    d = layout.width
    meta = {
        "dmin.layout": layout.to_json(),
        "dmin.model_version": "stand-in-0",
        "dmin.training_data": "none (test stand-in)",
        "dmin.license": "test only",
        "dmin.config": json.dumps({"fps": 1.0 / m.frame_time}),
    }

    def save(graph: object, path: Path, extra: dict[str, str]) -> None:
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
        model.ir_version = 8
        for k, v in {**meta, **extra}.items():
            p = model.metadata_props.add()
            p.key, p.value = k, v
        onnx.checker.check_model(model)
        onnx.save(model, str(path))

    motion = helper.make_tensor_value_info("motion", TensorProto.FLOAT, ["B", layout.canvas, d])
    mask = helper.make_tensor_value_info("mask", TensorProto.FLOAT, ["B", layout.canvas, 2])
    out = helper.make_tensor_value_info("motion_out", TensorProto.FLOAT, ["B", layout.canvas, d])
    # motion_out = motion + 0 * mean(mask): keeps the mask input alive in the graph.
    nodes = [
        helper.make_node("ReduceMean", ["mask"], ["msum"], keepdims=1, axes=[2]),
        helper.make_node("Mul", ["msum", "zero"], ["mzero"]),
        helper.make_node("Add", ["motion", "mzero"], ["motion_out"]),
    ]
    zero = numpy_helper.from_array(np.zeros((1,), np.float32), "zero")
    gen = helper.make_graph(nodes, "standin_generator", [motion, mask], [out], [zero])
    classes = [5, 25, 45, 65, 85]
    rng = np.random.default_rng(0)
    w = numpy_helper.from_array(rng.normal(0, 0.05, (d, len(classes))).astype(np.float32), "w")
    ctx = helper.make_tensor_value_info("context", TensorProto.FLOAT, ["B", 2 * layout.context, d])
    probs = helper.make_tensor_value_info("probabilities", TensorProto.FLOAT, ["B", len(classes)])
    ain = helper.make_graph(
        [
            helper.make_node("ReduceMean", ["context"], ["mean"], keepdims=0, axes=[1]),
            helper.make_node("MatMul", ["mean", "w"], ["logits"]),
            helper.make_node("Softmax", ["logits"], ["probabilities"], axis=-1),
        ],
        "standin_ain",
        [ctx],
        [probs],
        [w],
    )
    g_path, a_path = folder / GENERATOR, folder / AIN
    save(gen, g_path, {})
    save(ain, a_path, {"dmin.classes": json.dumps(classes)})
    return g_path, a_path


@pytest.fixture(scope="session")
def onnx_pair(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(generator, AIN) ONNX paths: the shipped or test export, else a generated stand-in."""
    for d in MODEL_DIRS:
        if (d / GENERATOR).is_file() and (d / AIN).is_file():
            return d / GENERATOR, d / AIN
    bvhs = sorted(BANDAI_DIR.glob("*.bvh")) or sorted((ROOT / "service" / "examples").glob("*.bvh"))
    if not bvhs:
        pytest.skip("no BVH to take a skeleton from")
    return _stand_in_pair(tmp_path_factory.mktemp("models"), bvhs[0])


@pytest.fixture(scope="session")
def two_channel_pair(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The stand-in pair, whose generator takes the two-channel mask of models from before
    inner keys and root paths."""
    return _stand_in_pair(tmp_path_factory.mktemp("two-channel"), ROOT / "service" / "examples" / "walk.bvh")


@pytest.fixture(scope="module")
def engine(onnx_pair: tuple[Path, Path]) -> Iterator[Engine]:
    """The onnxruntime pair of ``onnx_pair``, warmed up, for the modules that run the pipeline."""
    with Engine(*onnx_pair) as e:
        e.warm_up()
        yield e


@pytest.fixture
def pipeline(engine: Engine) -> Pipeline:
    """Without the self-check: the test exports' random weights lose every one of them, and the
    tests of the generator's path would test the interpolation (tests/test_service_selfcheck.py
    runs it with the shipped models)."""
    return Pipeline(engine, self_check=False)
