"""The switch of the compiled speed tricks: numba kernels where the ``jit`` extra is installed.

Six modules hold kernels written as plain Python over scalars and small arrays:
:mod:`dmin.motion.fast_rig` (the rig step), :mod:`dmin.motion.fast_rows` (a BVH motion block's
numbers read), :mod:`dmin.motion.fast_digits` (numbers written),
:mod:`dmin.motion.fast_euler` (Euler angles both ways), :mod:`dmin.ik.fast_ccd` (the IK's
sweeps) and :mod:`dmin.service.fast_body` (a JSON body's nesting depth). Each lists them in ``JIT`` (a kernel
compiles at its first call, against the compiled functions it then finds in its module's
globals) and has a ``warm()`` that calls each once; a compiled function's ``py_func`` is the
Python one. :func:`enable` compiles them with numba (``cache=True``: once per machine, then
loaded from ``__pycache__``, ``~/.cache/numba`` or ``NUMBA_CACHE_DIR``; ``nogil=True``: a kernel
lets other threads run) and turns :data:`ENABLED` on; callers then take the kernels, and the
plain numpy functions otherwise. numba and its compiler add to the process's resident memory,
which is why it is an extra; the service hands the compiler's pages back once the kernels are
loaded (:func:`dmin.service.memory.page_out`; docs/service.md, "The rig step's speed").

A cache made in advance (an image's build step, with ``NUMBA_CPU_NAME=generic`` so that it fits
any x86-64 host) is read-only there, and numba only uses a writable cache folder:
:func:`seed_cache` copies it into ``NUMBA_CACHE_DIR`` first, so that a fresh container loads the
kernels instead of compiling them.
"""

from __future__ import annotations

import importlib
import logging
import os
import shutil
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

MODULES = (
    "dmin.motion.fast_rig", "dmin.motion.fast_rows", "dmin.motion.fast_digits", "dmin.motion.fast_euler", "dmin.ik.fast_ccd",
    "dmin.service.fast_body",
)  # fmt: skip
ENABLED = False
_compiled = False
# numba's compiler, LLVM: the shared library of llvmlite, mapped by every process that imports numba
COMPILER_LIBRARY = "libllvmlite"


def enable() -> bool:
    """Compile (or load) every kernel and turn them on; False, and nothing changes, without numba."""
    global ENABLED, _compiled
    if ENABLED:
        return True
    if not _compiled:
        try:
            from numba import njit
        except ImportError:
            return False
        log.info("loading the compiled kernels (a machine's first start compiles them, which takes tens of seconds)")
        for name in MODULES:
            mod = importlib.import_module(name)
            for fn in mod.JIT:
                f = getattr(mod, fn)
                try:
                    setattr(mod, fn, njit(cache=True, nogil=True)(f))
                except RuntimeError:  # no writable cache folder (a read-only file system)
                    log.warning("numba cannot cache %s.%s here; set NUMBA_CACHE_DIR to a writable folder", name, fn)
                    setattr(mod, fn, njit(nogil=True)(f))
        for name in MODULES:
            importlib.import_module(name).warm()
        _compiled = True
        log.info("compiled kernels ready (%s)", ", ".join(MODULES))
    ENABLED = True
    return True


def arg(a: object, dtype: type = np.float64) -> np.ndarray:
    """``a`` as a writable C-ordered array of ``dtype``, copied only where it is not one: a
    kernel compiles one machine-code version per argument type, and a read-only or strided
    view is another type than what :func:`warm` compiled, which a request would then compile."""
    return np.require(a, dtype=dtype, requirements=("C", "W"))


def seed_cache(src: str | os.PathLike[str]) -> int:
    """Copy the files of the cache folder ``src`` that ``NUMBA_CACHE_DIR`` lacks into it (the
    same relative paths); returns how many. Nothing is copied without ``NUMBA_CACHE_DIR`` or
    ``src``, and no file there is overwritten (one numba wrote is newer); a folder that cannot be
    written is logged, not raised (the kernels then compile, as without a seed)."""
    dst = os.environ.get("NUMBA_CACHE_DIR")
    root = Path(src)
    if not dst or not root.is_dir():
        log.warning("no kernel cache copied: NUMBA_CACHE_DIR=%r, seed %s %s", dst, root, "found" if root.is_dir() else "missing")
        return 0
    copied = 0
    try:
        for f in sorted(root.rglob("*")):
            to = Path(dst) / f.relative_to(root)
            if f.is_file() and not to.exists():
                to.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(f, to)
                copied += 1
    except OSError as exc:  # a read-only or full NUMBA_CACHE_DIR: the kernels compile instead
        log.warning("kernel cache: copying %s into %s failed after %d files: %s", root, dst, copied, exc)
        return copied
    log.info("kernel cache: %d files copied from %s into %s", copied, root, dst)
    return copied


def disable() -> None:
    """Back to the plain numpy functions (the kernels stay compiled for a later :func:`enable`)."""
    global ENABLED
    ENABLED = False
