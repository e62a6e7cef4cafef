"""The Blender add-on (clients/blender/dmin_blender), for real: headless Blender (the ``bpy``
module, ``pip install bpy==5.0.1``) imports a Bandai BVH pair with its own importer, the add-on's
operator calls the real service on a loopback port, and the armature's evaluated world positions
are checked against forward kinematics of the service's JSON answer (within 0.01 cm), and the
before / after frames against FK of the BVH files.

Blender runs in its own interpreter (bpy pins numpy < 2): ``DMIN_BLENDER_PYTHON``, else
``.venv-blender/bin/python`` (what .ci/run builds), else this one if it has bpy. Without one the
Blender tests skip locally and fail under CI (``CI`` set): they must not pass by skipping there.
The pure-Python parts of the add-on (HTTP client, joint-map guess) are tested here directly.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest
from dmin.motion.bvh import read_bvh
from dmin.motion.clipjson import clip_to_motion
from dmin.motion.kinematics import fk
from web.liveserver import live_server  # tests/ is on sys.path (pytest's rootdir insertion)

ROOT = Path(__file__).resolve().parent.parent
ADDON = ROOT / "clients" / "blender" / "dmin_blender"
SCENARIO = ROOT / "clients" / "blender" / "tests" / "scenario.py"
BANDAI = ROOT / "tests" / "fixtures" / "bandai"
# Blender's world from the BVH's axes: the importer's default conversion (forward -Z, up Y).
WORLD_FROM_BVH = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
FEET_HANDS = ("Foot_L", "Toes_L", "Foot_R", "Toes_R", "Hand_L", "Hand_R")
TOL_CM = 0.01


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"dmin_blender_{name}", ADDON / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# ----------------------------------------------------------------------------- no Blender needed


def test_guess_joint_map() -> None:
    names = _load("names")
    model = ["joint_Root", "Hips", "UpperLeg_L", "UpperLeg_R", "Hand_L", "Head"]
    bones = ["rig:joint_root", "rig:hips", "rig:upperleg.L", "rig:upperleg.R", "LeftHand", "Head"]
    mapping, unmatched = names.guess_joint_map(bones, model)
    assert mapping == {"rig:joint_root": "joint_Root", "rig:hips": "Hips", "rig:upperleg.L": "UpperLeg_L",
                       "rig:upperleg.R": "UpperLeg_R", "LeftHand": "Hand_L"}
    assert unmatched == []
    # Two bones that normalise alike are left for the user rather than guessed.
    mapping, unmatched = names.guess_joint_map(["hips", "HIPS"], ["Hips"])
    assert mapping == {} and unmatched == ["Hips"]


class _Handler(BaseHTTPRequestHandler):
    def log_message(self, *args: object) -> None:
        pass

    def do_POST(self) -> None:
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        if self.headers.get("Authorization") != "Bearer s3cret":
            self._send(401, {"error": {"code": "unauthorized", "message": "missing or wrong bearer token",
                                       "details": None, "request_id": "r1"}})
        else:
            self._send(200, {"echo": body})

    def do_GET(self) -> None:
        self._send(502, b"<html>bad gateway</html>")

    def _send(self, status: int, obj: object) -> None:
        data = obj if isinstance(obj, bytes) else json.dumps(obj).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)


def test_client_errors_and_token() -> None:
    client = _load("client")
    srv = ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    base = f"http://127.0.0.1:{srv.server_address[1]}"
    try:
        assert client.request("POST", base, "/interpolate", {"a": 1}, token="s3cret") == {"echo": {"a": 1}}
        with pytest.raises(client.ServiceError) as e:
            client.interpolate(base, {"a": 1}, token="wrong")
        assert e.value.status == 401 and e.value.code == "unauthorized" and "bearer token" in e.value.message
        with pytest.raises(client.ServiceError, match="HTTP 502"):
            client.model_info(base)
    finally:
        srv.shutdown()
        srv.server_close()
    with pytest.raises(client.ServiceError, match="cannot reach"):
        client.request("GET", base, "/model", timeout=2)
    with pytest.raises(client.ServiceError, match="must look like"):
        client.endpoint("file:///etc/passwd", "/model")


class _FakeService(BaseHTTPRequestHandler):
    """Answers each path with what ``server.answers`` holds for it and records the requests."""

    def log_message(self, *args: object) -> None:
        pass

    def do_POST(self) -> None:
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        self.server.seen.append((self.path, self.headers.get("Authorization"), body))  # type: ignore[attr-defined]
        status, obj = self.server.answers[self.path]  # type: ignore[attr-defined]
        data = json.dumps(obj).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)


class _FakeServer(ThreadingHTTPServer):
    def __init__(self, answers: dict[str, tuple[int, object]]) -> None:
        super().__init__(("127.0.0.1", 0), _FakeService)
        self.answers = answers  # path -> (status, JSON answer)
        self.seen: list[tuple[str, str | None, object]] = []  # (path, Authorization, body)


def _error_body(code: str, message: str) -> dict:
    return {"error": {"code": code, "message": message, "details": None, "request_id": "r2"}}


def test_rig_mapping_from_the_service(onnx_pair: tuple[Path, Path]) -> None:
    """The add-on's POST /rig call and what it makes of the answer (a real one, from the app),
    and when it falls back to its own guess: only when the service cannot say."""
    from dmin.service.app import create_app
    from dmin.service.settings import Settings
    from fastapi.testclient import TestClient

    client, names = _load("client"), _load("names")
    walk = (ROOT / "service" / "examples" / "walk.bvh").read_text()
    renamed = re.sub(r"^(\s*(?:ROOT|JOINT)\s+)(\S+)", lambda m: m.group(1) + "rig:" + m.group(2).lower(), walk, flags=re.M)
    bones = list(read_bvh(ROOT / "service" / "examples" / "walk.bvh").names)
    settings = Settings(generator_path=onnx_pair[0], ain_path=onnx_pair[1], warmup=False)
    with TestClient(create_app(settings)) as app:
        answer = app.post("/rig", json={"clip": {"bvh": renamed}}).json()
    assert names.joint_map_from_rig(answer) == {"rig:" + b.lower(): b for b in bones}
    lines = names.rig_lines(answer)
    assert lines[0] == "22 bones mapped (the model's own skeleton), up y, scale 1" and lines[1] == "30 fps"
    lines = names.rig_lines({**answer, "kind": "retarget", "fps": 60.0, "carried": [f"f{k}" for k in range(9)],
                             "missing": ["Toes_L"], "supported": False, "reason": "too slow"})
    assert lines[1:] == ["60 fps (resampled to 30)", "carried: f0, f1, f2, f3, f4, f5 (+3 more)", "no bone for: Toes_L",
                         "DMIN will refuse it: too slow"]

    srv = _FakeServer({"/rig": (200, answer)})
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    base = f"http://127.0.0.1:{srv.server_address[1]}"
    clip = {"skeleton": {"joints": []}, "fps": 30.0}
    try:
        assert client.rig_mapping(base, clip, {"rig:hips": "Hips"}, "z", token="t0") == answer
        assert srv.seen[-1] == ("/rig", "Bearer t0", {"clip": clip, "joint_map": {"rig:hips": "Hips"}, "up": "z"})
        client.rig_mapping(base, clip)
        assert srv.seen[-1] == ("/rig", None, {"clip": clip})  # defaults are left to the service
        # An older service without the route: the add-on's own guess stands in.
        srv.answers["/rig"] = (404, _error_body("not_found", "no route"))
        with pytest.raises(client.ServiceError) as e:
            client.rig_mapping(base, clip)
        assert e.value.status == 404 and client.unreachable(e.value)
        # A refusal is the answer, not a reason to guess.
        srv.answers["/rig"] = (422, _error_body("not_humanoid", "no humanoid legs found"))
        with pytest.raises(client.ServiceError) as e:
            client.rig_mapping(base, clip)
        assert e.value.code == "not_humanoid" and not client.unreachable(e.value)
    finally:
        srv.shutdown()
        srv.server_close()
    with pytest.raises(client.ServiceError) as e:
        client.rig_mapping(base, clip, timeout=2)
    assert e.value.status is None and client.unreachable(e.value)

    # The local guess targets the bundled model's joints when the service cannot name its own.
    assert list(names.BANDAI_JOINTS) == bones
    scenario_names = {b: ("rig:" + b.lower()[:-2] + "." + b[-1]) if b.endswith(("_L", "_R")) else "rig:" + b.lower()
                      for b in bones}
    mapping, unmatched = names.guess_joint_map(list(scenario_names.values()), list(names.BANDAI_JOINTS))
    assert mapping == {v: k for k, v in scenario_names.items()} and unmatched == []
    assert names.guess_lines(mapping, ["Toes_L"], "service unreachable") == [
        "guessed by name here (service unreachable): 22 bones renamed", "no bone for: Toes_L"]


# ----------------------------------------------------------------------------- in Blender


def _blender_python() -> str | None:
    cands = [os.environ.get("DMIN_BLENDER_PYTHON"), str(ROOT / ".venv-blender" / "bin" / "python"), sys.executable]
    for c in cands:
        if c and Path(c).exists():
            r = subprocess.run([c, "-c", "import bpy"], capture_output=True, timeout=120)
            if r.returncode == 0:
                return c
    return None


@pytest.fixture(scope="module")
def blender_python() -> str:
    py = _blender_python()
    if py is None:
        msg = "no Python with bpy (pip install bpy==5.0.1 into .venv-blender, or set DMIN_BLENDER_PYTHON)"
        if os.environ.get("CI"):
            pytest.fail(msg + ": CI must run the Blender tests")
        pytest.skip(msg)
    return py


@pytest.fixture(scope="module")
def service(onnx_pair: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory):
    log = tmp_path_factory.mktemp("blender-server") / "server.log"
    with live_server(onnx_pair[0], onnx_pair[1], log, token="t0ken") as base:
        yield base


def _scenario(py: str, url: str, out: Path, before: str, after: str, *extra: str) -> dict:
    cmd = [py, str(SCENARIO), "--url", url, "--token", "t0ken", "--before", str(_path(before)),
           "--after", str(_path(after)), "--out", str(out), *extra]
    # Blender's user folder in the test's tmp dir: installing the extension touches nothing else.
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(out.parent / "blender-user")}
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=out.parent, env=env)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    return json.loads(out.read_text())


def _path(name: str) -> Path:
    """A Bandai fixture, or one of the service's bundled examples."""
    return BANDAI / name if (BANDAI / name).is_file() else ROOT / "service" / "examples" / name


