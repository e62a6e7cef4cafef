"""Time the stages of one generator training step, and one AIN batch, on a dataset cache.

The step is ``training.train.train_generator``'s, stage by stage, with the shipped recipe's
settings (batch 32, the inner keys and root paths, the Hermite base, the GAN): drawing the
batch, the generator's forward pass, the losses, the backward pass, the optimiser, the
discriminator's update. Medians over ``--steps`` steps after ``--warmup``, in ms; the model is
freshly initialised (its cost does not depend on its weights).

    python -m scripts.bench_train --cache data/multi.npz --source-weights bandai=0.45,bandai-rt=0.2,reactidle=0.15,cmu=0.2
    python -m scripts.bench_train --cache data/multi.npz --threads 1
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict

import numpy as np
import torch
from dmin.motion.image import AIN_CLASSES
from dmin.training import train as T
from dmin.training.data import Augment
from dmin.training.losses import LossWeights, reconstruction_losses
from dmin.training.model import Discriminator, Generator, GeneratorConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", required=True)
    ap.add_argument("--source-weights", default="", help="NAME=W,... as for dmin train")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--speed", default="", help="MIN,MAX: the speed augmentation of the AIN's windows (the shipped AIN: 0.7,1.4)")
    ap.add_argument("--json", default="", help="also write the medians here")
    args = ap.parse_args()

    T.setup("cpu", args.threads)
    torch.manual_seed(0)
    weights = {k: float(v) for k, v in (kv.split("=") for kv in args.source_weights.split(",") if kv)}
    cfg = T.TrainConfig(cache=args.cache, source_weights=weights)
    mc = GeneratorConfig()
    layout, tr, _, _, _ = T._samplers(args.cache, {"canvas": mc.canvas}, seed=0, weights=weights, augment=cfg.augment)
    tr.conditioning = cfg.conditioning
    mc.width, mc.num_joints = layout.width, layout.num_joints
    g, disc = Generator(mc), Discriminator(layout.width)
    mean, std = T.normalisation(tr)
    g.set_normalisation(torch.from_numpy(mean), torch.from_numpy(std))
    pos_std = torch.from_numpy(T.position_std(tr))
    opt_g = torch.optim.Adam(g.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, foreach=True)
    opt_d = torch.optim.Adam(disc.parameters(), lr=cfg.d_lr, betas=(0.5, 0.999))
    w = LossWeights()
    times: dict[str, list[float]] = defaultdict(list)

    def clock(name: str, t: float) -> float:
        now = time.perf_counter()
        times[name].append(1000.0 * (now - t))
        return now

    g.train()
    for k in range(args.warmup + args.steps):
        t0 = t = time.perf_counter()
        motion, target, mask, ref, present, cols = T._to(tr.sample(cfg.batch), torch.device("cpu"))
        t = clock("sample", t)
        gap = mask[..., 0]
        out, raw_z = g(motion, mask, raw=True)
        t = clock("forward", t)
        tz = (target - g.mean) / g.std
        terms = reconstruction_losses(out, raw_z, target, tz, gap, ref, layout.parents, layout.root, pos_std, w, present, cols)
        fake_z = T.fake_image(out, tz, cols, g.mean, g.std)
        loss = terms["total"] + w.adv * T.generator_adversarial(disc, fake_z, gap)
        t = clock("losses", t)
        opt_g.zero_grad(set_to_none=True)
        loss.backward()
        t = clock("backward", t)
        torch.nn.utils.clip_grad_norm_(g.parameters(), 1.0)
        opt_g.step()
        t = clock("optimiser", t)
        T.discriminator_step(disc, opt_d, tz, fake_z, gap, w.disc)
        t = clock("discriminator", t)
        times["step"].append(1000.0 * (t - t0))
        if k < args.warmup:
            for v in times.values():
                v.clear()

    ain_tr = tr
    if args.speed:
        lo, hi = (float(x) for x in args.speed.split(","))
        ain_tr = T._samplers(args.cache, seed=0, weights=weights, augment=Augment(speed_min=lo, speed_max=hi))[1]
    for k in range(args.warmup + args.steps):
        t = time.perf_counter()
        T.ain_batch(ain_tr, AIN_CLASSES, T.AINTrainConfig().batch)
        if k >= args.warmup:
            clock("ain_batch", t)
    med = {k: round(float(np.median(v)), 2) for k, v in times.items()}
    for stage, ms in med.items():
        print(f"{stage:14s} {ms:8.2f} ms")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "median_ms": med}, f, indent=1)


if __name__ == "__main__":
    main()
