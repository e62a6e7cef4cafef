"""Running a bulk job: resume, chunks, a backend of workers, the outputs and the results table.

:func:`run_job` skips the rows whose output file is already there (an interrupted job resumes
where it stopped), reads each clip file once per job (an LRU cache: all-pairs jobs send every
clip many times), sends chunks of consecutive rows to a backend and writes what comes back as it
comes: the row's BVH (atomically, so a half-written file is never taken for a done row), one
line of ``results.jsonl`` per row, and at the end ``results.csv``, one line per manifest row.

A backend is ``chunks -> outcome lists`` in any order: :func:`local_backend` (N processes, one
:class:`~dmin.service.bulk.Worker` each) or :func:`dmin.service.bulk_ray.ray_backend`.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import os
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dmin.service.bulk import Outcome, Row, Task, Worker

if TYPE_CHECKING:
    from dmin.service.settings import Settings

log = logging.getLogger(__name__)

RESULTS_LOG = "results.jsonl"
RESULTS_TABLE = "results.csv"
FIELDS = (
    "row",
    "name",
    "before",
    "after",
    "status",
    "frames",
    "frames_source",
    "method",
    "ik_applied",
    "self_check",
    "ms",
    "worker",
    "error",
)
CLIP_CACHE = 512  # clip texts kept by the driver (a library's clips recur over many rows)

Backend = Callable[[Iterable[list[Task]]], Iterator[list[Outcome]]]


@dataclass(frozen=True)
class Summary:
    """rows: in the job; written: this run; skipped: already there; failed: with an error;
    seconds: the wall time of this run."""

    rows: int
    written: int
    skipped: int
    failed: int
    seconds: float

    @property
    def per_second(self) -> float:
        """Transitions written per second of this run."""
        return self.written / self.seconds if self.seconds > 0 else 0.0


# ---------------------------------------------------------------- backends


_WORKER: Worker | None = None  # the one model session of a worker process


def _init_process(settings: Settings) -> None:
    global _WORKER
    _WORKER = Worker(settings)


def _run_in_process(tasks: list[Task]) -> list[Outcome]:
    assert _WORKER is not None, "the worker process was not initialised"
    return _WORKER.run(tasks)


def failed(tasks: list[Task], exc: BaseException) -> list[Outcome]:
    """Every row of a chunk whose worker failed as a whole (reported; the job goes on)."""
    return [Outcome(t.index, error=f"worker_failed: {type(exc).__name__}: {exc}") for t in tasks]


def local_backend(settings: Settings, workers: int) -> Backend:
    """``workers`` processes on this machine, one model session each; 1 runs in this process.
    At most two chunks per process are in flight (bounded memory, busy workers)."""

    def run(chunks: Iterable[list[Task]]) -> Iterator[list[Outcome]]:
        if workers <= 1:
            with Worker(settings) as w:
                for c in chunks:
                    yield w.run(c)
            return
        import multiprocessing

        # spawn, not fork: the driver has threads (the progress bar's) that fork would copy.
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(
            workers, mp_context=ctx, initializer=_init_process, initargs=(settings,)
        ) as pool:
            it = iter(chunks)
            running: dict[Future[list[Outcome]], list[Task]] = {}

            def fill() -> None:
                while len(running) < 2 * workers:
                    c = next(it, None)
                    if c is None:
                        return
                    try:
                        running[pool.submit(_run_in_process, c)] = c
                    except Exception as exc:  # a broken pool: report the chunk, keep draining
                        running[_done_with(exc)] = c

            fill()
            while running:
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                for f in done:
                    c = running.pop(f)
                    exc = f.exception()
                    yield failed(c, exc) if exc is not None else f.result()
                fill()

    return run


def _done_with(exc: BaseException) -> Future[list[Outcome]]:
    f: Future[list[Outcome]] = Future()
    f.set_exception(exc)
    return f


# ---------------------------------------------------------------- the job


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _previous(out_dir: Path) -> dict[str, dict[str, Any]]:
    """The last record of each output name in an earlier run's results.jsonl."""
    recs: dict[str, dict[str, Any]] = {}
    p = out_dir / RESULTS_LOG
    if not p.is_file():
        return recs
    for line in p.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            rec = json.loads(line)
        except ValueError:  # a line cut short when a run was killed
            continue
        if isinstance(rec, dict) and isinstance(rec.get("name"), str):
            recs[rec["name"]] = rec
    return recs