def _world(res: dict, frames: range, names: list[str]) -> np.ndarray:
    """Blender's world positions (F, J, 3) -> the BVH's axes, in the clip's units."""
    w = np.array([[res["world"][str(f)][n] for n in names] for f in frames])
    return w @ WORLD_FROM_BVH  # row vectors: x_bvh = W^T x_world


def _fk_answer(res: dict) -> tuple[list[str], np.ndarray]:
    """FK of the service's answer, in the skeleton of the before clip the add-on sent."""
    req, tr = res["request"]["before"], res["answer"]["transition"]
    m = clip_to_motion({"skeleton": req["skeleton"], "fps": req["fps"], "root_positions": tr["root_positions"],
                        "rotations": tr["rotations"], "joint_positions": tr["joint_positions"]})
    return m.names, fk(m.lrot, m.lpos, m.parents)[1]


def _fk_file(name: str) -> np.ndarray:
    m = read_bvh(_path(name))
    return fk(m.lrot, m.lpos, m.parents)[1]


def _check(res: dict, before: str, after: str) -> None:
    lay, scale = res["layout"], res["scale"]
    tol = TOL_CM * scale  # clip units: Blender units, i.e. centimetres times the import scale
    n = res["answer"]["frames"]
    assert lay["transition_last"] - lay["transition_first"] + 1 == n
    # The add-on read Blender's Bandai skeleton back as the file's OFFSETs (in Blender units).
    file_b = read_bvh(_path(before))
    sent = np.array([j["offset"] for j in res["request"]["before"]["skeleton"]["joints"]])
    np.testing.assert_allclose(sent, file_b.offsets * scale, atol=1e-3 * scale)

    # The inserted frames: what Blender shows is what the service answered.
    names, ref = _fk_answer(res)
    got = _world(res, range(lay["transition_first"], lay["transition_last"] + 1), names)
    err = np.linalg.norm(got - ref, axis=-1)
    model_names = [res["renames"].get(n, n) for n in FEET_HANDS]
    cols = [names.index(n) for n in model_names]
    assert err[:, cols].max() < tol, f"feet/hands off by {err[:, cols].max() / scale:.5f} cm"
    assert err.max() < tol, f"a joint off by {err.max() / scale:.5f} cm"
    # The transition moves (it is not the rest pose or one held frame).
    assert n == 1 or np.ptp(ref[:, cols], axis=0).max() > 1.0 * scale

    # Before and after play as their BVH files (after: on this armature, whose rest pose holds
    # another file's Hips OFFSET, so the add-on keyed a copy of it when needed).
    bone_names = res["bone_names"]
    for fk_pos, first in ((_fk_file(before), lay["before_first"]), (_fk_file(after), lay["after_first"])):
        got = _world(res, range(first, first + len(fk_pos)), bone_names)
        assert np.abs(got - fk_pos * scale).max() < tol


