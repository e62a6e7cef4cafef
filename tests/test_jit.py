"""motion.jit: the kernels' warm-up compiles every machine-code version that requests use, so that
no request pays for a compile (seconds for the IK's sweeps), and a fresh container seeded with
an image's cache (DMIN_JIT_CACHE_SEED, tests/test_service_packaging.py) compiles nothing.

The requests run in a fresh interpreter: in this one, other tests have already called the
kernels with whatever types they use."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from dmin.motion import jit

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.skipif(not jit.enable(), reason="numba is not installed (the jit extra)")

SCRIPT = r"""
import importlib, json, sys
from pathlib import Path
from dmin.motion import jit
assert jit.enable()

def signatures():
    out = {}
    for name in jit.MODULES:
        mod = importlib.import_module(name)
        for fn in mod.JIT:
            out[f"{name}.{fn}"] = sorted(str(s) for s in getattr(mod, fn).signatures)
    return out

warmed = signatures()
from fastapi.testclient import TestClient
from dmin.service.app import create_app
from dmin.service.settings import Settings

root = Path(sys.argv[1])
ex, fx = root / "service" / "examples", root / "tests" / "fixtures"
walk, wave = (ex / "walk.bvh").read_text(), (ex / "wave.bvh").read_text()
salsa = (fx / "cmu" / "salsa_01_cut.bvh").read_text()  # 60 fps
martial = (fx / "cmu" / "martial_03_cut.bvh").read_text()  # 120 fps
idle = (fx / "reactidle" / "001_acted_cut.bvh").read_text()
bodies = [
    {"before": {"bvh": walk}, "after": {"bvh": wave}, "frames": 10, "output": "bvh"},
    {"before": {"bvh": walk}, "after": {"bvh": wave}, "output": "json", "include_context": True},
    {"before": {"bvh": salsa}, "after": {"bvh": salsa}, "frames": 60, "output": "bvh", "include_context": True},
    {"before": {"bvh": salsa}, "after": {"bvh": salsa}, "output": "json", "ik": False},
    {"before": {"bvh": idle}, "after": {"bvh": idle}, "frames": 24, "output": "bvh"},
    {"before": {"bvh": salsa}, "after": {"bvh": martial}, "frames": 60, "output": "bvh"},  # two rates
    {"before": {"bvh": walk}, "after": {"bvh": wave}, "frames": 30, "method": "slerp", "output": "bvh"},
    {"before": {"bvh": salsa}, "after": {"bvh": salsa}, "frames": 60, "output": "json",
     "keys": [{"frame": 30, "bvh": salsa.split("Frame Time:")[1].splitlines()[5]}],
     "root_path": {"points": [{"frame": k, "position": [0.0, 90.0, 0.1 * k]} for k in range(1, 61, 3)], "weight": 0.7}},
    {"before": {"bvh": walk}, "after": {"bvh": wave}, "frames": 30, "output": "bvh",
     "keys": [{"frame": 12, "bvh": walk.split("MOTION")[1].strip().split("\n")[22]}],
     "root_path": {"points": [{"frame": 20, "position": [40.0, 95.0, 310.0]}]}},
]
# the JSON clip form (its reader and writer are numpy: no kernel runs before the requests)
from dmin.motion import clipjson
from dmin.motion.bvh import read_bvh
clip = clipjson.motion_to_clip(read_bvh(ex / "walk.bvh"))
bodies.append({"before": clip, "after": clip, "frames": 15, "output": "json"})
sys.path.insert(0, str(root / "tests"))  # this interpreter is not pytest's: tests/readiness.py
from readiness import wait_ready
with TestClient(create_app(Settings(warmup=True, api_token=None))) as c:
    wait_ready(c)  # the warm-up runs in a thread: a request before it ends gets 503 not_ready
    for body in bodies:
        r = c.post("/interpolate", json=body)
        assert r.status_code == 200, r.text
    r = c.post("/interpolate/batch", json={"items": bodies[:3]})
    assert r.status_code == 200, r.text
    r = c.post("/predict-length", json={"before": {"bvh": salsa}, "after": {"bvh": salsa}})
    assert r.status_code == 200, r.text
    files = {"before": ("a.bvh", martial), "after": ("b.bvh", martial)}
    r = c.post("/interpolate", files=files, data={"frames": "90", "output": "bvh"})
    assert r.status_code == 200, r.text
after = signatures()
print(json.dumps({k: sorted(set(after[k]) - set(warmed[k])) for k in after if after[k] != warmed[k]}))
"""


def test_no_request_compiles_a_kernel() -> None:
    """After jit.enable() (the kernels' warm()), the model's own skeleton and foreign rigs at
    other rates, BVH and JSON in and out, IK on and off, context echoed, a batch and
    /predict-length add no machine-code version to any kernel."""
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(ROOT)], cwd=ROOT, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    added = json.loads(out.stdout.strip().splitlines()[-1])
    assert added == {}, added


def test_arg_copies_only_what_a_kernel_would_compile_anew() -> None:
    a = np.zeros((3, 4))
    assert jit.arg(a) is a
    ro = np.broadcast_to(np.zeros(4), (3, 4))
    for view in (ro, a.T, a[:, ::2], a.astype(np.float32)):
        got = jit.arg(view)
        assert got.flags.c_contiguous and got.flags.writeable and got.dtype == np.float64
        np.testing.assert_array_equal(got, view)
    assert jit.arg([1, 2], np.int64).dtype == np.int64
