"""Several server processes on one port, each with a listening socket of its own (SO_REUSEPORT).

uvicorn's supervisor shares one listening socket between its workers, and whichever worker's
event loop gets to ``accept()`` first takes the connections that are waiting. A client with a
pool of keep-alive connections (a game tool's 16, say) can end up with all of them on one
process while the other idles (docs/benchmarks.md, "Service speed"). With one socket per
process and SO_REUSEPORT, Linux spreads new connections over the processes by a hash of their
addresses instead.

:func:`run` starts the workers (spawned: they build their app from the environment, as
uvicorn's do), forwards SIGTERM and SIGINT to them, starts a new one for a worker that dies
unasked, and returns 0 once all have stopped cleanly after a signal. For port 0 it reserves a
free port first, with a socket that is bound but never listens (such a socket receives no
connections). Linux only (:func:`supported`); elsewhere ``dmin serve`` uses uvicorn's
supervisor.
"""

from __future__ import annotations

import logging
import multiprocessing
import signal
import socket
import sys
import time
from typing import Any

log = logging.getLogger(__name__)

APP = "dmin.service.app:create_app"
BACKLOG = 2048  # uvicorn's default
# A worker that dies this soon after its start failed to start (a bad setting, a missing
# model): starting it again would fail again, so the server stops.
START_GRACE_S = 30.0


def supported() -> bool:
    return sys.platform.startswith("linux") and hasattr(socket, "SO_REUSEPORT")


def _socket(host: str, port: int) -> socket.socket:
    """A TCP socket bound to (host, port) with SO_REUSEADDR and SO_REUSEPORT, not listening."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    sock.bind((host, port))
    return sock


def _exit_cleanly(signum: int, frame: object) -> None:
    raise SystemExit(0)


def _worker(host: str, port: int, config: dict[str, Any]) -> None:  # pragma: no cover (a child process)
    import uvicorn

    # uvicorn re-raises the signal after its graceful shutdown: exit 0 on it, a requested stop
    # (a terminal's Ctrl-C reaches the workers too).
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, _exit_cleanly)
    sock = _socket(host, port)
    sock.listen(BACKLOG)
    uvicorn.Server(uvicorn.Config(APP, factory=True, **config)).run(sockets=[sock])


def run(host: str, port: int, workers: int, config: dict[str, Any]) -> int:
    """Serve with ``workers`` processes on (host, port); ``config``: the other uvicorn.Config
    arguments. -> the exit status."""
    reserve = _socket(host, port)
    port = reserve.getsockname()[1]
    ctx = multiprocessing.get_context("spawn")
    stopping = False

    def start() -> tuple[Any, float]:
        p = ctx.Process(target=_worker, args=(host, port, config), name="dmin-worker")
        p.start()
        return p, time.monotonic()

    def stop(signum: int, frame: object) -> None:
        nonlocal stopping
        stopping = True
        for p, _ in procs:
            if p.is_alive():
                p.terminate()  # SIGTERM: uvicorn's graceful shutdown

    procs = [start() for _ in range(workers)]
    old = {s: signal.signal(s, stop) for s in (signal.SIGTERM, signal.SIGINT)}
    log.info("serving on %s:%d with %d processes, one listening socket each", host, port, workers)
    status = 0
    try:
        while not stopping:
            time.sleep(0.2)
            for k, (p, t0) in enumerate(procs):
                if p.is_alive() or stopping:
                    continue
                if time.monotonic() - t0 < START_GRACE_S:
                    log.error("a worker exited (status %s) while starting; stopping the server", p.exitcode)
                    stop(signal.SIGTERM, None)
                    status = 1
                    break
                log.warning("a worker exited unasked (status %s); starting another", p.exitcode)
                procs[k] = start()
        for p, _ in procs:
            p.join()
            if p.exitcode != 0:
                status = status or 1
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        reserve.close()
    return status