def _record(row: Row, status: str, out: Outcome | None = None, error: str | None = None) -> dict[str, Any]:
    rec: dict[str, Any] = {f: None for f in FIELDS}
    rec.update(
        row=row.index, name=row.name, before=str(row.before or ""), after=str(row.after or ""), status=status
    )
    if out is not None and out.error is None:
        o = asdict(out)
        rec.update({k: o[k] for k in ("frames", "frames_source", "method", "ik_applied", "self_check")})
    if out is not None:
        rec["ms"] = round(out.ms, 3)
        rec["worker"] = out.worker or None
        error = error or out.error
    rec["error"] = error
    return rec


def _chunks(rows: list[Row], size: int, fails: deque[tuple[Row, str]]) -> Iterator[list[Task]]:
    """Tasks of ``size`` consecutive rows (they share clips); rows whose files cannot be read
    go to ``fails`` instead."""

    @lru_cache(maxsize=CLIP_CACHE)
    def text(path: Path) -> str:
        return path.read_text(encoding="utf-8-sig")

    chunk: list[Task] = []
    for r in rows:
        assert r.before is not None and r.after is not None
        try:
            t = Task(r.index, text(r.before), text(r.after), r.frames, r.options)
        except (OSError, UnicodeDecodeError) as exc:
            fails.append((r, f"unreadable: {exc}"))
            continue
        chunk.append(t)
        if len(chunk) >= size:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


def run_job(
    rows: list[Row], out_dir: Path, backend: Backend, chunk_size: int = 32, progress: bool = True
) -> Summary:
    """Run ``rows`` into ``out_dir`` (one ``row.name`` BVH each, results.jsonl, results.csv).
    Rows whose output exists are skipped; a failed row is recorded and retried on the next run."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    prev = _previous(out_dir)
    table: dict[int, dict[str, Any]] = {}
    todo: list[Row] = []
    for r in rows:
        if r.error is not None:
            table[r.index] = _record(r, "error", error=r.error)
        elif (out_dir / r.name).is_file():
            old = prev.get(r.name)
            table[r.index] = {**(old or _record(r, "skipped")), "row": r.index, "status": "skipped"}
        else:
            todo.append(r)
    skipped = sum(1 for v in table.values() if v["status"] == "skipped")
    if skipped:
        log.info("resuming: %d of %d rows are already written", skipped, len(rows))
    by_index = {r.index: r for r in todo}
    fails: deque[tuple[Row, str]] = deque()
    written = 0
    with (
        open(out_dir / RESULTS_LOG, "a", encoding="utf-8") as results,
        tqdm(total=len(todo), unit="row", disable=not progress, desc="dmin batch") as bar,
    ):

        def note(rec: dict[str, Any]) -> None:
            table[rec["row"]] = rec
            results.write(json.dumps(rec) + "\n")

        for outcomes in backend(_chunks(todo, chunk_size, fails)):
            for o in outcomes:
                row = by_index[o.index]
                if o.bvh is not None:
                    try:
                        _write_atomic(out_dir / row.name, o.bvh)
                        written += 1
                        note(_record(row, "ok", o))
                    except OSError as exc:
                        note(_record(row, "error", o, f"write_failed: {exc}"))
                else:
                    note(_record(row, "error", o))
            while fails:
                r, why = fails.popleft()
                note(_record(r, "error", error=why))
                bar.update(1)
            results.flush()
            bar.update(len(outcomes))
        while fails:  # unreadable rows after the last chunk
            r, why = fails.popleft()
            note(_record(r, "error", error=why))
            bar.update(1)
    write_table(out_dir / RESULTS_TABLE, [table[r.index] for r in rows if r.index in table])
    failed_n = sum(1 for v in table.values() if v["status"] == "error")
    s = Summary(len(rows), written, skipped, failed_n, time.perf_counter() - t0)
    log.info(
        "%d rows: %d written, %d skipped, %d failed in %.1f s (%.1f transitions/s)",
        s.rows,
        s.written,
        s.skipped,
        s.failed,
        s.seconds,
        s.per_second,
    )
    return s


def write_table(path: Path, records: list[dict[str, Any]]) -> None:
    """results.csv: FIELDS, one line per row, in manifest order."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(FIELDS), extrasaction="ignore")
    w.writeheader()
    for rec in records:
        w.writerow({k: ("" if rec.get(k) is None else rec[k]) for k in FIELDS})
    _write_atomic(path, buf.getvalue())
