"""The ``dmin`` console script.

Each subsystem registers its own subcommands; heavy imports (torch, onnxruntime) happen inside
the command functions so that ``dmin --help`` stays fast and the service never imports torch.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable

Register = Callable[[argparse._SubParsersAction], None]


def _registrars() -> list[Register]:
    regs: list[Register] = []
    # Each module's ``register`` only adds parsers; it must not import torch at import time.
    for mod_name in ("dmin.motion.dataset", "dmin.training.cli", "dmin.export.cli", "dmin.evaluation.cli", "dmin.service.cli", "dmin.service.bulk_cli", "dmin.evaluation.render", "dmin.evaluation.rigs"):
        # Every subsystem ships in the wheel (torch is imported inside the train/export
        # commands), so a failing import is a bug to see, not a subcommand to hide.
        mod = __import__(mod_name, fromlist=["register"])
        regs.append(mod.register)
    return regs


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dmin", description="Motion in-betweening: data, training, export, evaluation and the service.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    for register in _registrars():
        register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    rc = args.func(args)
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
