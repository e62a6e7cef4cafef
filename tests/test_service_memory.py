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
