"""Export the generator and AIN to ONNX, each artifact carrying everything the service needs.

The graph holds the normalisation (buffers) and the in-graph interpolation; metadata_props
hold the layout (skeleton names, parents, offsets, roles, canvas, context, maximum gap, column
layout), the AIN classes, the model version, the training data and its licence, and the
training config. Exports use a batch of several examples and then check that the batch axis
stayed symbolic: a batch-1 example silently freezes it.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import onnx
import torch
from dmin.motion.image import Layout, place
from dmin.training.model import AIN, AINConfig, Generator, GeneratorConfig, config_dict

log = logging.getLogger(__name__)

OPSET = 17
TRAINING_DATA = (
    "Bandai-Namco-Research-Motiondataset-2 (training split: take id % 10 not in {0, 5}); "
    "Kobayashi et al., 'Motion Capture Dataset for Practical Use of AI-based Motion Editing and "
    "Stylization', arXiv:2306.08861, 2023"
)
LICENSE = "CC BY-NC 4.0 (model trained on CC BY-NC 4.0 data: non-commercial use, with attribution)"
# What each known source of `dmin data prepare` is, and its licence (docs/model-card.md).
SOURCES = {
    "bandai": ("Bandai-Namco-Research-Motiondataset-2 (Kobayashi et al., arXiv:2306.08861, 2023)", "CC BY-NC 4.0"),
    "bandai-rt": ("the same Bandai clips through the rig mapping (motion.rig)", "CC BY-NC 4.0"),
    "reactidle": ("ReActIdle standing idle (Atxa Landa et al., arXiv:2509.05023, 2025)", "MIT"),
    "cmu": ("CMU Graphics Lab Motion Capture Database, cgspeed BVH: salsa, martial arts, Indian dance "
            "(mocap.cs.cmu.edu; NSF EIA-0196217)", "CMU terms: free for research; no resale of the data"),
}  # fmt: skip


def training_data(data: dict | None) -> tuple[str, str]:
    """(dmin.training_data, dmin.license) from a checkpoint's data summary (its sources and
    their frames); the licence is the most restrictive of the sources'. Without a summary: the
    Bandai-only text."""
    if not data or not data.get("sources"):
        return TRAINING_DATA, LICENSE
    parts, licences = [], []
    for name, d in data["sources"].items():
        desc, lic = SOURCES.get(name, (name, "see the data's own licence"))
        hours = d.get("train_frames", 0) / 30.0 / 3600.0
        parts.append(f"{name}: {desc}, {hours:.2f} h of training frames at 30 fps, licence {lic}")
        licences.append(lic)
    if data.get("heldout"):
        parts.append("held out of training: " + ", ".join(data["heldout"]))
    if any(lic.startswith("CC BY-NC") for lic in licences):
        lic = LICENSE
    elif any(lic.startswith("CMU") for lic in licences):
        lic = "CMU terms (the data's): free for research and in products; the data itself may not be resold"
    else:
        lic = licences[0] if licences else "unknown"
    return "; ".join(parts), lic


_MASKS = {
    2: "(B, T, 2) gap rows, real context rows",
    3: "(B, T, 3) gap rows, known rows (context and inner keys), gap rows with a given root position",
}


def _example_generator_inputs(layout: Layout, channels: int, batch: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(0)
    c = layout.context
    ms, ks = [], []
    for i in range(batch):
        n = [5, 30, 60, 15][i % 4]
        img = rng.normal(size=(2 * c, layout.width)).astype(np.float32)
        canvas, mask, _ = place(img[:c], img[c:], n, layout.canvas)
        ms.append(canvas)
        ks.append(mask[:, :channels])
    return torch.from_numpy(np.stack(ms)), torch.from_numpy(np.stack(ks))


def _export(model: torch.nn.Module, args: tuple, path: Path, inputs: list[str], outputs: list[str]) -> None:
    axes = {name: {0: "batch"} for name in [*inputs, *outputs]}
    torch.onnx.export(
        model, args, str(path), input_names=inputs, output_names=outputs, dynamic_axes=axes, opset_version=OPSET, dynamo=False
    )


def _check_symbolic_batch(path: Path) -> None:
    m = onnx.load(str(path))
    for vi in [*m.graph.input, *m.graph.output]:
        dim0 = vi.type.tensor_type.shape.dim[0]
        if not dim0.dim_param:
            raise RuntimeError(f"{path}: {vi.name} has a fixed batch axis ({dim0.dim_value}); export again with batch >= 2")


def _set_metadata(path: Path, meta: dict[str, str]) -> None:
    m = onnx.load(str(path))
    del m.metadata_props[:]
    for k, v in meta.items():
        p = m.metadata_props.add()
        p.key, p.value = k, v
    m.producer_name = "dmin-serve"
    onnx.save(m, str(path))


class _AINProbabilities(torch.nn.Module):
    def __init__(self, ain: AIN) -> None:
        super().__init__()
        self.ain = ain

    def forward(self, context: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.ain(context), dim=-1)


def export_generator(
    model: Generator, layout: Layout, path: str | Path, version: str, extra: dict | None = None, data: dict | None = None
) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = model.eval().cpu()
    with torch.no_grad():
        _export(model, _example_generator_inputs(layout, model.cfg.mask_channels), path, ["motion", "mask"], ["motion_out"])
    _check_symbolic_batch(path)
    meta = {
        "dmin.kind": "generator",
        "dmin.layout": layout.to_json(),
        "dmin.model_version": version,
        "dmin.training_data": training_data(data)[0],
        "dmin.license": training_data(data)[1],
        "dmin.config": json.dumps({"model": config_dict(model.cfg), **(extra or {})}),
        "dmin.inputs": json.dumps({"motion": "(B, T, D) raw motion image", "mask": _MASKS[model.cfg.mask_channels]}),
    }
    _set_metadata(path, meta)
    log.info("wrote %s (%.1f MB)", path, path.stat().st_size / 1e6)
    return path


def export_ain(
    model: AIN, layout: Layout, path: str | Path, version: str, extra: dict | None = None, data: dict | None = None
) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = model.eval().cpu()
    ex = torch.randn(3, 2 * layout.context, layout.width)
    with torch.no_grad():
        _export(_AINProbabilities(model).eval(), (ex,), path, ["context"], ["probabilities"])
    _check_symbolic_batch(path)
    meta = {
        "dmin.kind": "ain",
        "dmin.layout": layout.to_json(),
        "dmin.classes": json.dumps(list(model.cfg.classes)),
        "dmin.model_version": version,
        "dmin.training_data": training_data(data)[0],
        "dmin.license": training_data(data)[1],
        "dmin.config": json.dumps({"model": config_dict(model.cfg), **(extra or {})}),
    }
    _set_metadata(path, meta)
    log.info("wrote %s (%.1f MB)", path, path.stat().st_size / 1e6)
    return path


def random_models(layout: Layout, out_dir: str | Path, seed: int = 0) -> tuple[Path, Path]:
    """A small generator and AIN with random weights, for tests of the serving path before
    (or without) trained models. The generator's output layer is perturbed so that it does
    more than reproduce the interpolation."""
    torch.manual_seed(seed)
    out_dir = Path(out_dir)
    g = Generator(GeneratorConfig(width=layout.width, num_joints=layout.num_joints, canvas=layout.canvas, channels=16, max_channels=16, adain_channels=8))
    torch.nn.init.normal_(g.out.weight, std=1e-3)
    a = AIN(AINConfig(width=layout.width, context=2 * layout.context, channels=8))
    gp = export_generator(g, layout, out_dir / "dmin-generator.onnx", version="random-0", extra={"random": True})
    ap = export_ain(a, layout, out_dir / "dmin-ain.onnx", version="random-0", extra={"random": True})
    return gp, ap