BEFORE, AFTER = "dataset-2_walk_normal_010.bvh", "dataset-2_wave-left-hand_active_011.bvh"
BEFORE2, AFTER2 = "dataset-2_run_active_048.bvh", "dataset-2_walk-turn-left_exhausted_038.bvh"


@pytest.mark.slow
def test_blender_nla_strips(blender_python: str, service: str, tmp_path: Path) -> None:
    res = _scenario(blender_python, service, tmp_path / "nla.json", BEFORE, AFTER, "--frames", "30", "--result", "NLA",
                    "--install", "--import-with-addon")
    # Installed from its zip as an extension (Blender's own build tool validated the manifest).
    assert res["addon_module"] == "bl_ext.user_default.dmin_blender"
    ans = res["answer"]
    assert ans["frames"] == 30
    # The add-on sends 3.8 s of each clip (115 frames at 30 fps; the walk has 240, the wave 19),
    # enough for the service to check itself inside the walk at every gap.
    assert len(res["request"]["before"]["rotations"]) == _load("client").sent_frames(30.0) == 115
    assert len(res["request"]["after"]["rotations"]) == 19
    assert ans["self_check"] is not None and ans["self_check"]["stretches"] == 1
    assert ans["method"] == ("slerp" if ans["self_check"]["method"] == "slerp" else "dmin")
    assert ans["self_check"]["method"] == "dmin" or not ans["ik_applied"]
    _check(res, BEFORE, AFTER)
    # The panel draws every setting and both operators.
    for name in ("url", "dmin_token", "before_action", "after_action", "auto_gap", "frames", "method", "ik", "result",
                 "joint_map", "bvh_path", "fps", "dmin.guess_joint_map", "dmin.interpolate",
                 "use_keys", "keys_action", "use_root_path", "root_path_weight",
                 "before_bvh", "after_bvh", "import_scale", "dmin.import_bvh_pair"):
        assert name in res["panel"], name
    assert any(p.startswith("label:30 frames (requested)") for p in res["panel"])
    lay = res["layout"]
    assert lay["action"] is None  # the NLA plays, not an active action on top of it
    ((track, strips),) = lay["nla"]
    assert [s[2:] for s in strips] == [[1.0, 240.0], [241.0, 270.0], [271.0, 289.0]]
    assert strips[0][1] == Path(BEFORE).stem and strips[1][1].startswith("DMIN ")
    assert "keys" not in res["request"] and "root_path" not in res["request"]  # nothing keyed in the gap
    # The wave file's armature has another Hips OFFSET than the walk's: a copy keyed for this one.
    assert strips[2][1].startswith(Path(AFTER).stem) and strips[2][1].endswith("(on dataset-2_walk_normal_010)")


