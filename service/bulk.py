"""Bulk transitions (``dmin batch``): the rows of a job and the worker that runs them.

A job is a list of :class:`Row` (one transition each: two BVH files, an optional length and
request options), read from a manifest (CSV or JSON lines) or made from a folder of clips
(:func:`folder_rows`). A :class:`Worker` holds one model session (the service's own
:class:`~dmin.service.engine.Engine` and :class:`~dmin.service.pipeline.Pipeline`, no HTTP) and
runs a chunk of :class:`Task` through ``Pipeline.interpolate_batch`` exactly as ``POST
/interpolate/batch`` runs the items of one body; each row comes back as an :class:`Outcome`,
failed ones with their error, never as an exception. Driving the workers (processes or Ray),
resuming and the results table are in :mod:`dmin.service.bulk_job`.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import socket
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    from dmin.service.settings import Settings

log = logging.getLogger(__name__)

# The request fields a row may set in ``options`` (frames has its own column; the output is
# always BVH, in the before clip's skeleton).
OPTION_KEYS = frozenset({"method", "ik", "include_context", "joint_map", "self_check"})
COLUMNS = ("before", "after", "frames", "options", "name")
Pairs = Literal["all", "consecutive"]


class ManifestError(ValueError):
    """The manifest as a whole cannot be read (missing file, bad header): the job cannot start."""


@dataclass(frozen=True)
class Row:
    """One transition of a job. ``index``: 0-based position in the manifest; ``name``: the
    output file (a plain ``.bvh`` file name, unique in the job); ``error``: why the row cannot
    run (it is reported, the job goes on)."""

    index: int
    before: Path | None
    after: Path | None
    frames: int | None = None
    options: dict[str, Any] = field(default_factory=dict)
    name: str = ""
    error: str | None = None


@dataclass(frozen=True)
class Task:
    """A row as a worker runs it: the clips' BVH texts and the request fields."""

    index: int
    before: str
    after: str
    frames: int | None
    options: dict[str, Any]


@dataclass(frozen=True)
class Outcome:
    """What a worker returns for a task: ``bvh`` (the transition, as ``dmin interpolate`` writes
    it) or ``error`` (``"code: message"``); ``ms``: the row's share of its chunk's wall time;
    ``worker``: ``host:pid`` of the process that ran it."""

    index: int
    bvh: str | None = None
    frames: int | None = None
    frames_source: str = ""
    method: str = ""
    ik_applied: bool = False
    ms: float = 0.0
    error: str | None = None
    worker: str = ""
    self_check: str = ""  # the method the self-check chose, "" where it did not run


def worker_settings(settings: Settings, batch_threads: int = 1) -> Settings:
    """The service's settings (the ``DMIN_*`` variables: model files, limits, threads) as a
    worker runs them: the server's, but with its own number of batch threads (a worker's share
    of the cores). Settings pickle, so they travel to worker processes and Ray actors."""
    return settings.model_copy(update={"batch_threads": batch_threads})


# ---------------------------------------------------------------- manifest


def _frames(v: Any, where: str) -> int | None:
    if v is None or (isinstance(v, str) and not v.strip()):
        return None
    if isinstance(v, str) and v.strip().isascii() and v.strip().isdigit():
        v = int(v.strip())
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ValueError(f"{where}: frames must be a positive integer, got {v!r}")
    return v


def _options(v: Any, where: str) -> dict[str, Any]:
    if v is None or (isinstance(v, str) and not v.strip()):
        return {}
    if isinstance(v, str):
        try:
            v = json.loads(v)
        except ValueError as exc:
            raise ValueError(f"{where}: options is not JSON: {exc}") from None
    if not isinstance(v, dict):
        raise ValueError(f"{where}: options must be a JSON object")
    unknown = sorted(set(v) - OPTION_KEYS)
    if unknown:
        raise ValueError(f"{where}: unknown options {unknown} (allowed: {sorted(OPTION_KEYS)})")
    return v


def _name(v: Any, index: int, before: Path | None, after: Path | None, where: str) -> str:
    if v is None or (isinstance(v, str) and not v.strip()):
        b = before.stem if before else "before"
        a = after.stem if after else "after"
        return f"{index:06d}-{b}-{a}.bvh"
    if not isinstance(v, str) or "/" in v or "\\" in v or v.strip() in (".", "..") or v != v.strip():
        raise ValueError(f"{where}: name must be a plain file name, got {v!r}")
    return v if v.lower().endswith(".bvh") else v + ".bvh"


