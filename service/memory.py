"""glibc's malloc, tuned for a server that sees a few very large requests among many small ones.

glibc keeps memory a process has freed: a large block freed from the heap stays mapped until
the top of the heap is free, and each freed ``mmap`` block raises the threshold above which the
next ones are mapped, so that the next large request's buffers come from the heap and stay. The
resident size then stays at its high-water mark after one heavy request. ``malloc_trim(0)``
gives every free page of every arena back to the kernel; :func:`release_soon` runs it in a
thread of its own after a request that moved a lot of bytes (service.middleware). Where there
is no glibc (macOS, Windows, musl without these symbols) every function here does nothing and
says so by returning False.
"""

from __future__ import annotations

import ctypes
import logging
import threading
from typing import Any

log = logging.getLogger(__name__)

_M_ARENA_MAX = -8  # glibc <malloc.h>

# A request whose body and response together reach this many bytes is followed by a trim: a
# small request frees too little to matter, and a trim walks every arena.
TRIM_FROM = 1 << 20


def _libc() -> Any:
    # The process's own symbols (libc included): no ctypes.util.find_library, which runs
    # ldconfig in a subprocess at every start.
    try:
        return ctypes.CDLL(None)
    except OSError:  # pragma: no cover - platforms without dlopen(NULL)
        return None


_LIBC = _libc()
_TRIM = getattr(_LIBC, "malloc_trim", None)
_wanted = threading.Event()
_started = threading.Lock()
_thread: threading.Thread | None = None


def limit_malloc_arenas(n: int) -> bool:
    """Cap glibc's malloc arenas for the threads created from now on (``mallopt``; the same as
    MALLOC_ARENA_MAX=n in the environment): each thread that allocates may otherwise get an
    arena of its own, which keeps what it freed (docs/benchmarks.md, "Load"). False where there
    is no glibc."""
    mallopt = getattr(_LIBC, "mallopt", None)
    if mallopt is None:  # macOS, Windows: no mallopt
        return False
    return bool(mallopt(_M_ARENA_MAX, int(n)))


def release() -> bool:
    """Give the free memory of every malloc arena back to the kernel now (``malloc_trim(0)``).
    True when glibc released something; False when it did not, or there is no glibc."""
    if _TRIM is None:
        return False
    return bool(_TRIM(0))


def _trimmer() -> None:
    while True:
        _wanted.wait()
        # Cleared before the trim: a request that ends during it asks for one more, so the
        # last heavy request is always followed by a trim that starts after its memory is free.
        _wanted.clear()
        try:
            release()
        except Exception:  # never let the trimmer die; the next request asks again
            log.exception("malloc_trim failed")


def release_soon() -> bool:
    """:func:`release` in the background trimmer thread (started on first use): requests that
    end while it trims get one more trim, not one each. False where there is no glibc."""
    global _thread
    if _TRIM is None:
        return False
    _wanted.set()
    if _thread is None:
        with _started:
            if _thread is None:
                _thread = threading.Thread(target=_trimmer, name="dmin-malloc-trim", daemon=True)
                _thread.start()
    return True
