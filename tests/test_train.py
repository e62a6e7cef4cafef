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
from dmin.motion.image import Layout  # noqa: E402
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


def test_train_ain_with_the_hint(cache, tmp_path):
    """The hint's point columns come from the layout and travel in the checkpoint."""
    cfg = AINTrainConfig(cache=str(cache), out=str(tmp_path / "ain"), steps=2, batch=8, val_every=2, val_windows=16, threads=1)
    train_ain(cfg, AINConfig(channels=8, classes=(5, 25, 45), hint=True))
    model, layout, _ = load_ain(tmp_path / "ain" / "last.pt")
    assert model.cfg.hint and model.cfg.points == (layout.columns["root"][0], layout.columns["legs"][1])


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


def test_sampler_window_is_the_services(cache):
    """The sampler's window, from the float32 cache and its world positions computed once, has
    the context rows make_window builds for the service (tests/test_image.py: the plain version)."""
    from dmin.motion.dataset import load_cache
    from dmin.motion.image import Layout, make_window
    from dmin.training.data import WindowSampler, cut_window

    c = load_cache(cache)
    layout = Layout.from_skeleton(c.names, c.parents, c.offsets)
    sampler = WindowSampler(c.lrot, c.lpos, c.clip_start, c.clip_len, layout, seed=3)
    k = layout.context
    for n in (1, 17, sampler.max_gap):
        s, need = sampler.draw(n)
        lr, lp = c.lrot[s : s + need].astype(float), c.lpos[s : s + need].astype(float)
        w = make_window(lr[:k], lp[:k], lr[k + n :], lp[k + n :], n, layout)
        canvas, _, mask, ref_lpos = cut_window(c.lrot, c.lpos, sampler.gpos, s, n, layout)
        np.testing.assert_allclose(canvas, w.canvas, atol=1e-3)
        np.testing.assert_array_equal(mask, w.mask)
        np.testing.assert_allclose(ref_lpos, w.ref_lpos, atol=1e-3)


@pytest.fixture(scope="module")
def multi_cache(cache, tmp_path_factory) -> Path:
    """The fixture cache as if from two sources: source "b" (the long walk) has no toes; the
    turning walk is a held-out content."""
    from dmin.motion.dataset import HELDOUT, TRAIN

    out = tmp_path_factory.mktemp("multi") / "multi.npz"
    with np.load(cache) as z:
        d = {k: z[k] for k in z.files}
    names = d["clip_name"].tolist()
    d["source"] = np.array(["b" if "walk_normal" in n else "a" for n in names])
    d["present"] = np.ones((4, 22), dtype=bool)
    toes = [d["names"].tolist().index(j) for j in ("Toes_L", "Toes_R")]
    d["present"][names.index("dataset-2_walk_normal_010")][toes] = False
    d["split"] = np.full(4, TRAIN, dtype=np.int8)
    turn = names.index("dataset-2_walk-turn-left_exhausted_038")
    d["split"][turn] = HELDOUT
    d["heldout"] = np.array(["content:walk-turn-left" if i == turn else "" for i in range(4)])
    np.savez(out, **d)
    return out