def _path(v: Any, base: Path, col: str, where: str) -> Path:
    if not isinstance(v, str) or not v.strip():
        raise ValueError(f"{where}: {col} is missing")
    p = Path(v.strip())
    return p if p.is_absolute() else base / p


def make_row(index: int, rec: dict[str, Any], base: Path, where: str) -> Row:
    """One manifest record -> a Row; a record that cannot run becomes a Row with ``error``."""
    before = after = None
    try:
        unknown = sorted(set(rec) - set(COLUMNS))
        if unknown:
            raise ValueError(f"{where}: unknown fields {unknown} (allowed: {list(COLUMNS)})")
        before = _path(rec.get("before"), base, "before", where)
        after = _path(rec.get("after"), base, "after", where)
        return Row(
            index,
            before,
            after,
            _frames(rec.get("frames"), where),
            _options(rec.get("options"), where),
            _name(rec.get("name"), index, before, after, where),
        )
    except ValueError as exc:
        return Row(index, before, after, name=f"{index:06d}-invalid.bvh", error=f"bad_row: {exc}")


def read_manifest(path: Path) -> list[Row]:
    """Rows of a CSV (header: before, after[, frames, options, name]) or JSON lines manifest
    (``.jsonl``/``.ndjson``/``.json``, or a first character ``{``); relative paths are taken
    from the manifest's folder. A bad row is a Row with ``error``; only an unreadable file or
    CSV header raises :class:`ManifestError`."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise ManifestError(f"cannot read manifest {path}: {exc}") from None
    base = path.parent
    if path.suffix.lower() in (".jsonl", ".ndjson", ".json") or text.lstrip().startswith("{"):
        return _json_lines(text, base, path.name)
    return _csv(text, base, path.name)


def _claim(row: Row, taken: set[str], where: str) -> Row:
    """A row whose output name an earlier row has is an error (it would overwrite that file)."""
    key = row.name.lower()  # case-insensitive file systems
    if row.error is None and key in taken:
        why = f"bad_row: {where}: name {row.name!r} is taken by an earlier row"
        return Row(row.index, row.before, row.after, name=f"{row.index:06d}-invalid.bvh", error=why)
    taken.add(key)
    return row


def _json_lines(text: str, base: Path, label: str) -> list[Row]:
    rows: list[Row] = []
    taken: set[str] = set()
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        where = f"{label} line {lineno}"
        try:
            rec = json.loads(line)
        except ValueError as exc:
            rec = exc
        if not isinstance(rec, dict):
            why = f"not JSON: {rec}" if isinstance(rec, ValueError) else "not a JSON object"
            rows.append(_bad_row(len(rows), where, why))
            continue
        rows.append(_claim(make_row(len(rows), rec, base, where), taken, where))
    return rows


def _bad_row(index: int, where: str, why: str) -> Row:
    """A manifest line that is no row at all: reported in the results, never run."""
    return Row(index, None, None, name=f"{index:06d}-invalid.bvh", error=f"bad_row: {where}: {why}")


def _csv(text: str, base: Path, label: str) -> list[Row]:
    reader = csv.DictReader(text.splitlines())
    header = [h.strip() for h in (reader.fieldnames or [])]
    if "before" not in header or "after" not in header:
        raise ManifestError(f"{label}: the CSV header must name before and after, got {header}")
    unknown = sorted(set(header) - set(COLUMNS))
    if unknown:
        raise ManifestError(f"{label}: unknown columns {unknown} (allowed: {list(COLUMNS)})")
    reader.fieldnames = header
    rows: list[Row] = []
    taken: set[str] = set()
    for rec in reader:
        if not any((v or "").strip() for k, v in rec.items() if k is not None):
            continue  # a blank line
        where = f"{label} line {reader.line_num}"
        if None in rec:  # more cells than header columns
            rows.append(_bad_row(len(rows), where, "too many cells"))
            continue
        rows.append(_claim(make_row(len(rows), dict(rec), base, where), taken, where))
    return rows


def folder_rows(folder: Path, pairs: Pairs) -> list[Row]:
    """Rows between the ``*.bvh`` files of a folder, by name: ``consecutive`` (each clip into
    the next one, n - 1 rows) or ``all`` (every ordered pair of two different clips, n (n - 1))."""
    clips = sorted(p for p in folder.glob("*.bvh") if p.is_file())
    if pairs == "consecutive":
        pairs_ = list(zip(clips, clips[1:], strict=False))
    elif pairs == "all":
        pairs_ = [(a, b) for a in clips for b in clips if a != b]
    else:
        raise ValueError(f"pairs must be 'all' or 'consecutive', got {pairs!r}")
    return [Row(i, a, b, name=_name(None, i, a, b, "")) for i, (a, b) in enumerate(pairs_)]


def with_defaults(rows: Iterable[Row], frames: int | None, options: dict[str, Any]) -> list[Row]:
    """The job-wide length and options (the command line's) under each row's own."""
    out = []
    for r in rows:
        out.append(
            Row(
                r.index,
                r.before,
                r.after,
                r.frames if r.frames is not None else frames,
                {**options, **r.options},
                r.name,
                r.error,
            )
        )
    return out


# ---------------------------------------------------------------- worker


def _error(exc: BaseException) -> str:
    from dmin.service.errors import APIError
    from dmin.service.runner import InternalError

    if isinstance(exc, APIError):
        return f"{exc.code}: {exc.message}"
    if isinstance(exc, InternalError):
        exc = exc.original
    return f"internal_error: {type(exc).__name__}: {exc}"


class Worker:
    """One model session (the service's Engine and Pipeline, built once), for chunks of tasks."""

    def __init__(self, settings: Settings) -> None:
        from dmin.service.state import ServiceState

        # The server's own construction of the engine and pipeline (limits, gates, threads), so
        # that a row gives what POST /interpolate gives.
        state = ServiceState(settings)
        state.load()
        assert state.engine is not None and state.pipeline is not None
        state.engine.warm_up()
        self.engine, self.pipeline = state.engine, state.pipeline

    def close(self) -> None:
        """Shut the engine's thread pools down (a worker process's own Worker lives as long as
        the process)."""
        self.engine.close()

    def __enter__(self) -> Worker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def run(self, tasks: list[Task]) -> list[Outcome]:
        """One outcome per task, in order. The valid ones run as one ``interpolate_batch`` call
        (clips sent by several tasks are parsed once, as in ``POST /interpolate/batch``)."""
        from dmin.service.schemas import BVHClip, InterpolateRequest
        from pydantic import ValidationError

        t0 = time.perf_counter()
        reqs: list[InterpolateRequest] = []
        slots: list[int] = []
        results: list[Any] = [None] * len(tasks)
        for k, t in enumerate(tasks):
            try:
                req = InterpolateRequest(
                    before=BVHClip(bvh=t.before),
                    after=BVHClip(bvh=t.after),
                    frames=t.frames,
                    output="bvh",
                    **t.options,
                )
            except ValidationError as exc:
                e = exc.errors(include_url=False)[0]
                results[k] = f"validation_error: {'.'.join(str(x) for x in e['loc'])}: {e['msg']}"
                continue
            except Exception as exc:  # a task that cannot become a request is that row's error
                results[k] = _error(exc)
                continue
            reqs.append(req)
            slots.append(k)
        if reqs:
            try:
                done = self.pipeline.interpolate_batch(reqs, batch_request=True)
            except Exception as exc:  # the pipeline reports per item; this is a fault of the chunk
                log.exception("a chunk of %d rows failed", len(reqs))
                done = [exc] * len(reqs)
            for k, r in zip(slots, done, strict=True):
                results[k] = r
        ms = 1000.0 * (time.perf_counter() - t0) / max(1, len(tasks))
        me = f"{socket.gethostname()}:{os.getpid()}"
        out = []
        for t, r in zip(tasks, results, strict=True):
            if isinstance(r, str):
                out.append(Outcome(t.index, ms=ms, error=r, worker=me))
            elif isinstance(r, BaseException):
                out.append(Outcome(t.index, ms=ms, error=_error(r), worker=me))
            else:
                out.append(
                    Outcome(
                        t.index, r.bvh, r.frames, r.frames_source, r.method, r.ik_applied, ms, worker=me,
                        self_check=r.self_check.method if r.self_check is not None else "",
                    )  # fmt: skip
                )
        return out