@pytest.mark.slow
def test_blender_action_joint_map_metres_auto_bvh(blender_python: str, service: str, tmp_path: Path) -> None:
    """Bones renamed (the guessed joint map sends the model's names), imported in metres, gap
    chosen by the AIN, one baked action, and the stitched BVH written."""
    bvh = tmp_path / "stitched.bvh"
    res = _scenario(blender_python, service, tmp_path / "act.json", BEFORE2, AFTER2, "--auto", "--result", "ACTION",
                    "--scale", "0.01", "--rename", "--bvh", str(bvh), "--bad-token-first")
    # A refused call changes nothing and says why.
    first = res["failed_first"]
    assert first["result"] == ["CANCELLED"] and "bearer token" in first["last_result"] and "HTTP 401" in first["last_result"]
    assert not any(a.startswith("DMIN") for a in first["actions"])
    assert res["answer"]["frames_source"] == "ain"
    assert res["guessed_joint_map"] == {v: k for k, v in res["renames"].items()}
    assert res["request"]["joint_map"] == res["guessed_joint_map"]
    # The map came from the service's recognition (POST /rig), shown in the panel; with no
    # service to ask, the add-on's own name guess finds the same one.
    assert res["rig_summary"].startswith("22 bones mapped (the model's own skeleton), up y, scale 100")  # metres -> cm
    assert res["rig_summary"].split("\n")[1] == "30 fps"
    assert res["offline_guess"]["map"] == res["guessed_joint_map"]
    assert res["offline_guess"]["summary"] == "guessed by name here (service unreachable): 22 bones renamed"
    _check(res, BEFORE2, AFTER2)
    lay = res["layout"]
    assert lay["nla"] == [] and lay["action"].startswith("DMIN ")
    n = res["answer"]["frames"]
    stitched = read_bvh(bvh)
    fb, fa = read_bvh(BANDAI / BEFORE2), read_bvh(BANDAI / AFTER2)
    assert stitched.num_frames == fb.num_frames + n + fa.num_frames
    assert stitched.names == [res["renames"][x] for x in fb.names]
    np.testing.assert_allclose(stitched.lpos[: fb.num_frames, 1], fb.lpos[:, 1] * 0.01, atol=1e-5)