def test_losses_skip_absent_joints(cache):
    """A loss does not change when an absent joint's values change (in the output or the
    ground truth), and does when a present joint's do."""
    from dmin.motion.dataset import load_cache
    from dmin.motion.image import Layout
    from dmin.training.data import WindowSampler
    from dmin.training.losses import LossWeights, reconstruction_losses

    c = load_cache(cache)
    layout = Layout.from_skeleton(c.names, c.parents, c.offsets)
    present = np.ones((4, 22), dtype=bool)
    absent = [c.names.index(j) for j in ("Toes_L", "Hand_R")]
    present[:, absent] = False
    b = WindowSampler(c.lrot, c.lpos, c.clip_start, c.clip_len, layout, seed=0, present=present).sample(6, gaps=np.array([5, 9, 15, 20, 30, 12]))
    J, D = 22, layout.width
    gen = torch.Generator().manual_seed(0)
    mean, std = torch.zeros(D), torch.ones(D)
    target = torch.from_numpy(b.target)
    gap = torch.from_numpy(b.mask[..., 0])
    out = target + 0.1 * torch.randn(target.shape, generator=gen)
    ref = torch.from_numpy(b.ref_lpos.astype(np.float32))
    pres, cols = torch.from_numpy(b.present), torch.from_numpy(b.cols)
    pos_std = torch.full((J, 3), 10.0)

    def losses(o: torch.Tensor, t: torch.Tensor) -> dict[str, float]:
        o = torch.where(gap[..., None] > 0.5, o, t)  # composited, as the generator returns it
        terms = reconstruction_losses(o, (o - mean) / std, t, (t - mean) / std, gap, ref, layout.parents, layout.root, pos_std, LossWeights(), pres, cols)
        return {k: float(v) for k, v in terms.items()}

    base = losses(out, target)
    cols_absent = [4 * j + k for j in absent for k in range(4)]
    toe_col = 4 * J + 3 + 3 * layout.leg_joints.index(absent[0])
    cols_absent += [toe_col, toe_col + 1, toe_col + 2]
    o2, t2 = out.clone(), target.clone()
    o2[..., cols_absent] = torch.randn(o2[..., cols_absent].shape, generator=gen)
    t2[..., cols_absent] = torch.randn(t2[..., cols_absent].shape, generator=gen)
    changed = losses(o2, t2)
    for k, v in base.items():
        assert changed[k] == pytest.approx(v, rel=1e-5, abs=1e-7), k
    o3 = out.clone()
    o3[..., 4 * c.names.index("LowerArm_L")] += 0.5
    assert losses(o3, target)["mask"] > base["mask"]
    # Without masks every joint counts.
    full = reconstruction_losses(out, out, target, target, gap, ref, layout.parents, layout.root, pos_std, LossWeights())
    masked_all = reconstruction_losses(
        out, out, target, target, gap, ref, layout.parents, layout.root, pos_std, LossWeights(),
        torch.ones_like(pres), torch.ones_like(cols),
    )  # fmt: skip
    for k in full:
        torch.testing.assert_close(full[k], masked_all[k], rtol=1e-5, atol=1e-6)


def test_sampler_batch_is_its_windows_one_by_one(cache):
    """WindowSampler.sample cuts its windows as one batch (cut_windows); the same seed drawing
    them one at a time (window, each a batch of one), or in chunks, gives the same arrays, bit
    for bit, with every augmentation on (speed, mirror, heading) and gaps of many lengths in
    one batch."""
    from dmin.motion.dataset import load_cache
    from dmin.training.data import Augment, WindowSampler

    c = load_cache(cache)
    layout = Layout.from_skeleton(c.names, c.parents, c.offsets)
    for aug in (Augment(), Augment(mirror=True, speed_min=0.8, speed_max=1.25, yaw_deg=30.0)):
        a, b, d = (WindowSampler(c.lrot, c.lpos, c.clip_start, c.clip_len, layout, seed=5, augment=aug) for _ in range(3))
        gaps = np.array([1, 45, 7, a.max_gap, 30, 2])
        batch = a.sample(len(gaps), gaps=gaps, plain=True)
        ones = [b.window(int(n)) for n in gaps]
        chunked = d.windows(gaps, chunk=4)  # two cuts: 4 windows, then 2
        for k, name in enumerate(("motion", "target", "mask", "ref_lpos")):
            np.testing.assert_array_equal(getattr(batch, name), np.stack([w[k] for w in ones]), err_msg=name)
            np.testing.assert_array_equal(getattr(batch, name), chunked[k], err_msg=name)
        np.testing.assert_array_equal(batch.present, np.stack([w[4] for w in ones]).astype(np.float32))
        np.testing.assert_array_equal(batch.present, chunked[4].astype(np.float32))


def test_sampler_draws_are_generator_choice(multi_cache):
    """The sampler's clip draw (a cumulative table per window length) is Generator.choice with
    the plain probabilities: the same clips and start frames from the same seed, with source
    weights, for lengths the clips hold and one that only the long ones do."""
    from dmin.motion.dataset import load_cache
    from dmin.training.train import _sampler

    c = load_cache(multi_cache)
    layout = Layout.from_skeleton(c.names, c.parents, c.offsets)
    weights = {"a": 0.3, "b": 0.7}
    s = _sampler(c, c.split >= 0, layout, seed=11, weights=weights)
    rng = np.random.default_rng(11)
    w = np.array([weights[n] for n in c.sources])
    for length in (21, 60, 21, int(c.clip_len.max()), 60):
        room = np.maximum(s.lengths - length + 1, 0)
        per = np.bincount(s.source, weights=room, minlength=len(w))
        ws = np.where(per > 0, w, 0.0)
        p = room / np.maximum(per[s.source], 1.0) * (ws / ws.sum())[s.source]
        for _ in range(20):
            i = rng.choice(len(room), p=p / p.sum())
            assert s._pick(length) == (int(i), int(s.starts[i] + rng.integers(0, room[i])))
    with pytest.raises(ValueError, match="long enough"):
        s._pick(int(c.clip_len.max()) + 1)


