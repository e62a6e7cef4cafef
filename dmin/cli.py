"""The ``dmin`` console script.

Each subsystem registers its own subcommands; heavy imports (torch, onnxruntime) happen inside
the command functions so that ``dmin --help`` stays fast and the service never imports torch.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Callable

Register = Callable[[argparse._SubParsersAction], None]


# The subcommands of the dmin-train distribution (train/: torch), which a service install lacks.
_TRAIN_COMMANDS = {"dmin.training.cli": "train", "dmin.export.cli": "export"}
_SUBSYSTEMS = (
    "dmin.motion.dataset",
    *_TRAIN_COMMANDS,
    "dmin.evaluation.cli",
    "dmin.service.cli",
    "dmin.service.bulk_cli",
    "dmin.evaluation.render",
    "dmin.evaluation.rigs",
)


def _registrars() -> list[Register]:
    regs: list[Register] = []
    # Each module's ``register`` only adds parsers; it must not import torch at import time.
    for mod_name in _SUBSYSTEMS:
        try:
            mod = importlib.import_module(mod_name)
        except ModuleNotFoundError as exc:
            # Only the package itself being absent is the service install; any other failing
            # import is a bug to see, not a subcommand to hide.
            if mod_name not in _TRAIN_COMMANDS or exc.name != mod_name.rpartition(".")[0]:
                raise
            regs.append(_missing(_TRAIN_COMMANDS[mod_name]))
            continue
        regs.append(mod.register)
    return regs


def _missing(command: str) -> Register:
    """A stand-in for a subcommand of dmin-train that says how to install it."""

    def run(args: argparse.Namespace) -> int:
        sys.stderr.write(
            f"dmin {command}: needs the training install (torch), which this installation lacks.\n"
            "  from a checkout of DMIN-serve: pip install -e '.[train]' -e ./train\n"
        )
        return 2

    def register(sub: argparse._SubParsersAction) -> None:
        # Takes any arguments (none is an option to it), so that every use gets the message.
        p = sub.add_parser(command, help="(not installed: needs dmin-train)", add_help=False, prefix_chars="\0")
        p.add_argument("rest", nargs="*")
        p.set_defaults(func=run)

    return register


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
