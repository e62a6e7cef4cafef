"""``dmin export``: checkpoints -> ONNX artifacts (torch is imported by the command)."""

from __future__ import annotations

import argparse
import logging

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export the generator and/or AIN checkpoints to ONNX (needs the train extra)")
    p.add_argument("--generator", help="generator checkpoint (best.pt of `dmin train generator`)")
    p.add_argument("--ain", help="AIN checkpoint (best.pt of `dmin train ain`)")
    p.add_argument("--out", default="service/models", help="output folder for dmin-generator.onnx / dmin-ain.onnx")
    p.add_argument("--version", default="dev", help="model version string stored in the metadata")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate of the training data (stored in dmin.config)")
    p.add_argument("--random", metavar="BVH", help="instead: export small random-weight models for this BVH's skeleton (tests)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from dmin.export.onnx import export_ain, export_generator, random_models
    from dmin.motion.bvh import read_bvh
    from dmin.motion.image import Layout
    from dmin.training.train import load_ain, load_generator

    out = Path(args.out)
    if args.random:
        m = read_bvh(args.random)
        random_models(Layout.from_skeleton(m.names, m.parents, m.offsets), out)
        return 0
    if not (args.generator or args.ain):
        log.error("nothing to export: pass --generator and/or --ain (or --random BVH)")
        return 2
    if args.generator:
        g, layout, ck = load_generator(args.generator)
        extra = {"fps": args.fps, "train": ck.get("train_config"), "step": ck.get("step"), "wall_s": ck.get("wall_s")}
        export_generator(g, layout, out / "dmin-generator.onnx", args.version, extra, ck.get("data"))
    if args.ain:
        a, layout, ck = load_ain(args.ain)
        extra = {"fps": args.fps, "train": ck.get("train_config"), "step": ck.get("step"), "val_accuracy": ck.get("val_accuracy")}
        export_ain(a, layout, out / "dmin-ain.onnx", args.version, extra, ck.get("data"))
    return 0