def test_losses_fk_of_the_gap_rows_is_the_whole_canvas(cache):
    """reconstruction_losses runs its FK on the gap rows only; the global-rotation and
    position terms, and their gradients, are those of FK over every canvas row (the plain
    version, written out here), with and without absent joints."""
    from dmin.motion.dataset import load_cache
    from dmin.training.data import WindowSampler
    from dmin.training.losses import LossWeights, fk_image, reconstruction_losses

    c = load_cache(cache)
    layout = Layout.from_skeleton(c.names, c.parents, c.offsets)
    present = np.ones((4, 22), dtype=bool)
    present[1, [c.names.index("Toes_L"), c.names.index("Hand_R")]] = False
    s = WindowSampler(c.lrot, c.lpos, c.clip_start, c.clip_len, layout, seed=2, present=present)
    b = s.sample(5, gaps=np.array([1, 30, 12, 5, 44]))
    gen = torch.Generator().manual_seed(1)
    target = torch.from_numpy(b.target).double()
    gap = torch.from_numpy(b.mask[..., 0]).double()
    ref = torch.from_numpy(b.ref_lpos).double()
    pos_std = torch.rand(22, 3, generator=gen, dtype=torch.float64) * 10 + 1
    for pres in (None, torch.from_numpy(b.present).double()):
        cols = None if pres is None else torch.from_numpy(b.cols).double()
        out = (target + 0.05 * torch.randn(target.shape, generator=gen, dtype=torch.float64)).requires_grad_(True)
        terms = reconstruction_losses(out, out, target, target, gap, ref, layout.parents, layout.root, pos_std, LossWeights(), pres, cols)
        grot_p, gpos_p = fk_image(out, ref, layout.parents, layout.root)
        grot_t, gpos_t = fk_image(target, ref, layout.parents, layout.root)
        gj = gap[:, :, None] * (torch.ones(5, 22, dtype=torch.float64) if pres is None else pres)[:, None, :]
        plain = {
            "grot": ((grot_p - grot_t).abs() * gj[..., None, None]).sum() / (gj.sum() * 9),
            "pos": (((gpos_p - gpos_t) / pos_std).abs() * gj[..., None]).sum() / (gj.sum() * 3),
        }
        for k, v in plain.items():
            torch.testing.assert_close(terms[k], v, rtol=1e-12, atol=1e-12)
            (g_fast,) = torch.autograd.grad(terms[k], out, retain_graph=True)
            (g_plain,) = torch.autograd.grad(v, out, retain_graph=True)
            torch.testing.assert_close(g_fast, g_plain, rtol=1e-10, atol=1e-12)
    # A batch without gap rows (every row a key) gives zero terms, not an error.
    none = reconstruction_losses(target, target, target, target, torch.zeros_like(gap), ref, layout.parents, layout.root, pos_std, LossWeights())
    assert float(none["grot"]) == 0.0 and float(none["pos"]) == 0.0


