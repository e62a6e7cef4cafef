"""``dmin serve``, ``dmin interpolate`` and ``dmin predict-length``.

``interpolate`` and ``predict-length`` run offline, with no server, through the same
:class:`service.pipeline.Pipeline` as the HTTP routes. onnxruntime, FastAPI and uvicorn are
imported inside the command functions (``dmin --help`` stays fast).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import re
import signal
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from dmin.service.pipeline import Pipeline
    from dmin.service.selfcheck import Verdict

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help="run the HTTP service (FastAPI + onnxruntime)",
        description="Serve the DMIN models over HTTP. Settings come from DMIN_* environment variables "
        "(see docs/service.md); --host and --port override DMIN_HOST and DMIN_PORT.",
    )
    p.add_argument("--host", default=None, help="bind address (default DMIN_HOST or 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="port (default DMIN_PORT or 8000)")
    p.add_argument("--workers", type=int, default=None, help="server processes (default DMIN_WORKERS or 1)")
    p.set_defaults(func=_serve)

    p = sub.add_parser(
        "interpolate",
        help="generate a transition between two BVH clips (offline)",
        description="Write the transition between the last frame of BEFORE and the first frame of AFTER "
        "as a BVH in BEFORE's skeleton; the same code path as POST /interpolate.",
    )
    p.add_argument("before", type=Path, help="BVH clip before the gap")
    p.add_argument("after", type=Path, help="BVH clip after the gap")
    p.add_argument("-o", "--out", type=Path, required=True, help="output BVH")
    p.add_argument("--frames", type=int, default=None, help="transition length (default: the AIN chooses)")
    p.add_argument("--method", choices=("dmin", "slerp"), default="dmin")
    p.add_argument("--no-ik", dest="ik", action="store_false", help="skip the CCD leg fix")
    p.add_argument("--no-self-check", dest="self_check", action="store_false",
                   help="the generator's answer even where slerp did better on known gaps inside the clips")  # fmt: skip
    p.add_argument(
        "--include-context", action="store_true", help="write before + transition + after as one clip"
    )
    p.add_argument("--joint-map", type=Path, default=None, help="JSON file {clip joint: model joint}")
    p.add_argument(
        "--key",
        dest="keys",
        action="append",
        default=[],
        metavar="FRAME:BVH_FILE[:CLIP_FRAME]",
        help="a key inside the gap: transition frame FRAME (1..n, needs --frames) is the pose of frame "
        "CLIP_FRAME of BVH_FILE (0-based, negative from the end; default 0, its first), a clip of BEFORE's "
        "skeleton; repeatable",
    )
    p.add_argument(
        "--root-path",
        type=Path,
        default=None,
        metavar="FILE",
        help='JSON file: a root path, [{"frame": k, "position": [x, y, z]}, ...] or {"points": [...], '
        '"weight": w} (world positions of the trajectory joint; needs --frames)',
    )
    _model_args(p)
    p.set_defaults(func=_interpolate)

    p = sub.add_parser("predict-length", help="the AIN's transition length for two BVH clips (offline)")
    p.add_argument("before", type=Path)
    p.add_argument("after", type=Path)
    p.add_argument("--joint-map", type=Path, default=None, help="JSON file {clip joint: model joint}")
    _model_args(p)
    p.set_defaults(func=_predict_length)


def _model_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--generator",
        type=Path,
        default=None,
        help="generator ONNX (default DMIN_GENERATOR_PATH or the bundled one)",
    )
    p.add_argument(
        "--ain", type=Path, default=None, help="AIN ONNX (default DMIN_AIN_PATH or the bundled one)"
    )


def _settings(args: argparse.Namespace):  # Settings, imported lazily
    from dmin.service.settings import Settings

    over = {}
    for key, attr in (
        ("generator_path", "generator"),
        ("ain_path", "ain"),
        ("host", "host"),
        ("port", "port"),
        ("workers", "workers"),
    ):
        v = getattr(args, attr, None)
        if v is not None:
            over[key] = v
    return Settings(**over)


def _exit_cleanly(signum: int, frame: object) -> None:
    raise SystemExit(0)


def _serve(args: argparse.Namespace) -> int:
    import uvicorn

    settings = _settings(args)
    for path in (settings.generator_path, settings.ain_path):
        if not path.is_file():  # say it plainly, before uvicorn's startup traceback would
            sys.stderr.write(
                f"dmin serve: model file not found: {path}\n"
                "  set DMIN_GENERATOR_PATH and DMIN_AIN_PATH to the files `dmin export` wrote\n"
            )
            return 2
    # uvicorn shuts down gracefully on SIGTERM (in-flight requests finish) and then re-raises the
    # signal; with the default handler the process would die of it (status -15). A handler
    # that exits 0 makes a requested stop a clean one for supervisors (docker stop, systemd).
    signal.signal(signal.SIGTERM, _exit_cleanly)
    common: dict = {
        "host": settings.host,
        "port": settings.port,
        "log_level": settings.log_level.lower(),
        "access_log": False,
        "timeout_graceful_shutdown": 5,
    }
    if settings.workers == 1:
        # One process: concurrency comes from the micro-batcher and onnxruntime releasing the GIL.
        from dmin.service.app import create_app

        uvicorn.run(create_app(settings), **common)
        return 0
    # Worker processes build their app from the environment: pass the command-line overrides on
    # (the process count too: each sizes its micro-batcher by it).
    for key in ("generator_path", "ain_path", "host", "port", "workers"):
        os.environ[f"DMIN_{key.upper()}"] = str(getattr(settings, key))
    from dmin.service import workers

    if workers.supported():  # a listening socket per process: connections spread over them
        rest = {k: v for k, v in common.items() if k not in ("host", "port")}
        return workers.run(settings.host, settings.port, settings.workers, rest)
    uvicorn.run(workers.APP, factory=True, workers=settings.workers, **common)
    return 0


@contextlib.contextmanager
def _pipeline(args: argparse.Namespace, need_model: bool) -> Iterator[Pipeline]:
    """The pipeline of one command; its engine is closed when the command is done."""
    from dmin.service.clips import ClipLimits
    from dmin.service.engine import Engine, ModelLoadError
    from dmin.service.pipeline import Pipeline

    s = _settings(args)
    engine = None
    if need_model:
        try:
            engine = Engine(s.generator_path, s.ain_path, s.ort_intra_op_threads, s.ort_inter_op_threads)
        except ModelLoadError as exc:
            raise SystemExit(f"dmin: {exc}") from None
    try:
        yield Pipeline(engine, ClipLimits(s.max_frames, s.max_joints, s.max_body_bytes), s.max_gap, inplace=s.inplace_gate, self_check=s.self_check)
    finally:
        if engine is not None:
            engine.close()


def _read(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise SystemExit(f"dmin: cannot read {path}: {exc}") from None


def _read_json(path: Path) -> object:
    try:
        return json.loads(_read(path))
    except ValueError as exc:
        raise SystemExit(f"dmin: {path} is not JSON: {exc}") from None


def _joint_map(path: Path | None) -> dict[str, str] | None:
    if path is None:
        return None
    m = _read_json(path)
    if not isinstance(m, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in m.items()):
        raise SystemExit(f"dmin: {path} must hold a JSON object of joint names")
    return m


_FRAME_TIME = re.compile(r"^[ \t]*Frame[ \t]+Time[ \t]*:[^\n]*$", re.MULTILINE)


def _parse_key(spec: str) -> tuple[int, Path, int]:
    """``FRAME:BVH_FILE[:CLIP_FRAME]`` -> (frame, path, clip frame). A path that itself holds a
    colon is taken whole when it names a file."""
    head, sep, rest = spec.partition(":")
    try:
        frame = int(head)
    except ValueError:
        frame = None
    if not sep or frame is None or not rest:
        raise SystemExit(f"dmin: --key {spec!r}: expected FRAME:BVH_FILE[:CLIP_FRAME], e.g. 15:pose.bvh:0")
    clip_frame = 0
    path, sep, tail = rest.rpartition(":")
    if sep and path and not Path(rest).is_file():
        try:
            clip_frame = int(tail)
        except ValueError:
            path = rest
    else:
        path = rest
    return frame, Path(path), clip_frame


def _frame_rows(text: str, num_frames: int, num_channels: int) -> list[str] | None:
    """The frame lines of a BVH text as the file writes its numbers (None: not laid out as
    ``num_frames`` rows of ``num_channels`` numbers)."""
    m = _FRAME_TIME.search(text.split("MOTION", 1)[-1])
    if m is None:
        return None
    toks = text.split("MOTION", 1)[-1][m.end() :].split()
    if len(toks) != num_frames * num_channels or num_channels == 0:
        return None
    return [" ".join(toks[k * num_channels : (k + 1) * num_channels]) for k in range(num_frames)]


def _keys(specs: list[str], before_text: str) -> list[dict] | None:
    """The request's ``keys`` from ``--key`` options: each the pose of one frame of a BVH clip
    of BEFORE's skeleton. Sent as that frame's line of the file when the clip has BEFORE's
    channel layout (the service reads it as it reads BEFORE), else as rotations and positions."""
    if not specs:
        return None
    from dmin.motion.bvh import BVHError, parse_bvh

    try:
        before = parse_bvh(before_text)
    except BVHError:
        return None  # the pipeline reports the before clip itself
    index = {n: j for j, n in enumerate(before.names)}
    out: list[dict] = []
    for spec in specs:
        frame, path, clip_frame = _parse_key(spec)
        text = _read(path)
        try:
            m = parse_bvh(text)
        except BVHError as exc:
            raise SystemExit(f"dmin: --key {spec!r}: {path}: {exc}") from None
        if not -m.num_frames <= clip_frame < m.num_frames:
            raise SystemExit(f"dmin: --key {spec!r}: {path} has {m.num_frames} frames (0..{m.num_frames - 1})")
        k = clip_frame % m.num_frames
        if set(m.names) != set(index):
            extra = sorted(set(m.names) ^ set(index))[:5]
            raise SystemExit(f"dmin: --key {spec!r}: {path} is not in BEFORE's skeleton (joints differ: {extra})")
        if m.names == before.names and m.channels == before.channels:
            rows = _frame_rows(text.replace("\r\n", "\n").replace("\r", "\n"), m.num_frames, sum(map(len, m.channels)))
            if rows is not None:
                out.append({"frame": frame, "bvh": rows[k]})
                continue
        order = [m.names.index(n) for n in before.names]
        rot, pos = m.lrot[k][order], m.lpos[k][order]
        key: dict = {"frame": frame, "rotations": rot.tolist(), "root_position": pos[0].tolist()}
        moving = {before.names[j]: pos[j].tolist() for j in range(1, before.num_joints) if before.has_positions(j)}
        if moving:
            key["joint_positions"] = moving
        out.append(key)
    return out


def _root_path(path: Path | None) -> dict | None:
    """``--root-path``: a JSON list of points or an object {"points", "weight"} (checked by the
    request model and the service, which name a bad point)."""
    if path is None:
        return None
    v = _read_json(path)
    if isinstance(v, list):
        return {"points": v}
    if isinstance(v, dict):
        return v
    raise SystemExit(f'dmin: {path} must hold a list of points or {{"points": [...], "weight": w}}')


def _validation_message(exc: Exception) -> str:
    """The first problem pydantic found; in keys or root_path, with where it is (keys[1].frame)."""
    err = exc.errors(include_url=False)[0]  # type: ignore[attr-defined]
    loc = err.get("loc", ())
    if not loc or loc[0] not in ("keys", "root_path"):
        return str(err["msg"])
    where = "".join(f"[{x}]" if isinstance(x, int) else f".{x}" for x in loc).lstrip(".")
    return f"{where}: {err['msg']}"


def _fail(exc: Exception) -> int:
    from dmin.service.errors import APIError

    if isinstance(exc, APIError):
        sys.stderr.write(f"dmin: {exc.message}\n")
        if exc.details:
            sys.stderr.write(f"  details: {json.dumps(exc.details)[:2000]}\n")
        return 2
    raise exc


def _checked(v: Verdict | None) -> str:
    """What the self-check found, for the summary line."""
    if v is None:
        return ""
    base = f", base {v.base_error:.3g}" if v.base_error is not None else ""
    return f", self-check: {v.method} (dmin {v.dmin_error:.3g}, slerp {v.slerp_error:.3g}{base})"


def _interpolate(args: argparse.Namespace) -> int:
    from dmin.service.errors import APIError
    from dmin.service.schemas import BVHClip, InterpolateRequest
    from pydantic import ValidationError

    # slerp with an explicit length needs no model at all.
    with _pipeline(args, need_model=not (args.method == "slerp" and args.frames is not None)) as pipeline:
        before_text = _read(args.before)
        try:
            req = InterpolateRequest(
                before=BVHClip(bvh=before_text),
                after=BVHClip(bvh=_read(args.after)),
                frames=args.frames,
                method=args.method,
                ik=args.ik,
                output="bvh",
                include_context=args.include_context,
                joint_map=_joint_map(args.joint_map),
                keys=_keys(args.keys, before_text),
                root_path=_root_path(args.root_path),
                self_check=args.self_check,
            )
        except ValidationError as exc:
            sys.stderr.write(f"dmin: {_validation_message(exc)}\n")
            return 2
        try:
            resp = pipeline.interpolate(req)
        except APIError as exc:
            return _fail(exc)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(resp.bvh or "")
        t = resp.timing_ms
        sys.stdout.write(
            f"{args.out}: {resp.frames} transition frames ({resp.frames_source}, {resp.method}"
            f"{', IK' if resp.ik_applied else ''}{_checked(resp.self_check)}) in {t['total']:.1f} ms\n"
        )
        return 0


def _predict_length(args: argparse.Namespace) -> int:
    from dmin.service.errors import APIError
    from dmin.service.schemas import BVHClip

    with _pipeline(args, need_model=True) as pipeline:
        try:
            r = pipeline.predict_length(
                BVHClip(bvh=_read(args.before)), BVHClip(bvh=_read(args.after)), _joint_map(args.joint_map)
            )
        except APIError as exc:
            return _fail(exc)
        sys.stdout.write(json.dumps(r.model_dump()) + "\n")
        return 0
