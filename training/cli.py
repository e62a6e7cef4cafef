"""``dmin train generator|ain``: argument parsing only; torch is imported by the command."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from dmin.training.data import Augment

_LOSSES = ("mask", "overlap", "smooth", "bpe", "ssim", "grot", "adv", "pos")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the generator or AIN (needs the train extra)")
    tsub = p.add_subparsers(dest="what", required=True)

    g = tsub.add_parser("generator", help="train the DMIN generator + PatchGAN")
    _common(g, steps=8500, batch=32, out="runs/generator")
    g.add_argument("--lr", type=float, default=5e-4)
    g.add_argument("--warmup", type=int, default=200, help="linear warm-up steps")
    g.add_argument("--lr-step", type=int, default=3500, help="halve the learning rate every N batches (the paper: 10k of 100k; scaled to our 8.5k)")
    g.add_argument("--d-lr", type=float, default=2e-5)
    g.add_argument("--val-every", type=int, default=1000)
    g.add_argument("--max-minutes", type=float, default=0.0, help="stop with a checkpoint after this wall time")
    # Widths default to GeneratorConfig's (the shipped model's), which this module does not
    # import: it would pull in torch for `dmin --help`.
    g.add_argument("--channels", type=int, default=None, help="hourglass width at full resolution")
    g.add_argument("--levels", type=int, default=None, help="down-sampling steps")
    g.add_argument("--growth", type=float, default=None, help="channel growth per level")
    g.add_argument("--max-channels", type=int, default=None)
    g.add_argument("--no-adain", action="store_true", help="ablation: without the AdaIN branch")
    g.add_argument("--relu", action="store_true", help="ablation: ReLU instead of Swish in the residual blocks")
    g.add_argument("--unet", action="store_true", help="ablation: u-net merges (concat) instead of the hourglass")
    g.add_argument("--no-gan", action="store_true", help="ablation: without the discriminator")
    g.add_argument("--keys", default="0.5,0.25,0.15,0.1", metavar="P0,P1,P2,P3", help="probabilities of 0-3 random inner keys per training window")
    g.add_argument("--root-path", type=float, default=0.25, metavar="P", help="probability that a training window gets a root path")
    g.add_argument("--init", default="", metavar="PT|ONNX", help="fine-tune: start from this generator's weights (a checkpoint or an export)")
    g.add_argument("--tangent-frames", type=float, default=30.0, metavar="K",
                   help="the base the network corrects: a Hermite fill with the known rows' velocities (GeneratorConfig.tangent_frames; 0: linear, as models before 4.0)")  # fmt: skip
    g.add_argument("--base-gate", action="store_true", help="a second head that moves the fill between the Hermite and the linear base, per row and column (GeneratorConfig.base_gate)")
    g.add_argument("--plain", action="store_true", help="ablation: no inner keys or root paths (a two-channel mask, as models before 3.0)")
    for name in _LOSSES:
        g.add_argument(f"--w-{name}", type=float, default=None, help=f"weight of the {name} loss (0 disables it)")
    g.set_defaults(func=_run_generator)

    a = tsub.add_parser("ain", help="train AIN, the gap-length classifier")
    _common(a, steps=6000, batch=64, out="runs/ain")
    a.add_argument("--lr", type=float, default=1e-4)
    a.add_argument("--val-every", type=int, default=500)
    a.add_argument("--classes", default="5,25,45,65,85", help="gap classes in frames")
    a.add_argument("--hint", action="store_true", help="give the network the distance/speed estimate of the gap as an input")
    a.add_argument("--hint-width", type=float, default=None,
                   help="width of the estimate's likelihood over the classes, in log(1 + frames) (default: AINConfig.hint_width)")  # fmt: skip
    a.add_argument("--prior", action="store_true",
                   help="with --hint: add the estimate's log-likelihood to the logits, weighted by a learned trust (AINConfig.prior)")  # fmt: skip
    a.add_argument("--sharp-width", type=float, default=0.0,
                   help="with --prior: a second likelihood of the estimate at this narrower width, with its own trust (AINConfig.sharp_width)")  # fmt: skip
    a.set_defaults(func=_run_ain)


def _common(p: argparse.ArgumentParser, steps: int, batch: int, out: str) -> None:
    p.add_argument("--cache", required=True, help="dataset cache from `dmin data prepare`")
    p.add_argument("--out", default=out, help="run folder (checkpoints, log.csv)")
    p.add_argument("--steps", type=int, default=steps)
    p.add_argument("--batch", type=int, default=batch, help="global batch size")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="torch threads per process (0: cores / processes)")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--no-resume", action="store_true", help="start over even if the run folder has a checkpoint")
    p.add_argument(
        "--source-weights", default="", metavar="NAME=W,...",
        help="probability of drawing a window from each source of the cache (default: in proportion to their windows)",
    )  # fmt: skip
    p.add_argument("--mirror", action="store_true", help="augment: mirror half the windows left/right")
    p.add_argument("--speed", default="1,1", metavar="MIN,MAX", help="augment: play windows at a speed in [MIN, MAX] (e.g. 0.8,1.2)")
    p.add_argument("--yaw-jitter", type=float, default=0.0, metavar="DEG", help="augment: heading jitter after canonicalisation")


def _weights(text: str) -> dict[str, float]:
    out = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        name, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--source-weights: expected NAME=W, got {item!r}")
        out[name.strip()] = float(value)
    return out


def _augment(args: argparse.Namespace) -> Augment:
    from dmin.training.data import Augment

    lo, _, hi = args.speed.partition(",")
    return Augment(mirror=args.mirror, speed_min=float(lo), speed_max=float(hi or lo), yaw_deg=args.yaw_jitter)


def _run_generator(args: argparse.Namespace) -> int:
    from dmin.training.data import Conditioning
    from dmin.training.losses import LossWeights
    from dmin.training.model import GeneratorConfig
    from dmin.training.train import TrainConfig, train_generator

    weights = LossWeights()
    for name in _LOSSES:
        v = getattr(args, f"w_{name}")
        if v is not None:
            setattr(weights, name, v)
    cfg = TrainConfig(
        cache=args.cache, out=args.out, steps=args.steps, batch=args.batch, lr=args.lr, warmup=args.warmup, lr_step=args.lr_step,
        d_lr=args.d_lr, gan=not args.no_gan, max_minutes=args.max_minutes, val_every=args.val_every, seed=args.seed, threads=args.threads,
        device=args.device, resume=not args.no_resume, weights=weights,
        source_weights=_weights(args.source_weights), augment=_augment(args),
        conditioning=Conditioning(keys=tuple(float(p) for p in args.keys.split(",")), root_path=args.root_path),
        init=args.init,
    )  # fmt: skip
    widths = {k: getattr(args, k) for k in ("channels", "levels", "growth", "max_channels") if getattr(args, k) is not None}
    mc = GeneratorConfig(
        **widths, adain=not args.no_adain, swish=not args.relu, arch="unet" if args.unet else "hourglass",
        mask_channels=2 if args.plain else 3, tangent_frames=args.tangent_frames, base_gate=args.base_gate,
    )  # fmt: skip
    train_generator(cfg, mc)
    return 0


def _run_ain(args: argparse.Namespace) -> int:
    from dmin.training.model import AINConfig
    from dmin.training.train import AINTrainConfig, train_ain

    cfg = AINTrainConfig(
        cache=args.cache, out=args.out, steps=args.steps, batch=args.batch, lr=args.lr, val_every=args.val_every,
        seed=args.seed, threads=args.threads, device=args.device, resume=not args.no_resume,
        source_weights=_weights(args.source_weights), augment=_augment(args),
    )  # fmt: skip
    train_ain(cfg, AINConfig(classes=tuple(int(c) for c in args.classes.split(",")), hint=args.hint, prior=args.prior, sharp_width=args.sharp_width,
                             **({} if args.hint_width is None else {"hint_width": args.hint_width})))
    return 0