def test_train_several_sources_weights_augment_heldout(multi_cache, tmp_path):
    from dmin.training.data import Augment

    cfg = _cfg(multi_cache, tmp_path / "multi", 2)
    cfg.source_weights = {"a": 0.3, "b": 0.7}
    cfg.augment = Augment(mirror=True, speed_min=0.8, speed_max=1.2, yaw_deg=3.0)
    cfg.heldout_windows = 8
    train_generator(cfg, GeneratorConfig(**vars(TINY)))
    _, _, ck = load_generator(tmp_path / "multi" / "last.pt")
    assert ck["train_config"]["source_weights"] == {"a": 0.3, "b": 0.7}
    assert ck["train_config"]["augment"]["mirror"] is True
    assert ck["data"]["heldout"] == ["content:walk-turn-left"]
    assert set(ck["data"]["sources"]) == {"a", "b"}
    rows = list(csv.DictReader((tmp_path / "multi" / "log.csv").open()))
    assert np.isfinite(float(rows[-1]["heldout[content:walk-turn-left]_pos"]))
    assert np.isfinite(float(rows[-1]["heldout[content:walk-turn-left]_interp_pos"]))

    bad = _cfg(multi_cache, tmp_path / "bad", 1)
    bad.source_weights = {"a": 1.0}
    with pytest.raises(ValueError, match="leave out"):
        train_generator(bad, GeneratorConfig(**vars(TINY)))
    bad.source_weights = {"a": 1.0, "b": 1.0, "zz": 1.0}
    with pytest.raises(ValueError, match="does not have"):
        train_generator(bad, GeneratorConfig(**vars(TINY)))

    acfg = AINTrainConfig(cache=str(multi_cache), out=str(tmp_path / "ain"), steps=2, batch=8, val_every=2, val_windows=8, threads=1,
                          source_weights={"a": 0.5, "b": 0.5}, augment=Augment(mirror=True))  # fmt: skip
    train_ain(acfg, AINConfig(channels=8, classes=(5, 25)))
    assert load_ain(tmp_path / "ain" / "last.pt")[2]["data"]["heldout"] == ["content:walk-turn-left"]


def test_cli_training_options(multi_cache, tmp_path):
    import argparse

    from dmin.training.cli import register

    parser = argparse.ArgumentParser(prog="dmin")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args([
        "train", "generator", "--cache", str(multi_cache), "--out", str(tmp_path / "g"), "--steps", "1", "--batch", "2",
        "--val-every", "1", "--channels", "8", "--max-channels", "8", "--threads", "1",
        "--source-weights", "a=0.4,b=0.6", "--mirror", "--speed", "0.9,1.1", "--yaw-jitter", "2",
    ])  # fmt: skip
    assert args.func(args) == 0
    _, _, ck = load_generator(tmp_path / "g" / "last.pt")
    tc = ck["train_config"]
    assert tc["source_weights"] == {"a": 0.4, "b": 0.6}
    assert tc["augment"] == {"mirror": True, "speed_min": 0.9, "speed_max": 1.1, "yaw_deg": 2.0}


@pytest.mark.parametrize(
    "extra, width, prior, sharp",
    [([], 0.5, False, 0.0), (["--prior", "--hint-width", "0.2"], 0.2, True, 0.0), (["--prior", "--sharp-width", "0.15"], 0.5, True, 0.15)],
)
def test_cli_ain_options(multi_cache, tmp_path, extra, width, prior, sharp):
    """`dmin train ain --hint [--prior] [--hint-width W] [--sharp-width S]` reach the
    checkpoint's AINConfig (the widths' defaults are AINConfig's)."""
    import argparse

    from dmin.training.cli import register
    from dmin.training.model import AINConfig

    parser = argparse.ArgumentParser(prog="dmin")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args([
        "train", "ain", "--cache", str(multi_cache), "--out", str(tmp_path / "a"), "--steps", "1", "--batch", "4",
        "--val-every", "1", "--threads", "1", "--classes", "5,25", "--source-weights", "a=0.5,b=0.5", "--hint", *extra,
    ])  # fmt: skip
    assert args.func(args) == 0
    model, _, _ = load_ain(tmp_path / "a" / "last.pt")
    assert model.cfg.hint and model.cfg.prior == prior and model.cfg.hint_width == width
    assert model.cfg.sharp_width == sharp
    assert AINConfig.hint_width == 0.5 and AINConfig.sharp_width == 0.0


