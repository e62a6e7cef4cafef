"""Training loops for the generator (with its PatchGAN) and AIN.

Flat on purpose: config dataclasses, a pure learning-rate function, validation under no_grad,
an explicit checkpoint dict (configs + weights + optimiser state + step) from which the model
is rebuilt alone. Runs as one process or under ``torchrun --nproc_per_node=N``
(DistributedDataParallel, gloo on CPU, NCCL on GPUs).
"""

from __future__ import annotations

import csv
import logging
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from dmin.motion import jit
from dmin.motion.dataset import HELDOUT, TRAIN, VALIDATION, Cache, load_cache
from dmin.motion.image import Layout
from dmin.training.data import Augment, Batch, Conditioning, WindowSampler, fixed_windows, normalisation
from dmin.training.losses import LossWeights, fk_image, reconstruction_losses
from dmin.training.model import AIN, AINConfig, Discriminator, Generator, GeneratorConfig
from torch import nn
from tqdm import tqdm

log = logging.getLogger(__name__)


@dataclass
class TrainConfig:
    cache: str = ""
    out: str = "runs/generator"
    steps: int = 8500
    batch: int = 32  # global batch, split across processes
    lr: float = 5e-4
    lr_step: int = 3500  # halve every lr_step batches (the paper: 10k of 100k batches; scaled to 8.5k)
    lr_gamma: float = 0.5
    warmup: int = 200
    d_lr: float = 2e-5
    weight_decay: float = 1e-5
    gan: bool = True
    val_every: int = 1000
    val_windows: int = 256
    seed: int = 0
    threads: int = 0  # torch threads per process; 0 = cores / processes
    device: str = "auto"
    resume: bool = True
    max_minutes: float = 0.0  # safety net: stop (with a checkpoint) after this wall time; 0 = off
    weights: LossWeights = field(default_factory=LossWeights)
    # Probability of drawing a training window from each source of the cache (normalised;
    # every training source must be named). Empty: clips in proportion to their windows.
    source_weights: dict[str, float] = field(default_factory=dict)
    augment: Augment = field(default_factory=Augment)
    # Random inner keys and root paths on the training windows (validation stays plain).
    conditioning: Conditioning = field(default_factory=Conditioning)
    heldout_windows: int = 128  # fixed validation windows per held-out group of the cache
    # Start from another generator's weights (a checkpoint or an exported ONNX of the same
    # widths): a fine-tune. Mask channels it lacks start at zero (the model then ignores them).
    init: str = ""


@dataclass
class AINTrainConfig:
    cache: str = ""
    out: str = "runs/ain"
    steps: int = 6000
    batch: int = 64
    lr: float = 1e-4
    weight_decay: float = 1e-5
    val_every: int = 500
    val_windows: int = 1000
    seed: int = 0
    threads: int = 0
    device: str = "auto"
    resume: bool = True
    source_weights: dict[str, float] = field(default_factory=dict)
    augment: Augment = field(default_factory=Augment)


