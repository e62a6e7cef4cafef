"""glibc's malloc, tuned for a server that sees a few very large requests among many small ones.

glibc keeps memory a process has freed. Each freed ``mmap`` block raises the threshold above
which the next blocks are mapped (up to 32 MiB) and, with it, the trim threshold, to twice that:
after one heavy request the next one's body-sized buffers come from an arena, and once freed
they stay at its top, too small to be trimmed. ``malloc_trim`` gives back the top of the main
arena only, not of a thread's, so the resident size stays up after the load.
:func:`fix_thresholds` stops the sliding: blocks up to glibc's largest threshold (32 MiB) come
from the arenas, as they would after a heavy request anyway, and any arena gives back the free
memory at its top once that reaches the trim threshold, at the free that makes it so.
:func:`release_soon` runs ``malloc_trim(0)`` (the free pages inside the arenas) in a thread of
its own after a request that moved a lot of bytes (service.middleware). Where there is no glibc
(macOS, Windows, musl without these symbols) every function here does nothing and says so by
returning False.

:func:`page_out` is about a library's pages rather than malloc's: numba's compiler (LLVM, the
largest shared library of the process) is needed to compile the kernels and to load them from
the cache, and not once they run, so its code pages can leave the resident set after start.
"""

from __future__ import annotations

import ctypes
import logging
import threading
from typing import Any

log = logging.getLogger(__name__)

# glibc <malloc.h>
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_ARENA_MAX = -8
# The most glibc's sliding mmap threshold reaches on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX).
_MMAP_MAX = 32 << 20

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
_MADVISE = getattr(_LIBC, "madvise", None)
if _MADVISE is not None:
    _MADVISE.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    _MADVISE.restype = ctypes.c_int
_MADV_PAGEOUT = 21  # Linux >= 5.4: reclaim the range's pages now (clean file pages are dropped)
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


def fix_thresholds(trim_from: int) -> bool:
    """From now on: blocks of 32 MiB or more are mapped on their own (and unmapped when freed),
    and an arena whose top reaches ``trim_from`` free bytes gives them back
    (``mallopt`` M_MMAP_THRESHOLD and M_TRIM_THRESHOLD; setting them stops glibc sliding both as
    large blocks are freed). With two arenas (``limit_malloc_arenas(2)``) at most about
    2 x ``trim_from`` stays free at their tops. False where there is no glibc or it refused a value."""
    mallopt = getattr(_LIBC, "mallopt", None)
    if mallopt is None:
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_MAX)) and bool(mallopt(_M_TRIM_THRESHOLD, int(trim_from)))


def release() -> bool:
    """Give the free pages inside every malloc arena, and the main arena's free top, back to the
    kernel now (``malloc_trim(0)``). True when glibc released something; False when it did
    not, or there is no glibc."""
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


def page_out(name: str, maps: str = "/proc/self/maps") -> int:
    """Ask the kernel to reclaim the pages of every mapping of a file whose path contains
    ``name`` (``madvise(MADV_PAGEOUT)``): clean file-backed pages leave the resident set and are
    read back from the file if they are touched again. -> the bytes of the mappings advised; 0
    where there is no such mapping, no madvise, or the kernel refused (before Linux 5.4)."""
    if _MADVISE is None:
        return 0
    try:
        with open(maps) as f:
            lines = f.read().splitlines()
    except OSError:  # not Linux
        return 0
    done = 0
    for line in lines:
        parts = line.split(maxsplit=5)
        if len(parts) < 6 or name not in parts[5]:
            continue
        lo, hi = (int(x, 16) for x in parts[0].split("-"))
        if _MADVISE(lo, hi - lo, _MADV_PAGEOUT) == 0:
            done += hi - lo
        else:
            log.info("madvise(MADV_PAGEOUT) refused for %s", parts[5])
            return done
    return done
