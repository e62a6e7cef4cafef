"""dmin batch (service.bulk, service.bulk_job, service.bulk_ray): manifests, bad rows reported
and not fatal, resume, the outputs against POST /interpolate, two local processes and a local
Ray instance (the cluster extra, which ``make test`` installs: the Ray test fails rather than
skip without it).

Clips: the bundled walk/wave pair and the Bandai fixtures (the same skeleton), and a CMU
fixture for a skeleton mismatch. The model: the shared ``onnx_pair`` fixture.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from dmin.motion.bvh import parse_bvh, read_bvh
from dmin.service.bulk import (
    ManifestError,
    Outcome,
    Row,
    Task,
    folder_rows,
    read_manifest,
    with_defaults,
)
from dmin.service.bulk_job import RESULTS_TABLE, Backend, local_backend, run_job
from dmin.service.settings import Settings
from readiness import wait_ready

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "service" / "examples"
FIXTURES = Path(__file__).resolve().parent / "fixtures"
WALK, WAVE = EXAMPLES / "walk.bvh", EXAMPLES / "wave.bvh"
BANDAI = sorted((FIXTURES / "bandai").glob("*.bvh"))
CMU = FIXTURES / "cmu" / "salsa_01_cut.bvh"


@pytest.fixture(scope="module")
def settings(onnx_pair: tuple[Path, Path]) -> Settings:
    """The service settings of the workers (one batch thread each, as ``dmin batch -j 2``)."""
    # The test exports' random weights lose every self-check: the rows are the generator's.
    return Settings(generator_path=onnx_pair[0], ain_path=onnx_pair[1], batch_threads=1, self_check=False)


def _table(out: Path) -> list[dict[str, str]]:
    with open(out / RESULTS_TABLE, newline="") as f:
        return list(csv.DictReader(f))


def _rows(pairs: list[tuple[Path, Path]], frames: int | None = 10, **options: Any) -> list[Row]:
    return [
        Row(i, a, b, frames, dict(options), f"{i:06d}-{a.stem}-{b.stem}.bvh")
        for i, (a, b) in enumerate(pairs)
    ]


def _pairs() -> list[tuple[Path, Path]]:
    clips = [WALK, WAVE, *BANDAI]
    return [(a, b) for a, b in zip(clips, clips[1:] + clips[:1], strict=True)]


class Counting:
    """A backend wrapper that records which rows were sent to the workers."""

    def __init__(self, inner: Backend) -> None:
        self.inner = inner
        self.sent: list[int] = []

    def __call__(self, chunks: Iterable[list[Task]]) -> Iterator[list[Outcome]]:
        def seen() -> Iterator[list[Task]]:
            for c in chunks:
                self.sent += [t.index for t in c]
                yield c

        return self.inner(seen())


# ---------------------------------------------------------------- manifests


def test_csv_manifest(tmp_path: Path) -> None:
    clips = tmp_path / "clips"
    clips.mkdir()
    shutil.copy(WALK, clips / "walk.bvh")
    m = tmp_path / "job.csv"
    m.write_text(
        "before,after,frames,options,name\n"
        "clips/walk.bvh,clips/walk.bvh,30,,\n"
        f'{WALK},{WAVE},,"{{""method"": ""slerp"", ""ik"": false}}",mine\n'
        "\n"
        "clips/walk.bvh,,5,,\n"  # no after
        "clips/walk.bvh,clips/walk.bvh,0,,\n"  # frames out of range
        "clips/walk.bvh,clips/walk.bvh,x,,\n"
        'clips/walk.bvh,clips/walk.bvh,,"{""output"": ""json""}",\n'  # not an option a row sets
        "clips/walk.bvh,clips/walk.bvh,,{bad,\n"
        "clips/walk.bvh,clips/walk.bvh,,,a/b\n"  # a name with a folder
        "clips/walk.bvh,clips/walk.bvh,,,,extra\n"
        "clips/walk.bvh,clips/walk.bvh,,,MINE\n"  # the name of row 1 (on a case-insensitive disk)
    )
    rows = read_manifest(m)
    assert [r.index for r in rows] == list(range(10))
    good, named = rows[0], rows[1]
    assert (
        good.error is None and good.before == clips / "walk.bvh" and good.frames == 30 and good.options == {}
    )
    assert good.name == "000000-walk-walk.bvh"
    assert named.error is None and named.before == WALK and named.frames is None and named.name == "mine.bvh"
    assert named.options == {"method": "slerp", "ik": False}
    bad = {r.index: r.error for r in rows[2:]}
    assert all(e and e.startswith("bad_row: job.csv line ") for e in bad.values()), bad
    assert (
        "after is missing" in str(bad[2])
        and "positive integer" in str(bad[3])
        and "positive integer" in str(bad[4])
    )
    assert "unknown options ['output']" in str(bad[5]) and "not JSON" in str(bad[6])
    assert "plain file name" in str(bad[7]) and "too many cells" in str(bad[8]) and "is taken" in str(bad[9])
    assert len({r.name for r in rows}) == len(rows)


def test_json_lines_manifest(tmp_path: Path) -> None:
    m = tmp_path / "job.jsonl"
    lines = [
        {"before": str(WALK), "after": str(WAVE), "frames": 12, "options": {"include_context": True}},
        {"before": "walk.bvh", "after": "wave.bvh"},
        {"before": str(WALK), "after": str(WAVE), "frames": True},  # a bool is not a length
        {"before": str(WALK), "after": str(WAVE), "frame": 3},
        [1, 2],
    ]
    m.write_text("\n".join(json.dumps(x) for x in lines) + "\n\nnot json\n")
    rows = read_manifest(m)
    assert len(rows) == 6
    assert rows[0].frames == 12 and rows[0].options == {"include_context": True} and rows[0].error is None
    assert rows[1].before == tmp_path / "walk.bvh" and rows[1].frames is None
    assert "positive integer" in str(rows[2].error) and "unknown fields ['frame']" in str(rows[3].error)
    assert "not a JSON object" in str(rows[4].error) and "not JSON" in str(rows[5].error)
    assert "line 7" in str(rows[5].error)


def test_manifest_errors(tmp_path: Path) -> None:
    with pytest.raises(ManifestError, match="cannot read"):
        read_manifest(tmp_path / "missing.csv")
    (tmp_path / "h.csv").write_text("from,to\na,b\n")
    with pytest.raises(ManifestError, match="before and after"):
        read_manifest(tmp_path / "h.csv")
    (tmp_path / "u.csv").write_text("before,after,speed\na,b,1\n")
    with pytest.raises(ManifestError, match="unknown columns"):
        read_manifest(tmp_path / "u.csv")


def test_folder_pairs_and_defaults(tmp_path: Path) -> None:
    for p in (WALK, WAVE, BANDAI[0]):
        shutil.copy(p, tmp_path / p.name)
    (tmp_path / "notes.txt").write_text("not a clip")
    cons = folder_rows(tmp_path, "consecutive")
    names = sorted(p.name for p in tmp_path.glob("*.bvh"))
    assert [(r.before.name, r.after.name) for r in cons if r.before and r.after] == list(
        zip(names, names[1:], strict=False)
    )
    every = folder_rows(tmp_path, "all")
    assert len(every) == 6 and all(r.before != r.after for r in every)
    assert len({r.name for r in every}) == 6
    rows = with_defaults(
        [Row(0, WALK, WAVE, 7, {"ik": True}), Row(1, WALK, WAVE)], 20, {"ik": False, "method": "slerp"}
    )
    assert (rows[0].frames, rows[0].options) == (7, {"ik": True, "method": "slerp"})
    assert (rows[1].frames, rows[1].options) == (20, {"ik": False, "method": "slerp"})


# ---------------------------------------------------------------- running


def test_bad_rows_are_reported_not_fatal(tmp_path: Path, settings: Settings) -> None:
    rows = [
        Row(0, WALK, WAVE, 10, {}, "good.bvh"),
        Row(1, tmp_path / "missing.bvh", WAVE, 10, {}, "missing.bvh"),
        Row(2, WALK, CMU, 10, {}, "mismatch.bvh"),
        Row(3, WALK, WAVE, 10, {"method": "nope"}, "invalid.bvh"),
        Row(4, None, None, name="bad-row.bvh", error="bad_row: job.csv line 6: after is missing"),
        Row(5, WAVE, WALK, None, {"method": "slerp"}, "good-ain.bvh"),
    ]
    s = run_job(rows, tmp_path / "out", local_backend(settings, 1), chunk_size=4, progress=False)
    assert (s.rows, s.written, s.skipped, s.failed) == (6, 2, 0, 4)
    t = _table(tmp_path / "out")
    assert [r["row"] for r in t] == [str(i) for i in range(6)]
    assert [r["status"] for r in t] == ["ok", "error", "error", "error", "error", "ok"]
    assert t[1]["error"].startswith("unreadable:")
    assert t[2]["error"].startswith("skeleton_mismatch:")
    assert t[3]["error"].startswith("validation_error: method")
    assert t[4]["error"].startswith("bad_row:")
    assert (t[0]["frames"], t[0]["frames_source"], t[0]["method"], t[0]["ik_applied"]) == (
        "10",
        "request",
        "dmin",
        "True",
    )
    assert t[5]["frames_source"] == "ain" and t[5]["method"] == "slerp"
    assert float(t[0]["ms"]) > 0 and t[0]["worker"].endswith(f":{os.getpid()}")
    assert sorted(p.name for p in (tmp_path / "out").glob("*.bvh")) == ["good-ain.bvh", "good.bvh"]
    assert read_bvh(tmp_path / "out" / "good.bvh").num_frames == 10


def test_resume_skips_written_rows(tmp_path: Path, settings: Settings) -> None:
    out = tmp_path / "out"
    rows = _rows(_pairs()[:4]) + [Row(4, tmp_path / "later.bvh", WAVE, 10, {}, "later.bvh")]
    first = run_job(rows, out, local_backend(settings, 1), chunk_size=2, progress=False)
    assert (first.written, first.failed) == (4, 1)
    before = {p.name: p.read_text() for p in out.glob("*.bvh")}
    (out / rows[1].name).unlink()  # as if the job had been stopped before this row
    shutil.copy(WALK, tmp_path / "later.bvh")  # the failed row can run now
    counting = Counting(local_backend(settings, 1))
    second = run_job(rows, out, counting, chunk_size=2, progress=False)
    assert sorted(counting.sent) == [1, 4]
    assert (second.written, second.skipped, second.failed) == (2, 3, 0)
    t = _table(out)
    assert [r["status"] for r in t] == ["skipped", "ok", "skipped", "skipped", "ok"]
    assert t[0]["frames"] == "10" and t[0]["method"] == "dmin"  # the earlier run's record
    assert (out / rows[1].name).read_text() == before[rows[1].name]
    assert not list(out.glob(".*.tmp"))
    third = Counting(local_backend(settings, 1))
    assert run_job(rows, out, third, progress=False).skipped == 5 and third.sent == []


def _service_bvh(client: Any, a: Path, b: Path, frames: int, ik: bool) -> str:
    r = client.post(
        "/interpolate",
        json={
            "before": {"bvh": a.read_text()},
            "after": {"bvh": b.read_text()},
            "frames": frames,
            "ik": ik,
            "output": "bvh",
        },
    )
    assert r.status_code == 200, r.text
    return str(r.json()["bvh"])


def _same_motion(a: str, b: str) -> None:
    ma, mb = parse_bvh(a), parse_bvh(b)
    assert ma.names == mb.names and ma.num_frames == mb.num_frames
    # CCD stops when its whole batch meets the tolerance, so a chunk of rows and one request agree to that.
    assert float(np.abs(np.abs(np.sum(ma.lrot * mb.lrot, axis=-1)) - 1.0).max()) < 1e-3
    np.testing.assert_allclose(ma.lpos, mb.lpos, atol=1e-3)


def test_outputs_equal_post_interpolate(
    tmp_path: Path, settings: Settings, onnx_pair: tuple[Path, Path]
) -> None:
    from dmin.service.app import create_app
    from dmin.service.settings import Settings
    from fastapi.testclient import TestClient

    pairs = _pairs()[:4]
    frames = [10, 30, 10, 45]
    rows = [Row(i, a, b, n, {}, f"{i}.bvh") for i, ((a, b), n) in enumerate(zip(pairs, frames, strict=True))]
    no_ik = [Row(r.index, r.before, r.after, r.frames, {"ik": False}, r.name) for r in rows]
    one = run_job(rows, tmp_path / "one", local_backend(settings, 1), chunk_size=1, progress=False)
    chunked = run_job(rows, tmp_path / "chunked", local_backend(settings, 1), chunk_size=4, progress=False)
    plain = run_job(no_ik, tmp_path / "no-ik", local_backend(settings, 1), chunk_size=4, progress=False)
    assert one.written == chunked.written == plain.written == 4
    with TestClient(create_app(Settings(generator_path=onnx_pair[0], ain_path=onnx_pair[1], self_check=False))) as client:
        wait_ready(client)
        for r in rows:
            assert r.before is not None and r.after is not None and r.frames is not None
            want = _service_bvh(client, r.before, r.after, r.frames, ik=True)
            # A row alone is what one request is: the same text.
            assert (tmp_path / "one" / r.name).read_text() == want
            _same_motion((tmp_path / "chunked" / r.name).read_text(), want)
            _same_motion(
                (tmp_path / "no-ik" / r.name).read_text(),
                _service_bvh(client, r.before, r.after, r.frames, ik=False),
            )


def _reference(tmp_path: Path, settings: Settings, rows: list[Row], chunk: int) -> dict[str, str]:
    run_job(rows, tmp_path / "reference", local_backend(settings, 1), chunk_size=chunk, progress=False)
    return {r.name: (tmp_path / "reference" / r.name).read_text() for r in rows}


def _check_against(out: Path, rows: list[Row], want: dict[str, str]) -> set[str]:
    names = {r.name for r in rows}
    t = [r for r in _table(out) if r["name"] in names]
    assert [r["status"] for r in t] == ["ok"] * len(rows), t
    for r in rows:
        assert (out / r.name).read_text() == want[r.name], r.name  # same chunks: the same batches
    return {r["worker"] for r in t}


def test_two_local_processes(tmp_path: Path, settings: Settings) -> None:
    rows = _rows(_pairs() * 2)
    want = _reference(tmp_path, settings, rows, chunk=3)
    s = run_job(rows, tmp_path / "out", local_backend(settings, 2), chunk_size=3, progress=False)
    assert (s.written, s.failed) == (len(rows), 0)
    workers = _check_against(tmp_path / "out", rows, want)
    assert 1 <= len(workers) <= 2 and not any(w.endswith(f":{os.getpid()}") for w in workers)


def test_broken_workers_are_reported(tmp_path: Path, onnx_pair: tuple[Path, Path]) -> None:
    """Worker processes that cannot even start (a model file gone after the job began) fail
    their rows, reported; the job itself completes and the next run retries them."""
    gone = tmp_path / "gone.onnx"
    bad = Settings(generator_path=gone, ain_path=onnx_pair[1], batch_threads=1)
    rows = _rows(_pairs()[:4])
    s = run_job(rows, tmp_path / "out", local_backend(bad, 2), chunk_size=1, progress=False)
    assert (s.written, s.failed) == (0, 4)
    t = _table(tmp_path / "out")
    assert all(r["status"] == "error" and r["error"].startswith("worker_failed:") for r in t), t


def test_cli_folder_job(
    tmp_path: Path, onnx_pair: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    from dmin.cli import main

    clips = tmp_path / "clips"
    clips.mkdir()
    for p in (WALK, WAVE, BANDAI[0], CMU):
        shutil.copy(p, clips / p.name)
    args = ["batch", str(clips), "-o", str(tmp_path / "out"), "--pairs", "consecutive", "--frames", "8"]
    args += ["-j", "1", "--no-progress", "--generator", str(onnx_pair[0]), "--ain", str(onnx_pair[1])]
    # By name: run -> salsa, salsa -> walk (the CMU clip: another skeleton, reported), walk -> wave.
    assert main(args) == 1
    t = _table(tmp_path / "out")
    assert [r["status"] for r in t] == ["error", "error", "ok"]
    assert all(r["error"].startswith("skeleton_mismatch:") for r in t[:2])
    assert "1 written" in capsys.readouterr().out
    assert main(args) == 1 and "1 already there" in capsys.readouterr().out
    assert main(["batch", str(clips), "-o", str(tmp_path / "x")]) == 2  # a folder needs --pairs


# ---------------------------------------------------------------- Ray


@pytest.fixture(scope="module")
def local_ray() -> Iterator[Any]:
    try:
        import ray
    except ImportError:  # not a skip: CI must run this (make test installs the cluster extra)
        pytest.fail("ray is not installed: pip install -e '.[cluster]' (make test does)")
    ray.init(num_cpus=2, object_store_memory=100 * 1024 * 1024, include_dashboard=False, log_to_driver=False)
    try:
        yield ray
    finally:
        ray.shutdown()


def test_ray_local_instance(tmp_path: Path, settings: Settings, local_ray: Any) -> None:
    from dmin.service.bulk_ray import ray_backend

    rows = _rows(_pairs() * 2) + [Row(12, WALK, CMU, 10, {}, "mismatch.bvh")]
    want = _reference(tmp_path, settings, rows[:-1], chunk=3)
    # "auto" with Ray already initialised in this process: that instance (2 CPUs), kept running.
    s = run_job(
        rows, tmp_path / "out", ray_backend("auto", settings, workers=2), chunk_size=3, progress=False
    )
    assert local_ray.is_initialized()
    assert (s.written, s.failed) == (len(rows) - 1, 1)
    t = _table(tmp_path / "out")
    assert t[-1]["status"] == "error" and t[-1]["error"].startswith("skeleton_mismatch:")
    workers = _check_against(tmp_path / "out", rows[:-1], want)
    assert 1 <= len(workers) <= 2 and not any(w.endswith(f":{os.getpid()}") for w in workers)


def test_the_self_check_column(tmp_path: Path, settings: Settings) -> None:
    """With the self-check on (the service's default), results.csv says what it chose where it
    ran; a row can turn it off."""
    on = settings.model_copy(update={"self_check": True})
    long_walk = FIXTURES / "bandai" / "dataset-2_walk_normal_010.bvh"  # 240 frames
    rows = [
        Row(0, long_walk, WAVE, 30, {}, "checked.bvh"),
        Row(1, long_walk, WAVE, 30, {"self_check": False}, "off.bvh"),
        Row(2, WALK, WAVE, 30, {}, "short.bvh"),  # 41 frames each: too short for a 30-frame gap
    ]
    s = run_job(rows, tmp_path / "out", local_backend(on, 1), chunk_size=4, progress=False)
    assert s.written == 3
    t = _table(tmp_path / "out")
    assert t[0]["self_check"] in ("dmin", "slerp", "base")
    assert t[0]["method"] == ("slerp" if t[0]["self_check"] == "slerp" else "dmin")
    assert t[1]["self_check"] == "" and t[1]["method"] == "dmin"
    assert t[2]["self_check"] == "" and t[2]["method"] == "dmin"
