"""service.memory: the glibc tuning that gives a heavy request's memory back."""

from __future__ import annotations

import json
import platform
import subprocess
import sys

import pytest
from dmin.service import memory

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

# A thread allocates and frees body-sized blocks, as the heavy lane's worker does with heavy
# requests in a row; the process's RSS then, and after malloc_trim(0), in MiB over the start.
_SCENARIO = """
import json, sys, threading
from dmin.service import memory

def rss():
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024

memory.limit_malloc_arenas(2)
if sys.argv[1] != "0":
    assert memory.fix_thresholds(int(sys.argv[1]))

def work():
    for _ in range(3):
        body = bytearray(15 << 20)  # zero-filled: every page touched
        half = bytearray(8 << 20)
        del body, half

start = rss()
t = threading.Thread(target=work)
t.start()
t.join()
kept = rss() - start
memory.release()
print(json.dumps({"kept": kept, "after_trim": rss() - start}))
"""


def _kept(trim_from: int) -> dict[str, float]:
    out = subprocess.run([sys.executable, "-c", _SCENARIO, str(trim_from)], capture_output=True, text=True, check=True)
    return dict(json.loads(out.stdout))


@pytest.mark.skipif(not GLIBC, reason="glibc's allocator only")
def test_fixed_thresholds_give_a_threads_large_blocks_back() -> None:
    # glibc's sliding thresholds: after the first freed block the next ones come from the
    # thread's arena and stay at its top, trim or not (the load test's heavy phase saw this).
    sliding = _kept(0)
    assert sliding["after_trim"] > 10, sliding
    fixed = _kept(8 << 20)
    assert fixed["kept"] < 3 and fixed["after_trim"] < 3, fixed


def test_thresholds_without_glibc(monkeypatch: pytest.MonkeyPatch) -> None:
    if GLIBC:
        assert memory.fix_thresholds(8 << 20) is True
    monkeypatch.setattr(memory, "_LIBC", None)
    assert memory.fix_thresholds(8 << 20) is False


def _resident_kb(path: str, private: bool = False) -> int:
    """Rss of this process's mappings of ``path`` (kB, /proc/self/smaps); with ``private``
    only the pages no other process maps (MADV_PAGEOUT leaves shared pages where they are)."""
    fields = ("Private_Clean:", "Private_Dirty:") if private else ("Rss:",)
    total, inside = 0, False
    for line in open("/proc/self/smaps"):
        first = line.split(maxsplit=1)[0]
        if "-" in first and not first.endswith(":"):  # a mapping's header line
            inside = line.rstrip().endswith(path)
        elif inside and first in fields:
            total += int(line.split()[1])
    return total


@pytest.mark.skipif(platform.system() != "Linux", reason="madvise(MADV_PAGEOUT) is Linux's")
def test_page_out_drops_a_files_pages_and_keeps_its_contents(tmp_path) -> None:
    """The pages of a mapped file leave the resident set, and read back the same afterwards."""
    import mmap

    path = tmp_path / "library.bin"
    data = bytes(range(256)) * (4 << 12)  # 4 MiB
    path.write_bytes(data)
    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
        assert sum(m[k] for k in range(0, len(m), 4096)) >= 0  # touch every page
        before = _resident_kb(str(path))
        assert before >= 4000
        done = memory.page_out("library.bin")
        if done == 0:
            pytest.skip("the kernel refused MADV_PAGEOUT (Linux before 5.4)")
        assert done == len(data)
        assert _resident_kb(str(path)) < before / 4
        assert m[:] == data
    assert memory.page_out("no-such-library") == 0


def test_the_service_pages_out_the_compiler_and_its_kernels_still_run() -> None:
    """With the kernels on, the service hands the compiler library's pages back after start
    (service.state); the compiled kernels keep giving the numpy functions' answers."""
    import numpy as np
    from dmin.motion import fk_levels, jit, quat

    if not jit.enable():
        pytest.skip("numba is not installed (the jit extra)")
    rng = np.random.default_rng(3)
    lrot, lpos = quat.normalize(rng.normal(size=(5, 6, 4))), rng.normal(size=(5, 6, 3))
    parents = np.array([-1, 0, 1, 2, 1, 4])
    want = fk_levels.fk(lrot, lpos, parents)
    (lib,) = {ln.split()[-1] for ln in open("/proc/self/maps") if jit.COMPILER_LIBRARY in ln}
    assert memory.page_out(jit.COMPILER_LIBRARY) > 0
    # Of about 70 MB resident after a compile or a load. Counted over the pages only this
    # process maps: another process with numba loaded (a training run) shares the library's
    # pages, and those are not this process's to give back.
    assert _resident_kb(lib, private=True) < 8 << 10
    got = fk_levels.fk(lrot, lpos, parents)
    assert _resident_kb(lib, private=True) < 8 << 10  # a kernel's call does not read the compiler back
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)
