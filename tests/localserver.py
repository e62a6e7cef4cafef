"""``dmin serve`` as a subprocess on a free loopback port: the one way the end-to-end tests, the
client tests and the benchmark scripts start the real server, wait for ``/ready`` and stop it.
A test harness, not part of the installed package: tests import it as ``localserver`` (tests/ is
on sys.path), the scripts as ``tests.localserver`` (run from the repository root with
``python -m scripts.NAME``).

    with local_server({**os.environ, "DMIN_GENERATOR_PATH": ...}, log_path) as srv:
        httpx.get(srv.base + "/model")

Only 127.0.0.1 is used; ``/ready`` is polled without any proxy, whatever the environment says.
"""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class LocalServer:
    base: str  # http://127.0.0.1:PORT
    port: int
    proc: subprocess.Popen[bytes]
    ready_s: float  # from the start of the process to the first 200 of /ready
    log_path: Path | None


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rss_mb(pid: int) -> float:
    """Resident memory of a process (Linux /proc), MB; NaN if it has none."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def descendants(pid: int) -> list[int]:
    """pid and every process below it (uvicorn workers, multiprocessing's resource tracker)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                todo += [int(c) for c in (task / "children").read_text().split()]
            except OSError:
                pass
    return out


def start(port: int, env: Mapping[str, str], out: IO[bytes] | int | None) -> subprocess.Popen[bytes]:
    """``dmin serve --host 127.0.0.1 --port PORT``, output to ``out``; returns at once."""
    return subprocess.Popen(
        [sys.executable, "-m", "dmin.cli", "serve", "--host", "127.0.0.1", "--port", str(port)],
        cwd=ROOT,
        env=dict(env),
        stdout=out,
        stderr=subprocess.STDOUT,
    )


def _ready(opener: Any, base: str) -> bool:
    try:
        with opener.open(base + "/ready", timeout=1) as r:
            return bool(r.status == 200)
    except OSError:
        return False


# Each server process logs this once its own warm-up is done (service.state).
READY_LINE = "warm-up done; ready"


def wait_ready(
    base: str,
    proc: subprocess.Popen[bytes],
    timeout_s: float = 120.0,
    log_path: Path | None = None,
    workers: int = 1,
) -> float:
    """Poll /ready until it answers 200, and with several ``workers`` until each has logged
    :data:`READY_LINE` to ``log_path`` (/ready is answered by whichever worker accepts, so one
    200 says nothing of the others); the seconds waited. RuntimeError (with the end of the log)
    if the process exits or the time runs out first."""
    if workers > 1 and log_path is None:
        raise ValueError("waiting for several workers needs the server's log")
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    t0 = time.perf_counter()
    deadline = time.monotonic() + timeout_s

    def all_ready() -> bool:
        if not _ready(opener, base):
            return False
        return workers <= 1 or log_path is not None and log_path.read_text(errors="replace").count(READY_LINE) >= workers

    while not all_ready():
        if proc.poll() is not None or time.monotonic() > deadline:
            log = log_path.read_text(errors="replace")[-4000:] if log_path is not None else ""
            raise RuntimeError(f"dmin serve did not become ready at {base}:\n{log}")
        time.sleep(0.05)
    return time.perf_counter() - t0


def stop(proc: subprocess.Popen[bytes], timeout_s: float = 10.0) -> None:
    """SIGTERM (a graceful stop), then SIGKILL if it takes longer than ``timeout_s``."""
    if proc.poll() is None:
        proc.terminate()
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@contextlib.contextmanager
def local_server(
    env: Mapping[str, str], log_path: Path | None = None, timeout_s: float = 120.0
) -> Iterator[LocalServer]:
    """Start the server with ``env`` on a free port, wait until it is ready, stop it at the end.
    Its output goes to ``log_path`` (or nowhere)."""
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    t0 = time.perf_counter()
    if log_path is None:
        proc = start(port, env, subprocess.DEVNULL)
    else:
        with open(log_path, "wb") as out:
            proc = start(port, env, out)
    try:
        wait_ready(base, proc, timeout_s, log_path)
        yield LocalServer(base, port, proc, time.perf_counter() - t0, log_path)
    finally:
        stop(proc)