def test_conditioning_adds_keys_and_root_paths_inside_the_gap():
    from dmin.motion.image import place
    from dmin.training.data import Conditioning, condition

    layout = Layout.from_skeleton(
        ["Hips", "UpperLeg_L", "LowerLeg_L", "Foot_L", "Toes_L", "UpperLeg_R", "LowerLeg_R", "Foot_R", "Toes_R"],
        [-1, 0, 1, 2, 3, 0, 5, 6, 7], np.ones((9, 3)),
    )  # fmt: skip
    rng = np.random.default_rng(0)
    keys, paths = 0, 0
    for _ in range(200):
        n = int(rng.integers(1, 60))
        img = rng.normal(size=(20, layout.width)).astype(np.float32)
        canvas, mask, (s, e) = place(img[:10], img[10:], n, layout.canvas)
        target = canvas.copy()
        target[s:e] = rng.normal(size=(n, layout.width))
        before = canvas.copy(), mask.copy()
        condition(rng, canvas, target, mask, (s, e), layout, Conditioning(keys=(0.4, 0.2, 0.2, 0.2), root_path=0.5))
        inner = np.flatnonzero((mask[:, 1] > 0.5) & (before[1][:, 1] < 0.5))
        assert np.all((inner >= s) & (inner < e)) and len(inner) <= min(3, n - 1)
        np.testing.assert_array_equal(canvas[inner], target[inner])
        assert np.all(mask[inner, 0] == 0.0) and mask[s:e, 0].sum() == n - len(inner)
        rows = np.flatnonzero(mask[:, 2] > 0.5)
        assert np.all(mask[rows, 0] == 1.0)
        c = 4 * layout.num_joints
        np.testing.assert_array_equal(canvas[rows, c : c + 3], target[rows, c : c + 3])
        untouched = np.setdiff1d(np.arange(layout.canvas), np.union1d(inner, rows))
        np.testing.assert_array_equal(canvas[untouched], before[0][untouched])
        keys += len(inner) > 0
        paths += len(rows) > 0
    assert 80 < keys < 160 and 60 < paths < 140


def _init_from_export(tmp_path, old_cfg: dict, new_cfg: dict, n: int):
    """An export of a trained-like generator ``old_cfg`` (walk.bvh's layout), a generator
    ``new_cfg`` initialised from it, and one canvas of an n-frame gap as tensors."""
    from dmin.export.onnx import export_generator
    from dmin.motion.bvh import read_bvh
    from dmin.motion.image import place
    from dmin.training.model import Generator
    from dmin.training.train import init_generator

    m = read_bvh(Path(__file__).resolve().parent.parent / "service" / "examples" / "walk.bvh")
    layout = Layout.from_skeleton(m.names, m.parents, m.offsets)
    torch.manual_seed(0)
    old = Generator(GeneratorConfig(**old_cfg)).eval()
    for p in old.parameters():  # trained-like: an export folds tensors that are all equal
        torch.nn.init.normal_(p, std=1e-2)
    path = export_generator(old, layout, tmp_path / "old.onnx", "old")
    new = Generator(GeneratorConfig(**new_cfg)).eval()
    init_generator(new, path)
    rng = np.random.default_rng(0)
    img = rng.normal(size=(20, layout.width)).astype(np.float32)
    c, mask, _ = place(img[:10], img[10:], n, layout.canvas)
    return layout, path, old, new, torch.from_numpy(c)[None], torch.from_numpy(mask)[None]


def test_init_from_an_older_export_starts_as_that_model(tmp_path):
    """--init: a two-channel export's weights in a three-channel generator (the new channel's
    input weights zero) give the same output; a checkpoint of other widths is refused."""
    from dmin.training.model import Generator
    from dmin.training.train import init_generator

    _, path, old, new, x, mk = _init_from_export(tmp_path, {**vars(TINY), "mask_channels": 2}, vars(TINY), 25)
    with torch.no_grad():
        torch.testing.assert_close(new(x, mk), old(x, mk[..., :2]), atol=1e-5, rtol=0)
    wide = Generator(GeneratorConfig(**{**vars(TINY), "channels": 16, "max_channels": 16}))
    with pytest.raises(ValueError, match="is"):
        init_generator(wide, path)


def test_init_a_base_gate_from_an_export_without_one(tmp_path):
    """--init --base-gate: the gate starts at zero, so the model starts as the export; the
    gated model exports and its ONNX graph matches torch."""
    import onnxruntime as ort
    from dmin.export.onnx import export_generator

    herm = {**vars(TINY), "tangent_frames": 30.0}
    layout, _, old, new, x, mk = _init_from_export(tmp_path, herm, {**herm, "base_gate": True}, 40)
    with torch.no_grad():
        torch.testing.assert_close(new(x, mk), old(x, mk), atol=1e-5, rtol=0)
        assert new.gate is not None
        torch.nn.init.normal_(new.gate.weight, std=0.2)
        ref = new(x, mk).numpy()
        assert np.abs(ref - old(x, mk).numpy()).max() > 1e-3
    gated = export_generator(new, layout, tmp_path / "gated.onnx", "gated")
    sess = ort.InferenceSession(str(gated), providers=["CPUExecutionProvider"])
    (out,) = sess.run(None, {"motion": x.numpy(), "mask": mk.numpy()})
    assert np.abs(out - ref).max() <= 1e-4
