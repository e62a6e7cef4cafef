"""End to end: the real server (``dmin serve`` under uvicorn) on a free loopback port, a real
Bandai BVH pair in BVH, multipart and JSON clip form."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from dmin.motion.bvh import parse_bvh
from dmin.motion.clipjson import motion_to_clip
from localserver import local_server, rss_mb

ROOT = Path(__file__).resolve().parent.parent
BEFORE = "dataset-2_walk_normal_010.bvh"
AFTER = "dataset-2_wave-left-hand_active_011.bvh"


@pytest.fixture(scope="module")
def server(onnx_pair: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict]:
    env = {
        **os.environ,
        "DMIN_GENERATOR_PATH": str(onnx_pair[0]),
        "DMIN_AIN_PATH": str(onnx_pair[1]),
        "DMIN_API_TOKEN": "",
        # The numpy functions: numba is not loaded (the footprint test checks it); the compiled
        # kernels' server is test_starts_small_with_the_kernels'.
        "DMIN_JIT": "false",
    }
    log = tmp_path_factory.mktemp("server") / "server.log"
    with local_server(env, log) as srv:  # a busy CI machine starts slowly: 120 s to be ready
        yield {"base": srv.base, "pid": srv.proc.pid, "ready_s": srv.ready_s, "log": log}


@pytest.fixture(scope="module")
def pair(bandai_dir: Path) -> tuple[str, str]:
    return (bandai_dir / BEFORE).read_text(), (bandai_dir / AFTER).read_text()


def _check_transition(d: dict, n: int) -> np.ndarray:
    assert d["frames"] == n
    rot = np.asarray(d["transition"]["rotations"])
    assert rot.shape == (n, 22, 4)
    np.testing.assert_allclose(np.linalg.norm(rot, axis=-1), 1.0, atol=1e-5)
    assert np.asarray(d["transition"]["trajectory"]).shape == (n, 3)
    return rot


def _same_rotation(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(np.abs(np.sum(a * b, axis=-1)) - 1.0).max())


def test_starts_fast_and_small(server: dict) -> None:
    r = httpx.get(server["base"] + "/health")
    assert r.status_code == 200 and r.json() == {"status": "ok"}
    # RSS <= 250 MB after warm-up is a property of the process, so it is asserted; ready <= 3 s
    # is a speed, measured by scripts/bench_service.py (a shared CI machine can take far longer).
    assert rss_mb(server["pid"]) <= 250, rss_mb(server["pid"])
    maps = Path(f"/proc/{server['pid']}/maps").read_text()
    assert "llvmlite" not in maps  # numba never loaded
    assert "/scipy/" not in maps  # a test dependency only (numpy's own BLAS is libscipy_openblas)


def test_starts_small_with_the_kernels(onnx_pair: tuple[Path, Path], tmp_path: Path, pair: tuple[str, str]) -> None:
    """DMIN_JIT=true (what the Docker image runs): numba loaded, the compiler library's pages
    handed back (service.memory.page_out), the process within the same 250 MB after start and
    after a request on a foreign rig at another rate."""
    from dmin.motion import jit

    if not jit.enable():
        pytest.skip("numba is not installed (the jit extra)")
    env = {**os.environ, "DMIN_GENERATOR_PATH": str(onnx_pair[0]), "DMIN_AIN_PATH": str(onnx_pair[1]), "DMIN_API_TOKEN": "", "DMIN_JIT": "true"}
    salsa = (ROOT / "tests" / "fixtures" / "cmu" / "salsa_01_cut.bvh").read_text()
    log = tmp_path / "server.log"
    with local_server(env, log) as srv:
        pid = srv.proc.pid
        assert "llvmlite" in Path(f"/proc/{pid}/maps").read_text()
        if "compiler library paged out: 0 MB" in log.read_text():
            pytest.skip("this kernel refuses MADV_PAGEOUT (Linux before 5.4): the compiler stays resident")
        assert rss_mb(pid) <= 250, rss_mb(pid)
        for before, after, n in ((salsa, salsa, 60), (*pair, 30)):
            r = httpx.post(srv.base + "/interpolate", json={"before": {"bvh": before}, "after": {"bvh": after}, "frames": n, "output": "bvh"}, timeout=60)
            assert r.status_code == 200, r.text
        assert rss_mb(pid) <= 250, rss_mb(pid)
    assert "compiler library paged out" in log.read_text()


def test_bvh_pair(server: dict, pair: tuple[str, str]) -> None:
    before, after = pair
    a, b = parse_bvh(before), parse_bvh(after)
    r = httpx.post(
        server["base"] + "/interpolate",
        json={"before": {"bvh": before}, "after": {"bvh": after}, "frames": 30, "output": "bvh"},
        timeout=30,
    )
    assert r.status_code == 200, r.text
    d = r.json()
    rot = _check_transition(d, 30)
    # The self-check ran where a clip holds two 10-frame contexts and the gap; the answer is the
    # method it chose
    assert (d["self_check"] is not None) == (max(a.num_frames, b.num_frames) >= 2 * 10 + 30)
    run = (Path(__file__).resolve().parent / "fixtures" / "bandai" / "dataset-2_run_active_048.bvh").read_text()
    checked = httpx.post(
        server["base"] + "/interpolate", json={"before": {"bvh": before}, "after": {"bvh": run}, "frames": 30}, timeout=30
    ).json()
    for x in (d, checked):
        c = x["self_check"]
        if c is not None:  # the base of a still pair is the generator's method, without IK
            assert x["method"] == ("slerp" if c["method"] == "slerp" else "dmin")
            assert c["method"] == "dmin" or not x["ik_applied"]
    assert checked["self_check"] is not None  # 240 and 60 frames
    # The keys are not repeated: the transition's first and last frames are new poses.
    assert _same_rotation(rot[0], a.lrot[-1]) > 1e-6 and _same_rotation(rot[-1], b.lrot[0]) > 1e-6
    out = parse_bvh(d["bvh"])
    assert out.num_frames == 30 and out.names == a.names and out.channels == a.channels
    assert out.frame_time == pytest.approx(a.frame_time)
    assert _same_rotation(out.lrot, rot) < 1e-6
    # Round trip through the service: its own BVH goes back in as a clip (accepted, in the same
    # skeleton), and the frames it echoes with include_context are the ones sent.
    r = httpx.post(
        server["base"] + "/interpolate",
        json={
            "before": {"bvh": d["bvh"]},
            "after": {"bvh": after},
            "frames": 5,
            "method": "slerp",
            "output": "bvh",
            "include_context": True,
        },
        timeout=30,
    )
    assert r.status_code == 200, r.text
    back = parse_bvh(r.json()["bvh"])
    assert back.names == a.names and back.channels == a.channels
    assert back.num_frames == 30 + 5 + b.num_frames
    np.testing.assert_allclose(back.lpos[:30], out.lpos, atol=1e-6)
    assert _same_rotation(back.lrot[:30], out.lrot) < 1e-12
    # The second transition starts from the last frame the first one wrote.
    first = np.asarray(r.json()["transition"]["rotations"])[0]
    assert _same_rotation(first, out.lrot[-1]) < _same_rotation(first, b.lrot[0])


def test_slerp_seams_are_exact(server: dict, pair: tuple[str, str]) -> None:
    """Interp puts frame k of n at t = k / (n + 1) between the keys: 0 and 1 are the keys. The
    expectation is scipy's Slerp per joint, not the service's own quaternion code."""
    from scipy.spatial.transform import Rotation, Slerp

    before, after = pair
    a, b = parse_bvh(before), parse_bvh(after)
    n = 9
    d = httpx.post(
        server["base"] + "/interpolate",
        json={"before": {"bvh": before}, "after": {"bvh": after}, "frames": n, "method": "slerp"},
        timeout=30,
    ).json()
    rot = _check_transition(d, n)
    t = np.arange(1, n + 1)[:, None, None] / (n + 1)
    for j in range(rot.shape[1]):
        keys = np.stack([a.lrot[-1, j], b.lrot[0, j]])
        ref = Slerp([0.0, 1.0], Rotation.from_quat(keys[:, [1, 2, 3, 0]]))(t[:, 0, 0]).as_quat()[:, [3, 0, 1, 2]]
        unit = rot[:, j] / np.linalg.norm(rot[:, j], axis=-1, keepdims=True)  # 6 decimals
        assert _same_rotation(unit, ref) < 1e-10, j  # 1 - |cos(half angle)|: ~1e-5 degree
    hips = np.asarray(d["transition"]["joint_positions"]["Hips"])
    np.testing.assert_allclose(hips, a.lpos[-1, 1] + t[:, :, 0] * (b.lpos[0, 1] - a.lpos[-1, 1]), atol=1e-5)


def test_include_context_reproduces_the_inputs(server: dict, pair: tuple[str, str]) -> None:
    before, after = pair
    a, b = parse_bvh(before), parse_bvh(after)
    d = httpx.post(
        server["base"] + "/interpolate",
        json={
            "before": {"bvh": before},
            "after": {"bvh": after},
            "frames": 20,
            "output": "bvh",
            "include_context": True,
        },
        timeout=30,
    ).json()
    out = parse_bvh(d["bvh"])
    na, nb = a.num_frames, b.num_frames
    assert out.num_frames == na + 20 + nb
    np.testing.assert_allclose(out.lpos[:na], a.lpos, atol=1e-4)
    np.testing.assert_allclose(out.lpos[-nb:], b.lpos, atol=1e-4)
    assert _same_rotation(out.lrot[:na], a.lrot) < 1e-8
    assert _same_rotation(out.lrot[-nb:], b.lrot) < 1e-8
    assert _same_rotation(out.lrot[na : na + 20], np.asarray(d["transition"]["rotations"])) < 1e-6


def test_multipart_like_curl(server: dict, pair: tuple[str, str]) -> None:
    before, after = pair
    r = httpx.post(
        server["base"] + "/interpolate",
        files={"before": ("a.bvh", before), "after": ("b.bvh", after)},
        data={"frames": "25", "output": "bvh"},
        timeout=30,
    )
    assert r.status_code == 200, r.text
    d = r.json()
    _check_transition(d, 25)
    assert parse_bvh(d["bvh"]).num_frames == 25


def test_json_clip_form(server: dict, pair: tuple[str, str]) -> None:
    before, after = pair
    a, b = parse_bvh(before), parse_bvh(after)
    d = httpx.post(
        server["base"] + "/interpolate",
        json={"before": motion_to_clip(a), "after": motion_to_clip(b), "frames": 30},
        timeout=30,
    ).json()
    rot = _check_transition(d, 30)
    ref = httpx.post(
        server["base"] + "/interpolate",
        json={"before": {"bvh": before}, "after": {"bvh": after}, "frames": 30},
        timeout=30,
    ).json()
    assert _same_rotation(rot, np.asarray(ref["transition"]["rotations"])) < 1e-5


def test_ain_and_errors(server: dict, pair: tuple[str, str]) -> None:
    before, after = pair
    base = server["base"]
    d = httpx.post(
        base + "/interpolate", json={"before": {"bvh": before}, "after": {"bvh": after}}, timeout=30
    ).json()
    assert d["frames_source"] == "ain"
    r = httpx.post(base + "/interpolate", content=b"{", headers={"content-type": "application/json"})
    assert r.status_code == 400 and r.json()["error"]["code"] == "malformed_json"
    r = httpx.post(
        base + "/interpolate", content=b"x" * (17 * 1024 * 1024), headers={"content-type": "application/json"}
    )
    assert r.status_code == 413
    assert httpx.get(base + "/health").status_code == 200
    m = httpx.get(base + "/metrics").text
    assert 'route="/interpolate"' in m and "dmin_generator_forward_seconds" in m
