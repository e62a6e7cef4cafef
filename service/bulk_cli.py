"""``dmin batch``: many transitions from a manifest or a folder of clips, offline.

The work goes through the service's own pipeline (:mod:`dmin.service.bulk`), in local worker
processes or on Ray (``--ray``); the model is loaded inside the workers, never here.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "batch",
        help="generate many transitions: a manifest of BVH pairs, or a folder (offline, processes or Ray)",
        description="Write one BVH transition per row of SOURCE into OUT, with results.csv (frames, "
        "source, timing, error per row; results.jsonl as it goes). SOURCE is a CSV or JSON lines manifest "
        "(before, after[, frames, options, name]; paths relative to the manifest) or a folder of BVH files "
        "with --pairs. Rows already written in OUT are skipped, so an interrupted job resumes; a bad row "
        "is reported and the job goes on. Exit status 1 when any row failed.",
    )
    p.add_argument("source", type=Path, help="manifest (.csv, .jsonl) or folder of .bvh files")
    p.add_argument("-o", "--out", type=Path, required=True, help="output folder")
    p.add_argument(
        "--pairs",
        choices=("all", "consecutive"),
        default=None,
        help="with a folder: every ordered pair of clips, or each clip into the next (by name)",
    )
    p.add_argument(
        "--frames",
        type=int,
        default=None,
        help="transition length for rows without one (default: the AIN chooses)",
    )
    p.add_argument(
        "--method", choices=("dmin", "slerp"), default=None, help="for rows without one (default dmin)"
    )
    p.add_argument(
        "--no-ik",
        dest="ik",
        action="store_false",
        default=None,
        help="skip the CCD leg fix (rows without ik)",
    )
    p.add_argument(
        "--include-context",
        action="store_true",
        default=None,
        help="write before + transition + after (rows without it)",
    )
    p.add_argument(
        "--no-self-check",
        dest="self_check",
        action="store_false",
        default=None,
        help="the generator's answer even where slerp did better inside the clips (rows without self_check)",
    )
    p.add_argument(
        "-j",
        "--workers",
        dest="bulk_workers",
        type=int,
        default=None,
        help="worker processes, one model session each (default: one per available core; with --ray: one per cluster CPU)",
    )
    p.add_argument(
        "--chunk-size", type=int, default=32, help="rows per worker call, run as one batch (default 32)"
    )
    p.add_argument(
        "--ray",
        metavar="ADDRESS",
        default=None,
        help="run on Ray: auto, host:port, ray://host:port, or local (a private instance of --workers CPUs); "
        "needs the cluster extra",
    )
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    from dmin.service.cli import _model_args

    _model_args(p)
    p.set_defaults(func=_batch)


def _batch(args: argparse.Namespace) -> int:
    from dmin.service.bulk import ManifestError, folder_rows, read_manifest, with_defaults, worker_settings
    from dmin.service.bulk_job import local_backend, run_job
    from dmin.service.cli import _settings

    if args.frames is not None and args.frames < 1:
        sys.stderr.write("dmin batch: --frames must be at least 1\n")
        return 2
    if args.chunk_size < 1 or (args.bulk_workers is not None and args.bulk_workers < 1):
        sys.stderr.write("dmin batch: --chunk-size and --workers must be at least 1\n")
        return 2
    try:
        if args.source.is_dir():
            if args.pairs is None:
                sys.stderr.write("dmin batch: a folder needs --pairs all or --pairs consecutive\n")
                return 2
            rows = folder_rows(args.source, args.pairs)
        else:
            if args.pairs is not None:
                sys.stderr.write("dmin batch: --pairs is for a folder, not a manifest\n")
                return 2
            rows = read_manifest(args.source)
    except ManifestError as exc:
        sys.stderr.write(f"dmin batch: {exc}\n")
        return 2
    defaults = {
        k: v
        for k, v in (
            ("method", args.method), ("ik", args.ik), ("include_context", args.include_context), ("self_check", args.self_check),
        )  # fmt: skip
        if v is not None
    }
    rows = with_defaults(rows, args.frames, defaults)

    settings = _settings(args)
    for path in (settings.generator_path, settings.ain_path):
        if not path.is_file():  # before any worker starts, and in words
            sys.stderr.write(f"dmin batch: model file not found: {path}\n")
            return 2
    if args.ray is not None:
        from dmin.service.bulk_ray import ray_backend

        backend = ray_backend(args.ray, worker_settings(settings, batch_threads=1), args.bulk_workers)
    else:
        from dmin.service.offload import cores

        have = cores()
        n = args.bulk_workers or have
        # The cores left over by the processes run the forward passes of each one's batches.
        backend = local_backend(worker_settings(settings, batch_threads=max(1, have // n)), n)
    from dmin.service.engine import ModelLoadError

    try:
        s = run_job(rows, args.out, backend, args.chunk_size, args.progress)
    except ModelLoadError as exc:  # one in-process worker: a model that cannot load stops the job
        sys.stderr.write(f"dmin batch: {exc}\n")
        return 2
    sys.stdout.write(
        f"{args.out}: {s.rows} rows, {s.written} written, {s.skipped} already there, {s.failed} failed "
        f"({s.seconds:.1f} s, {s.per_second:.1f} transitions/s); see {args.out / 'results.csv'}\n"
    )
    return 1 if s.failed else 0
