"""The real service (``dmin serve`` under uvicorn) on a free loopback port, for the client tests
(Blender add-on, web page): ``with live_server(generator, ain) as base_url: ...``."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _ready(url: str) -> bool:
    # No proxy for loopback, whatever the environment says.
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    try:
        with opener.open(url + "/ready", timeout=1) as r:
            return r.status == 200
    except OSError:
        return False


@contextlib.contextmanager
def live_server(generator: Path, ain: Path, log_path: Path, token: str = "", timeout_s: float = 90.0) -> Iterator[str]:
    port = free_port()
    env = {**os.environ, "DMIN_GENERATOR_PATH": str(generator), "DMIN_AIN_PATH": str(ain), "DMIN_API_TOKEN": token}
    with open(log_path, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "dmin.cli", "serve", "--host", "127.0.0.1", "--port", str(port)],
                                cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + timeout_s
        while not _ready(base):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the service did not become ready:\n{log_path.read_text()[-4000:]}")
            time.sleep(0.1)
        yield base
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
