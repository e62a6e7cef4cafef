"""Training end to end on the committed fixtures: a few steps, checkpoint, rebuild from the
checkpoint alone, resume, AIN, and a 2-process DistributedDataParallel run on CPU (gloo)."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dmin.motion.dataset import prepare  # noqa: E402
from dmin.training.model import AINConfig, GeneratorConfig  # noqa: E402
from dmin.training.train import (  # noqa: E402
    AINTrainConfig,
    TrainConfig,
    learning_rate,
    load_ain,
    load_generator,
    train_ain,
    train_generator,
)

FIX = Path(__file__).parent / "fixtures" / "bandai"
ROOT = Path(__file__).resolve().parent.parent
TINY = GeneratorConfig(channels=8, max_channels=8, adain_channels=4)


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cache") / "tiny.npz"
    prepare(FIX, out, workers=1, progress=False)
    return out


def test_learning_rate_schedule():
    assert learning_rate(0, 1.0, 10, 100, 0.5) == pytest.approx(0.1)
    assert learning_rate(10, 1.0, 10, 100, 0.5) == 1.0
    assert learning_rate(99, 1.0, 10, 100, 0.5) == 1.0
    assert learning_rate(100, 1.0, 10, 100, 0.5) == 0.5
    assert learning_rate(250, 1.0, 10, 100, 0.5) == 0.25


def _cfg(cache: Path, out: Path, steps: int) -> TrainConfig:
    return TrainConfig(cache=str(cache), out=str(out), steps=steps, batch=4, val_every=2, val_windows=8, warmup=1, threads=1)


def test_train_checkpoint_resume(cache, tmp_path):
    out = tmp_path / "gen"
    best = train_generator(_cfg(cache, out, 4), GeneratorConfig(**vars(TINY)))
    assert best.exists() and (out / "last.pt").exists()
    model, layout, ck = load_generator(out / "last.pt")
    assert ck["step"] == 4 and ck["model_config"]["channels"] == 8
    assert layout.names[layout.root] == "Hips"
    x = torch.zeros(2, layout.canvas, layout.width)
    m = torch.zeros(2, layout.canvas, 2)
    m[:, 50:60, 0] = 1
    assert model(x, m).shape == x.shape
    # The normalisation travels inside the model.
    assert not torch.allclose(model.std, torch.ones_like(model.std))
    train_generator(_cfg(cache, out, 6), GeneratorConfig(**vars(TINY)))
    _, _, ck2 = load_generator(out / "last.pt")
    assert ck2["step"] == 6
    rows = list(csv.DictReader((out / "log.csv").open()))
    assert [int(r["step"]) for r in rows] == [2, 4, 6]
    assert all(np.isfinite(float(r["val_pos"])) for r in rows)


def test_ablation_flags_and_no_gan(cache, tmp_path):
    cfg = _cfg(cache, tmp_path / "abl", 2)
    cfg.gan = False
    cfg.weights.ssim = 0.0
    train_generator(cfg, GeneratorConfig(channels=8, max_channels=8, adain=False, swish=False, arch="unet"))
    model, _, ck = load_generator(tmp_path / "abl" / "last.pt")
    assert model.adain is None and ck["model_config"]["arch"] == "unet"


def test_train_ain(cache, tmp_path):
    cfg = AINTrainConfig(cache=str(cache), out=str(tmp_path / "ain"), steps=4, batch=8, val_every=2, val_windows=16, threads=1)
    train_ain(cfg, AINConfig(channels=8, classes=(5, 25, 45)))
    model, layout, ck = load_ain(tmp_path / "ain" / "last.pt")
    assert model.cfg.classes == (5, 25, 45)
    p = torch.softmax(model(torch.zeros(2, 2 * layout.context, layout.width)), -1)
    torch.testing.assert_close(p.sum(-1), torch.ones(2))


@pytest.mark.slow
def test_torchrun_two_processes(cache, tmp_path):
    out = tmp_path / "ddp"
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--standalone",
        "-m", "dmin.cli", "train", "generator", "--cache", str(cache), "--out", str(out), "--steps", "3",
        "--batch", "4", "--val-every", "3", "--channels", "8", "--max-channels", "8", "--threads", "1",
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    _, _, ck = load_generator(out / "last.pt")
    assert ck["step"] == 3


def test_tiny_train_export_serve(cache, tmp_path):
    """The whole path on the fixtures: train both nets a few steps, export, serve, interpolate."""
    from dmin.export.onnx import export_ain, export_generator
    from dmin.service.app import create_app
    from dmin.service.settings import Settings
    from fastapi.testclient import TestClient
    from readiness import wait_ready

    train_generator(_cfg(cache, tmp_path / "g", 2), GeneratorConfig(**vars(TINY)))
    cfg = AINTrainConfig(cache=str(cache), out=str(tmp_path / "a"), steps=2, batch=8, val_every=2, val_windows=8, threads=1)
    train_ain(cfg, AINConfig(channels=8, classes=(5, 25, 45)))
    g, layout, _ = load_generator(tmp_path / "g" / "last.pt")
    a, _, _ = load_ain(tmp_path / "a" / "last.pt")
    gp = export_generator(g, layout, tmp_path / "m" / "dmin-generator.onnx", "tiny", {"fps": 30})
    ap = export_ain(a, layout, tmp_path / "m" / "dmin-ain.onnx", "tiny", {"fps": 30})
    with TestClient(create_app(Settings(generator_path=gp, ain_path=ap))) as client:
        wait_ready(client)  # the warm-up runs in the background; /model is 503 until it passed
        assert client.get("/model").status_code == 200
        before = (FIX / "dataset-2_walk_normal_010.bvh").read_text()
        after = (FIX / "dataset-2_run_active_048.bvh").read_text()
        r = client.post("/interpolate", json={"before": {"bvh": before}, "after": {"bvh": after}})
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["frames_source"] == "ain" and body["frames"] in (5, 25, 45)
        rot = np.asarray(body["transition"]["rotations"])
        assert rot.shape == (body["frames"], 22, 4)
        np.testing.assert_allclose(np.linalg.norm(rot, axis=-1), 1.0, atol=1e-5)


def test_fast_window_equals_cut_window(cache):
    """The training sampler's FK-free window is the service's canonical window."""
    from dmin.motion.dataset import load_cache
    from dmin.motion.image import Layout
    from dmin.training.data import WindowSampler, cut_window, fast_window

    c = load_cache(cache)
    layout = Layout.from_skeleton(c.names, c.parents, c.offsets)
    sampler = WindowSampler(c.lrot, c.lpos, c.clip_start, c.clip_len, layout, seed=3)
    for n in (1, 17, sampler.max_gap):
        s, need = sampler.draw(n)
        lr, lp = c.lrot[s : s + need].astype(float), c.lpos[s : s + need].astype(float)
        for a, b in zip(cut_window(lr, lp, 0, n, layout), fast_window(c.lrot, c.lpos, sampler.gpos, s, n, layout), strict=True):
            np.testing.assert_allclose(a, b, atol=1e-3)