def learning_rate(step: int, base: float, warmup: int, every: int, gamma: float) -> float:
    """Linear warm-up, then the paper's step decay (x gamma every ``every`` batches)."""
    if step < warmup:
        return base * (step + 1) / warmup
    return base * gamma ** (step // every)


# ---------------------------------------------------------------------------- process setup


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup(device: str, threads: int) -> Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    use_cuda = torch.cuda.is_available() if device == "auto" else device.startswith("cuda")
    if use_cuda:
        local = int(os.environ.get("LOCAL_RANK", "0"))
        dev = torch.device("cuda", local)
        torch.cuda.set_device(dev)
    else:
        dev = torch.device("cpu")
        torch.set_num_threads(threads or max(1, (os.cpu_count() or 1) // world))
    # Denormals appear as the zero-initialised output layer starts to learn and slow CPU
    # kernels by orders of magnitude.
    torch.set_flush_denormal(True)
    # The windows' resampling and FK (the speed augmentation) as compiled kernels where numba is
    # installed (the train extra has it): the same windows to float precision, in a third of the time.
    jit.enable()
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo")
    return Dist(rank, world, dev)


def teardown() -> None:
    if dist.is_initialized():
        # Rank 0 validates and writes the last checkpoint while the others are done: a rank that
        # tears the group down first leaves the others' sockets to fail (SIGABRT under load).
        dist.barrier()
        dist.destroy_process_group()


def source_weight_array(cache: Cache, clips: np.ndarray, weights: dict[str, float]) -> tuple[np.ndarray, np.ndarray | None]:
    """Per-clip source indices (len(clips),) into cache.sources, and the sampling probability of
    each source (None without weights). Raises ValueError for a weight naming no source, or a
    source with training clips that the weights leave out (it would be dropped silently)."""
    names = cache.sources
    src = np.array([names.index(cache.source[int(i)]) for i in clips], dtype=np.int64)
    if not weights:
        return src, None
    unknown = set(weights) - set(names)
    if unknown:
        raise ValueError(f"source_weights name sources the cache does not have: {sorted(unknown)} (it has {names})")
    used = {names[k] for k in np.unique(src)}
    missing = used - set(weights)
    if missing:
        raise ValueError(f"source_weights leave out sources with training clips: {sorted(missing)}")
    if any(v < 0 for v in weights.values()) or sum(weights.get(n, 0.0) for n in used) <= 0:
        raise ValueError(f"source_weights must be >= 0 with a positive sum: {weights}")
    return src, np.array([float(weights.get(n, 0.0)) for n in names])


def _sampler(cache: Cache, sel: np.ndarray, layout: Layout, seed: int, weights: dict[str, float] | None = None, augment: Augment | None = None) -> WindowSampler:
    clips = np.flatnonzero(sel)
    src, w = source_weight_array(cache, clips, weights or {})
    return WindowSampler(
        cache.lrot, cache.lpos, cache.clip_start[clips], cache.clip_len[clips], layout, seed=seed,
        present=cache.present[clips], source=src, source_weights=w, augment=augment,
    )  # fmt: skip


def _samplers(
    cache_path: str,
    layout_kw: dict | None = None,
    seed: int = 0,
    weights: dict[str, float] | None = None,
    augment: Augment | None = None,
) -> tuple[Layout, WindowSampler, WindowSampler, dict[str, WindowSampler], Cache]:
    """Layout, the training sampler (weighted, augmented), the validation sampler, one sampler
    per held-out group (never augmented), and the cache."""
    cache = load_cache(cache_path)
    layout = Layout.from_skeleton(list(cache.names), cache.parents, cache.offsets, **(layout_kw or {}))
    train = cache.split == TRAIN
    val = cache.split == VALIDATION
    if not val.any():
        # Tiny folders (tests, a user's few clips) may have no validation take.
        log.warning("no validation clips in %s; validating on the training clips", cache_path)
        val = train
    tr = _sampler(cache, train, layout, seed, weights, augment)
    va = _sampler(cache, val, layout, 12345)
    held = {}
    for k, g in enumerate(cache.heldout_groups):
        sel = cache.heldout_mask(g) & (cache.split == HELDOUT)
        if sel.any():
            held[g] = _sampler(cache, sel, layout, 23456 + k)
    return layout, tr, va, held, cache


def data_summary(cache: Cache) -> dict:
    """What went into a run, for the checkpoint (and the model card): clips and frames per
    source and split, and the held-out groups."""
    out: dict = {"sources": {}, "heldout": cache.heldout_groups}
    for name in cache.sources:
        sel = cache.source_mask(name)
        out["sources"][name] = {
            "clips": int(sel.sum()),
            "frames": int(cache.clip_len[sel].sum()),
            "train_frames": int(cache.clip_len[sel & (cache.split == TRAIN)].sum()),
        }
    return out


def _to(b: Batch, dev: torch.device) -> tuple[torch.Tensor, ...]:
    """(motion, target, mask, ref_lpos, present, cols) as float32 tensors on ``dev``."""
    return tuple(
        torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)).to(dev)
        for x in (b.motion, b.target, b.mask, b.ref_lpos, b.present, b.cols)
    )


def position_std(sampler: WindowSampler, windows: int = 512) -> np.ndarray:
    """Std (J, 3) of world joint positions of canonical windows (of the clips that have the
    joint), floored at 1 cm."""
    b = sampler.sample(windows)
    with torch.no_grad():
        t = torch.from_numpy(b.target)
        _, gpos = fk_image(t, torch.from_numpy(b.ref_lpos.astype(np.float32)), sampler.layout.parents, sampler.layout.root)
    g = gpos.numpy().astype(np.float64)  # (B, T, J, 3)
    # Over the windows that really have each joint (as the image normalisation).
    w = np.broadcast_to(b.present[:, None, :, None], g.shape).astype(np.float64)
    n = np.maximum(w.sum((0, 1)), 1.0)
    mean = (w * g).sum((0, 1)) / n
    std = np.sqrt((w * (g - mean) ** 2).sum((0, 1)) / n)
    return np.maximum(std, 1.0).astype(np.float32)


# ---------------------------------------------------------------------------- generator


def load_generator(path: str | Path, map_location: str = "cpu") -> tuple[Generator, Layout, dict]:
    """Rebuild the generator from a checkpoint alone."""
    ck = torch.load(path, map_location=map_location, weights_only=False)
    model = Generator(GeneratorConfig(**ck["model_config"]))
    model.load_state_dict(ck["model"])
    model.eval()
    return model, Layout.from_json(ck["layout"]), ck


def init_generator(g: Generator, path: str | Path) -> None:
    """Load weights and normalisation into ``g`` from a checkpoint (.pt) or an exported ONNX
    (its initialisers carry the state dict's names). Input convolutions that read fewer mask
    channels than ``g`` get zero weights for the new ones, and a base gate the source lacks
    stays at its zero start, so ``g`` starts as that model."""
    path = Path(path)
    if path.suffix == ".onnx":
        import onnx
        from onnx import numpy_helper

        m = onnx.load(str(path))
        state = {i.name: torch.from_numpy(numpy_helper.to_array(i).copy()) for i in m.graph.initializer}
    else:
        state = torch.load(path, map_location="cpu", weights_only=False)["model"]
    own = g.state_dict()
    missing = [k for k in own if k not in state and not k.startswith("gate.")]
    if missing:
        raise ValueError(f"{path} lacks {len(missing)} of the generator's tensors (first: {missing[:3]}): other widths?")
    for k, v in own.items():
        if k not in state:
            continue  # the base gate's zero start
        w = state[k]
        if w.shape != v.shape and w.dim() == 3 and w.shape[0] == v.shape[0] and w.shape[1] < v.shape[1]:
            w = torch.cat([w, torch.zeros(w.shape[0], v.shape[1] - w.shape[1], w.shape[2])], dim=1)
        if w.shape != v.shape:
            raise ValueError(f"{path}: {k} is {tuple(w.shape)}, the generator's is {tuple(v.shape)}")
        own[k] = w
    g.load_state_dict(own)
    log.info("initialised the generator from %s", path)


@torch.no_grad()
def validate(g: Generator, val: tuple[torch.Tensor, ...], layout: Layout, pos_std: torch.Tensor, w: LossWeights) -> dict[str, float]:
    """Validation losses of the model, and of the interpolation it starts from."""
    g.eval()
    motion, target, mask, ref, present, cols = val
    out, raw_z = g.forward_raw(motion, mask)
    tz = (target - g.mean) / g.std
    terms = reconstruction_losses(out, raw_z, target, tz, mask[..., 0], ref, layout.parents, layout.root, pos_std, w, present, cols)
    interp = g.interpolate(motion, mask[..., 0])
    iz = (interp - g.mean) / g.std
    base = reconstruction_losses(interp, iz, target, tz, mask[..., 0], ref, layout.parents, layout.root, pos_std, w, present, cols)
    g.train()
    res = {f"val_{k}": float(v) for k, v in terms.items()}
    res.update({f"interp_{k}": float(base[k]) for k in ("mask", "pos", "grot")})
    return res


def fake_image(out: torch.Tensor, tz: torch.Tensor, cols: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """The generated images (B, T, D) normalised as the discriminator sees them: the ground
    truth ``tz`` in the columns (B, D) a clip does not really have, since their stand-in values
    would tell real from fake, and no gradient should reach them."""
    return torch.where(cols[:, None, :] > 0.5, (out - mean) / std, tz)


def generator_adversarial(disc: nn.Module, fake_z: torch.Tensor, gap: torch.Tensor) -> torch.Tensor:
    """The generator's adversarial term on its normalised images: the discriminator, frozen
    for this pass so that only the generator collects gradients, is to call them real."""
    disc.requires_grad_(False)
    logits = disc(fake_z, gap)
    disc.requires_grad_(True)
    return F.binary_cross_entropy_with_logits(logits, torch.ones_like(logits))


def discriminator_step(dm: nn.Module, opt: torch.optim.Optimizer, real_z: torch.Tensor, fake_z: torch.Tensor, gap: torch.Tensor, weight: float) -> torch.Tensor:
    """One update of the discriminator on normalised real and generated images (B, T, D), gap
    (B, T); returns its weighted loss."""
    # One pass over real and fake together: DDP allows one forward per backward.
    logits = dm(torch.cat([real_z, fake_z.detach()]), torch.cat([gap, gap]))
    labels = torch.cat([torch.ones_like(logits[: len(real_z)]), torch.zeros_like(logits[len(real_z) :])])
    loss = weight * F.binary_cross_entropy_with_logits(logits, labels)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return loss


def train_generator(cfg: TrainConfig, model_cfg: GeneratorConfig) -> Path:
    d = setup(cfg.device, cfg.threads)
    torch.manual_seed(cfg.seed + d.rank)
    out = Path(cfg.out)
    layout, tr, va, held, cache = _samplers(
        cfg.cache, {"canvas": model_cfg.canvas}, seed=cfg.seed + 1000 * d.rank, weights=cfg.source_weights, augment=cfg.augment
    )
    tr.conditioning = cfg.conditioning if model_cfg.mask_channels >= 3 else Conditioning(keys=(1.0,), root_path=0.0)
    data = data_summary(cache)
    model_cfg.width, model_cfg.num_joints = layout.width, layout.num_joints
    g = Generator(model_cfg).to(d.device)
    disc = Discriminator(layout.width).to(d.device)
    opt_g = torch.optim.Adam(g.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, foreach=True)
    opt_d = torch.optim.Adam(disc.parameters(), lr=cfg.d_lr, betas=(0.5, 0.999))
    step, best, wall = 0, math.inf, 0.0
    ck_path = out / "last.pt"
    if cfg.resume and ck_path.exists():
        ck = torch.load(ck_path, map_location=d.device, weights_only=False)
        g.load_state_dict(ck["model"])
        disc.load_state_dict(ck["disc"])
        opt_g.load_state_dict(ck["opt_g"])
        opt_d.load_state_dict(ck["opt_d"])
        step, best = ck["step"], ck["best_val"]
        pos_std_np = ck["pos_std"]
        wall = float(ck.get("wall_s", 0.0))
        log.info("resumed from %s at step %d", ck_path, step)
    else:
        if cfg.init:
            init_generator(g, cfg.init)  # its normalisation too
        else:
            mean, std = normalisation(tr)
            g.set_normalisation(torch.from_numpy(mean), torch.from_numpy(std))
        pos_std_np = position_std(tr)
    if d.world > 1:
        # Every rank must start from rank 0's normalisation and weights.
        for t in [*g.state_dict().values(), *disc.state_dict().values()]:
            dist.broadcast(t, 0)
    pos_std = torch.from_numpy(pos_std_np).to(d.device)
    gm: nn.Module = nn.parallel.DistributedDataParallel(g) if d.world > 1 else g
    dm: nn.Module = nn.parallel.DistributedDataParallel(disc) if d.world > 1 else disc
    val = _to(fixed_windows(va, cfg.val_windows), d.device)
    # Generalisation measured while training: every held-out group's own fixed windows.
    held_val = {g: _to(fixed_windows(s, cfg.heldout_windows), d.device) for g, s in held.items()} if d.main else {}
    w = cfg.weights
    per_rank = max(1, cfg.batch // d.world)

    def checkpoint(path: Path) -> None:
        torch.save(
            {
                "model_config": asdict(model_cfg),
                "train_config": asdict(cfg),
                "layout": layout.to_json(),
                "model": g.state_dict(),
                "disc": disc.state_dict(),
                "opt_g": opt_g.state_dict(),
                "opt_d": opt_d.state_dict(),
                "pos_std": pos_std_np,
                "step": step,
                "best_val": best,
                "wall_s": wall + time.perf_counter() - t0,
                "data": data,
            },
            path,
        )

    if d.main:
        out.mkdir(parents=True, exist_ok=True)
    log_file = (out / "log.csv").open("a", newline="") if d.main else None
    writer = None
    t0 = time.perf_counter()
    bar = tqdm(total=cfg.steps, initial=step, desc="train generator", disable=not d.main, dynamic_ncols=True)
    g.train()
    while step < cfg.steps:
        lr = learning_rate(step, cfg.lr, cfg.warmup, cfg.lr_step, cfg.lr_gamma)
        for pg in opt_g.param_groups:
            pg["lr"] = lr
        motion, target, mask, ref, present, cols = _to(tr.sample(per_rank), d.device)
        gap = mask[..., 0]
        out_img, raw_z = gm(motion, mask, raw=True)
        tz = (target - g.mean) / g.std
        terms = reconstruction_losses(out_img, raw_z, target, tz, gap, ref, layout.parents, layout.root, pos_std, w, present, cols)
        loss = terms["total"]
        fake_z = fake_image(out_img, tz, cols, g.mean, g.std)
        if cfg.gan:
            adv = generator_adversarial(disc, fake_z, gap)
            loss = loss + w.adv * adv
            terms["adv"] = adv
        opt_g.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(g.parameters(), 1.0)
        opt_g.step()
        if cfg.gan:
            terms["disc"] = discriminator_step(dm, opt_d, tz, fake_z, gap, w.disc)
        step += 1
        bar.update(1)
        if d.main and step % 20 == 0:
            bar.set_postfix(loss=f"{float(terms['total'].detach()):.3f}", pos=f"{float(terms['pos'].detach()):.3f}", lr=f"{lr:.1e}")
        out_of_time = cfg.max_minutes > 0 and (time.perf_counter() - t0) > 60.0 * cfg.max_minutes
        if cfg.max_minutes > 0 and d.world > 1:
            # Every rank stops at the same step: rank 0's clock decides.
            flag = torch.tensor([int(out_of_time)], device=d.device)
            dist.broadcast(flag, 0)
            out_of_time = bool(flag.item())
        if d.main and (step % cfg.val_every == 0 or step == cfg.steps or out_of_time):
            row = {"step": step, "lr": lr, "wall_s": round(wall + time.perf_counter() - t0, 1)}
            row.update({k: round(float(v.detach()), 5) for k, v in terms.items()})
            row.update({k: round(v, 5) for k, v in validate(g, val, layout, pos_std, w).items()})
            for grp, hv in held_val.items():
                res = validate(g, hv, layout, pos_std, w)
                row.update({f"heldout[{grp}]_{k[4:]}": round(res[k], 5) for k in ("val_pos", "val_mask")})
                row[f"heldout[{grp}]_interp_pos"] = round(res["interp_pos"], 5)
            if writer is None and log_file is not None:
                writer = csv.DictWriter(log_file, fieldnames=list(row))
                if log_file.tell() == 0:
                    writer.writeheader()
            if writer is not None and log_file is not None:
                writer.writerow({k: row.get(k) for k in writer.fieldnames})
                log_file.flush()
            log.info("step %d val_pos %.4f (interp %.4f) val_mask %.4f", step, row["val_pos"], row["interp_pos"], row["val_mask"])
            score = row["val_pos"] + row["val_mask"]
            if score < best:
                best = score
                checkpoint(out / "best.pt")
            checkpoint(ck_path)
        if out_of_time:
            log.warning("stopping at step %d: --max-minutes %.0f reached", step, cfg.max_minutes)
            break
    bar.close()
    if log_file is not None:
        log_file.close()
    teardown()
    return out / "best.pt"


# ---------------------------------------------------------------------------- AIN


def ain_batch(sampler: WindowSampler, classes: tuple[int, ...], size: int) -> tuple[np.ndarray, np.ndarray]:
    """Real gaps cut from the data: context (B, 2C, D) and the class index (B,) of the gap."""
    labels = sampler.rng.integers(0, len(classes), size=size)
    canvas, _, mask, _, _ = sampler.windows(np.asarray(classes)[labels])
    known = mask[..., 1] > 0.5  # (B, T): 2C rows in every window
    return canvas[known].reshape(size, -1, canvas.shape[-1]).astype(np.float32), labels


def load_ain(path: str | Path, map_location: str = "cpu") -> tuple[AIN, Layout, dict]:
    ck = torch.load(path, map_location=map_location, weights_only=False)
    mc = dict(ck["model_config"])
    mc["classes"] = tuple(mc["classes"])
    if "points" in mc:  # AINs before 3.0 have no hint
        mc["points"] = tuple(mc["points"])
    model = AIN(AINConfig(**mc))
    model.load_state_dict(ck["model"])
    model.eval()
    return model, Layout.from_json(ck["layout"]), ck


def train_ain(cfg: AINTrainConfig, model_cfg: AINConfig) -> Path:
    d = setup(cfg.device, cfg.threads)
    torch.manual_seed(cfg.seed + d.rank)
    out = Path(cfg.out)
    layout, tr, va, _, cache = _samplers(cfg.cache, seed=cfg.seed + 1000 * d.rank, weights=cfg.source_weights, augment=cfg.augment)
    data = data_summary(cache)
    model_cfg.width = layout.width
    model_cfg.context = 2 * layout.context
    model_cfg.points = layout.position_columns
    model = AIN(model_cfg).to(d.device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step, best = 0, math.inf
    ck_path = out / "last.pt"
    if cfg.resume and ck_path.exists():
        ck = torch.load(ck_path, map_location=d.device, weights_only=False)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        step, best = ck["step"], ck["best_val"]
    else:
        x, _ = ain_batch(tr, model_cfg.classes, 2048)
        flat = x.reshape(-1, x.shape[-1])
        q = 4 * layout.num_joints
        std = flat.std(0)
        std[:q] = np.maximum(std[:q], 0.05)
        std[q:] = np.maximum(std[q:], 2.0)
        model.set_normalisation(torch.from_numpy(flat.mean(0)), torch.from_numpy(std))
    if d.world > 1:
        for t in model.state_dict().values():
            dist.broadcast(t, 0)
    mm: nn.Module = nn.parallel.DistributedDataParallel(model) if d.world > 1 else model
    vx, vy = ain_batch(va, model_cfg.classes, cfg.val_windows)
    vx_t, vy_t = torch.from_numpy(vx).to(d.device), torch.from_numpy(vy).to(d.device)
    if d.main:
        out.mkdir(parents=True, exist_ok=True)
    log_file = (out / "log.csv").open("a", newline="") if d.main else None
    t0 = time.perf_counter()
    per_rank = max(1, cfg.batch // d.world)
    bar = tqdm(total=cfg.steps, initial=step, desc="train AIN", disable=not d.main, dynamic_ncols=True)
    model.train()
    while step < cfg.steps:
        x, y = ain_batch(tr, model_cfg.classes, per_rank)
        logits = mm(torch.from_numpy(x).to(d.device))
        loss = F.cross_entropy(logits, torch.from_numpy(y).to(d.device))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        bar.update(1)
        if d.main and (step % cfg.val_every == 0 or step == cfg.steps):
            model.eval()
            with torch.no_grad():
                vl = model(vx_t)
                vloss = float(F.cross_entropy(vl, vy_t))
                acc = float((vl.argmax(-1) == vy_t).float().mean())
            model.train()
            bar.set_postfix(loss=f"{float(loss.detach()):.3f}", val_acc=f"{acc:.3f}")
            if log_file is not None:
                log_file.write(f"{step},{float(loss.detach()):.5f},{vloss:.5f},{acc:.4f},{time.perf_counter() - t0:.1f}\n")
                log_file.flush()
            ck = {
                "model_config": asdict(model_cfg),
                "train_config": asdict(cfg),
                "layout": layout.to_json(),
                "model": model.state_dict(),
                "opt": opt.state_dict(),
                "step": step,
                "best_val": min(best, vloss),
                "val_accuracy": acc,
                "data": data,
            }
            if vloss < best:
                best = vloss
                torch.save(ck, out / "best.pt")
            torch.save(ck, ck_path)
    bar.close()
    if log_file is not None:
        log_file.close()
    teardown()
    return out / "best.pt"
