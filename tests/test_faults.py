"""Faults: bad model files at start, SIGTERM under load, and exceptions inside inference.

The start-up and SIGTERM cases run the real ``dmin serve`` as a subprocess on a free loopback
port; the inference faults patch the engine's onnxruntime session in-process (there is no debug
hook in the service, and none is added for this).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from dmin.service.app import create_app
from dmin.service.engine import ModelLoadError
from dmin.service.settings import Settings
from fastapi.testclient import TestClient
from localserver import descendants, start, wait_ready

ROOT = Path(__file__).resolve().parent.parent
WALK = (ROOT / "service" / "examples" / "walk.bvh").read_text()
WAVE = (ROOT / "service" / "examples" / "wave.bvh").read_text()
BODY = {"before": {"bvh": WALK}, "after": {"bvh": WAVE}, "frames": 30}


def _env(gen: Path, ain: Path, **extra: str) -> dict[str, str]:
    return {
        **os.environ,
        "DMIN_GENERATOR_PATH": str(gen),
        "DMIN_AIN_PATH": str(ain),
        "DMIN_API_TOKEN": "",
        **extra,
    }


# ---------------------------------------------------------------- bad model files at start


def _no_metadata_copy(src: Path, dst: Path) -> Path:
    onnx = pytest.importorskip("onnx")
    m = onnx.load(str(src))
    del m.metadata_props[:]
    onnx.save(m, str(dst))
    return dst


def _bad_file(src: Path, folder: Path, fault: str) -> Path:
    bad = folder / f"bad-{fault}-{src.name}"
    if fault == "missing":
        pass
    elif fault == "garbage":
        bad.write_bytes(np.random.default_rng(0).bytes(4096))
    elif fault == "truncated":
        bad.write_bytes(src.read_bytes()[: src.stat().st_size // 2])
    elif fault == "empty":
        bad.write_bytes(b"")
    elif fault == "directory":
        bad.mkdir()
    elif fault == "no-metadata":
        _no_metadata_copy(src, bad)
    elif fault == "other-skeleton":
        onnx = pytest.importorskip("onnx")
        m = onnx.load(str(src))
        props = {p.key: p for p in m.metadata_props}
        lay = json.loads(props["dmin.layout"].value)
        lay["names"] = [n + "_x" for n in lay["names"]]
        props["dmin.layout"].value = json.dumps(lay)
        onnx.save(m, str(bad))
    return bad


def _dmin_serve(env: dict[str, str], port: int) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "dmin.cli", "serve", "--host", "127.0.0.1", "--port", str(port)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


# Each subprocess start costs seconds on a busy CI machine: three kinds run as `dmin serve`
# (the CLI's own check, and two failures inside the lifespan), the rest in-process below.
@pytest.mark.parametrize(
    "which, fault, words",
    [
        ("generator", "missing", "not found"),
        ("generator", "garbage", "cannot load"),
        ("generator", "no-metadata", "dmin.layout"),
    ],
)
def test_dmin_serve_exits_non_zero_naming_the_file(
    onnx_pair: tuple[Path, Path], tmp_path: Path, free_port: int, which: str, fault: str, words: str
) -> None:
    gen, ain = onnx_pair
    bad = _bad_file(gen if which == "generator" else ain, tmp_path, fault)
    r = _dmin_serve(_env(bad if which == "generator" else gen, bad if which == "ain" else ain), free_port)
    out = r.stdout + r.stderr
    assert r.returncode != 0, out[-2000:]
    assert str(bad) in out and words in out, out[-2000:]
    assert "Uvicorn running" not in out  # it never listened


def test_workers_that_cannot_start_stop_the_server(onnx_pair: tuple[Path, Path], tmp_path: Path, free_port: int) -> None:
    """With several processes (service.workers), a model that fails inside each worker's start
    stops the server with a non-zero status instead of starting workers again and again."""
    gen, ain = onnx_pair
    bad = _bad_file(gen, tmp_path, "garbage")
    r = _dmin_serve(_env(bad, ain, DMIN_WORKERS="2"), free_port)
    out = r.stdout + r.stderr
    assert r.returncode == 1, out[-2000:]
    assert str(bad) in out and "cannot load" in out and "while starting; stopping the server" in out, out[-2000:]


def _connections_by_process(pids: list[int], port: int) -> dict[int, int]:
    """Established TCP connections on local ``port`` held by each of ``pids`` (their socket
    inodes in /proc/PID/fd matched with /proc/net/tcp and tcp6)."""
    owned = {}
    for pid in pids:
        for fd in Path(f"/proc/{pid}/fd").glob("*"):
            try:
                link = os.readlink(fd)
            except OSError:
                continue
            if link.startswith("socket:["):
                owned[link[8:-1]] = pid
    counts = dict.fromkeys(pids, 0)
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            f = line.split()
            local, state, inode = f[1], f[3], f[9]
            if state == "01" and int(local.rsplit(":", 1)[1], 16) == port and inode in owned:
                counts[owned[inode]] += 1
    return counts


def test_workers_share_a_connection_pool(onnx_pair: tuple[Path, Path], tmp_path: Path, free_port: int) -> None:
    """16 keep-alive connections opened at once land on both of two worker processes (each has
    a listening socket of its own; the kernel spreads connections by a hash of their addresses:
    all 16 on one process has odds of 2 in 65,536)."""
    if not sys.platform.startswith("linux"):
        pytest.skip("a listening socket per worker is Linux's SO_REUSEPORT")
    base = f"http://127.0.0.1:{free_port}"
    log = tmp_path / "server.log"
    with open(log, "wb") as out:
        proc = start(free_port, _env(*onnx_pair, DMIN_WORKERS="2"), out)
    try:
        wait_ready(base, proc, 120, log, workers=2)
        clients = [httpx.Client(base_url=base, timeout=30) for _ in range(16)]
        try:
            assert all(c.get("/health").status_code == 200 for c in clients)
            counts = _connections_by_process(descendants(proc.pid)[1:], free_port)
            served = sorted(v for v in counts.values() if v)
            assert sum(served) == 16 and len(served) == 2, counts
        finally:
            for c in clients:
                c.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0, log.read_text()[-3000:]


@pytest.mark.parametrize(
    "which, fault, words",
    [
        ("generator", "truncated", "cannot load"),
        ("generator", "empty", "cannot load"),
        ("generator", "directory", "not found"),
        ("ain", "missing", "not found"),
        ("ain", "garbage", "cannot load"),
        ("ain", "other-skeleton", "different skeletons"),
    ],
)
def test_bad_model_file_fails_the_lifespan(
    onnx_pair: tuple[Path, Path], tmp_path: Path, which: str, fault: str, words: str
) -> None:
    gen, ain = onnx_pair
    bad = _bad_file(gen if which == "generator" else ain, tmp_path, fault)
    settings = Settings(
        generator_path=bad if which == "generator" else gen, ain_path=bad if which == "ain" else ain
    )
    with pytest.raises(ModelLoadError) as info, TestClient(create_app(settings)):
        pass
    msg = str(info.value)
    assert words in msg and (fault == "other-skeleton" or str(bad) in msg), msg


# ---------------------------------------------------------------- SIGTERM under load


def _accepts(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=5).close()
    except (ConnectionRefusedError, ConnectionResetError):  # closed, or closing under the probe
        return False
    return True


def _read_head(sock: socket.socket) -> bytes:
    """Bytes up to the end of one response head (interim responses included)."""
    buf = b""
    while b"\r\n\r\n" not in buf:
        chunk = sock.recv(65536)
        if not chunk:
            break
        buf += chunk
    return buf


def _read_response(sock: socket.socket) -> tuple[int, bytes]:
    """(status, body) of the final response on ``sock`` (Content-Length framed)."""
    buf = b""
    while True:
        while b"\r\n\r\n" not in buf:
            chunk = sock.recv(65536)
            if not chunk:
                raise ConnectionError(f"closed after {buf[:200]!r}")
            buf += chunk
        head, _, buf = buf.partition(b"\r\n\r\n")
        status = int(head.split(b" ", 2)[1])
        if status != 100:
            break
    length = next(
        int(line.split(b":", 1)[1]) for line in head.split(b"\r\n")[1:] if line.lower().startswith(b"content-length:")
    )
    while len(buf) < length:
        chunk = sock.recv(1 << 20)
        if not chunk:
            raise ConnectionError(f"closed after {len(buf)} of {length} bytes")
        buf += chunk
    return status, buf[:length]


@pytest.mark.parametrize("workers", [1, 2])
def test_sigterm_under_load_drops_nothing(
    onnx_pair: tuple[Path, Path], tmp_path: Path, free_port: int, workers: int
) -> None:
    base = f"http://127.0.0.1:{free_port}"
    log = tmp_path / "server.log"
    with open(log, "wb") as out:
        proc = start(free_port, _env(*onnx_pair, DMIN_WORKERS=str(workers)), out)
    try:
        wait_ready(base, proc, 120, log, workers=workers)  # a request on a warming worker is a 503

        n = 8
        body = json.dumps({"items": [BODY] * 3}).encode()
        head = (
            f"POST /interpolate/batch HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            f"Content-Length: {len(body)}\r\nExpect: 100-continue\r\n\r\n"
        ).encode()
        # In flight for certain: each request's headers are sent, and the server's "100 Continue"
        # (uvicorn sends it when the route starts reading the body) is waited for, before the
        # signal; the bodies follow only after it, so no request can finish before it lands.
        continued = [threading.Event() for _ in range(n)]
        signalled = threading.Event()
        results: list[Any] = [None] * n

        def worker(i: int) -> None:
            try:
                with socket.create_connection(("127.0.0.1", free_port), timeout=60) as sock:
                    sock.sendall(head)
                    got = _read_head(sock)
                    if not got.startswith(b"HTTP/1.1 100"):
                        results[i] = got[:200]
                        return
                    continued[i].set()
                    assert signalled.wait(60)
                    sock.sendall(body)
                    status, payload = _read_response(sock)
                    ok = status == 200 and all("error" not in x for x in json.loads(payload)["results"])
                    results[i] = ok or status
            except Exception as exc:
                results[i] = repr(exc)
            finally:
                continued[i].set()

        threads = [threading.Thread(target=worker, args=(i,), daemon=True) for i in range(n)]
        for t in threads:
            t.start()
        for e in continued:
            assert e.wait(60), "a request was never taken up by the server"
        assert all(r is None for r in results), results  # every one waiting for its body
        kids = descendants(proc.pid)[1:]
        proc.send_signal(signal.SIGTERM)
        if workers == 1:
            # The bodies go once the server has begun its shutdown (its listening socket is
            # closed): the requests are then served in the drain itself. (With workers the
            # supervisor holds the socket until they exit.)
            deadline = time.monotonic() + 30
            while _accepts(free_port):
                assert time.monotonic() < deadline, "the server never stopped listening"
        signalled.set()
        for t in threads:
            t.join(60)
        rc = proc.wait(30)
        assert results == [True] * n, (results, log.read_text()[-3000:])
        assert rc == 0, log.read_text()[-3000:]
        # Worker processes (and multiprocessing's resource tracker) go with the server.
        if workers > 1:
            assert len(kids) >= workers
        time.sleep(0.5)
        assert not [k for k in kids if Path(f"/proc/{k}").exists() and "zombie" not in Path(f"/proc/{k}/status").read_text()]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# ---------------------------------------------------------------- faults inside inference


class _Boom:
    """Stands in for an onnxruntime session whose ``run`` fails (or returns NaN)."""

    def __init__(self, real: Any, mode: str) -> None:
        self.real, self.mode = real, mode

    def run(self, names: Any, feeds: Any) -> Any:
        if self.mode == "raise":
            raise RuntimeError("simulated onnxruntime failure /secret/path")
        out = self.real.run(names, feeds)
        return [np.full_like(out[0], np.nan)]

    def __getattr__(self, name: str) -> Any:
        return getattr(self.real, name)


@pytest.fixture(scope="module")
def client(onnx_pair: tuple[Path, Path]) -> Iterator[TestClient]:
    settings = Settings(generator_path=onnx_pair[0], ain_path=onnx_pair[1], warmup=False)
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        yield c


def _is_500(r: httpx.Response, rid: str) -> None:
    assert r.status_code == 500, r.text[:500]
    e = r.json()["error"]
    assert e["code"] == "internal_error" and e["request_id"] == rid == r.headers["x-request-id"]
    assert "secret" not in r.text and "Traceback" not in r.text


@pytest.mark.parametrize("mode", ["raise", "nan"])
@pytest.mark.parametrize("session", ["_gen", "_ain"])
def test_inference_fault_is_500_and_the_next_request_succeeds(
    client: TestClient, monkeypatch: pytest.MonkeyPatch, session: str, mode: str
) -> None:
    engine = client.app.state.dmin.engine
    monkeypatch.setattr(engine, session, _Boom(getattr(engine, session), mode))
    # The generator runs for frames=N; the AIN when frames is left to it.
    body = BODY if session == "_gen" else {**BODY, "frames": None}
    rid = f"fault-{session}-{mode}"
    _is_500(client.post("/interpolate", json=body, headers={"x-request-id": rid}), rid)
    if session == "_ain":
        length = {"before": BODY["before"], "after": BODY["after"]}
        _is_500(client.post("/predict-length", json=length, headers={"x-request-id": rid}), rid)
    res = client.post("/interpolate/batch", json={"items": [body, {"before": 1}]})
    assert res.status_code == 200
    first, second = res.json()["results"]
    assert first["error"]["code"] == "internal_error" and second["error"]["code"] == "validation_error"
    monkeypatch.undo()
    for b in (BODY, {**BODY, "frames": None}):
        r = client.post("/interpolate", json=b)
        assert r.status_code == 200, r.text[:500]
        assert np.isfinite(np.asarray(r.json()["transition"]["rotations"])).all()
    assert client.get("/health").status_code == 200


@pytest.mark.parametrize("mode", ["raise", "nan"])
def test_fault_in_a_split_batch_fails_its_items_only(
    client: TestClient, monkeypatch: pytest.MonkeyPatch, mode: str
) -> None:
    from dmin.service.engine import SPLIT_BATCH

    engine = client.app.state.dmin.engine
    monkeypatch.setattr(engine, "_gen", _Boom(engine._gen, mode))
    res = client.post("/interpolate/batch", json={"items": [BODY] * SPLIT_BATCH + [{"before": 1}]})
    assert res.status_code == 200
    codes = [r["error"]["code"] for r in res.json()["results"]]
    assert codes == ["internal_error"] * SPLIT_BATCH + ["validation_error"]
    monkeypatch.undo()
    res = client.post("/interpolate/batch", json={"items": [BODY] * SPLIT_BATCH})
    assert all("error" not in r for r in res.json()["results"])
    assert client.post("/interpolate", json=BODY).status_code == 200


def test_copy_of_shipped_models_serves(onnx_pair: tuple[Path, Path], tmp_path: Path) -> None:
    """The start-up checks do not depend on the file's location or name."""
    gen, ain = tmp_path / "g.onnx", tmp_path / "a.onnx"
    shutil.copy(onnx_pair[0], gen)
    shutil.copy(onnx_pair[1], ain)
    with TestClient(create_app(Settings(generator_path=gen, ain_path=ain, warmup=False))) as c:
        assert c.post("/interpolate", json=BODY).status_code == 200