@pytest.mark.slow
def test_blender_one_frame_gap(blender_python: str, service: str, tmp_path: Path) -> None:
    """One transition frame: its strip cannot be shorter than a frame, and the after clip must
    still start on the next frame (the bundled pair shares one rest pose: no copies)."""
    res = _scenario(blender_python, service, tmp_path / "one.json", "walk.bvh", "wave.bvh", "--frames", "1")
    assert res["answer"]["frames"] == 1
    _check(res, "walk.bvh", "wave.bvh")
    ((_, strips),) = res["layout"]["nla"]
    assert [s[1] for s in strips] == ["walk", "DMIN walk \u2192 wave", "wave"]
    assert [s[2] for s in strips] == [1.0, 42.0, 43.0]


@pytest.mark.slow
def test_blender_keys_inside_the_gap(blender_python: str, service: str, tmp_path: Path) -> None:
    """Poses blocked in the armature's active action inside the gap go as keys (frames counted
    from the gap's first frame); Blender then shows exactly those poses at those frames."""
    res = _scenario(blender_python, service, tmp_path / "keys.json", BEFORE, AFTER, "--frames", "30",
                    "--block", "10:200", "--block", "22:120", "--block", "40:100")  # 40: after the gap
    req = res["request"]
    assert [k["frame"] for k in req["keys"]] == [10, 22] and "root_path" not in req
    assert "through 2 keys" in res["last_result"] and res["blocking_kept"]
    _check(res, BEFORE, AFTER)
    f1 = res["layout"]["before_last"]
    walk = _fk_file(BEFORE)
    bones = res["bone_names"]
    for k, src in ((10, 200), (22, 120)):
        got = _world(res, range(f1 + k, f1 + k + 1), bones)[0]
        assert np.abs(got - walk[src]).max() < TOL_CM, f"key at gap frame {k}"
    # A neighbour is not the key pose: the key is a frame of the motion, not a hold.
    assert np.abs(_world(res, range(f1 + 9, f1 + 10), bones)[0] - walk[200]).max() > 0.1


@pytest.mark.slow
def test_blender_root_path(blender_python: str, service: str, tmp_path: Path) -> None:
    """Keys off, Root Path on: the hips' keyed locations inside the gap are the path (in the
    service's trajectory coordinates), and the inserted transition's hips pass through them."""
    res = _scenario(blender_python, service, tmp_path / "path.json", BEFORE, AFTER, "--frames", "30",
                    "--result", "ACTION", "--block", "8:235", "--block", "16:238", "--no-keys", "--root-path")
    req, ans = res["request"], res["answer"]
    assert "keys" not in req and ans["trajectory_joint"] == "Hips"
    pts = req["root_path"]["points"]
    assert [p["frame"] for p in pts] == [8, 16] and req["root_path"]["weight"] == 1.0
    hips = res["bone_names"].index("Hips")
    walk = _fk_file(BEFORE)
    traj = np.asarray(ans["transition"]["trajectory"])
    f1 = res["layout"]["before_last"]
    for p, src in zip(pts, (235, 238), strict=True):
        np.testing.assert_allclose(p["position"], walk[src, hips], atol=1e-3)
        np.testing.assert_allclose(traj[p["frame"] - 1], p["position"], atol=1e-3)
        got = _world(res, range(f1 + p["frame"], f1 + p["frame"] + 1), res["bone_names"])[0, hips]
        np.testing.assert_allclose(got, p["position"], atol=TOL_CM)
    _check(res, BEFORE, AFTER)
