"""The preview page at ``/``: its routes in-process, its files on disk, and the page for real in
headless Chromium against the live service (tests/web/preview.mjs, playwright-core driving
Debian's /usr/bin/chromium; no browser download).

The browser test needs ``node``, ``tests/web/node_modules`` (``npm ci`` in tests/web) and a
Chromium (``DMIN_CHROMIUM``, default /usr/bin/chromium); .ci/run installs all three. Without
them it skips locally and fails under CI (``CI`` set). Its screenshot is kept in
artifacts/web/ (and copied to docs/images/web-preview.png with DMIN_UPDATE_DOC_IMAGES=1).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from dmin.motion.bvh import read_bvh
from dmin.service.app import create_app
from dmin.service.settings import Settings
from fastapi.testclient import TestClient
from web.liveserver import live_server  # tests/ is on sys.path (pytest's rootdir insertion)

ROOT = Path(__file__).resolve().parent.parent
STATIC = ROOT / "service" / "static"
WEB = ROOT / "tests" / "web"
BANDAI = ROOT / "tests" / "fixtures" / "bandai"
BEFORE, AFTER = "dataset-2_walk_normal_010.bvh", "dataset-2_wave-left-hand_active_011.bvh"


# ----------------------------------------------------------------------------- files and routes


def test_static_modules_resolve_and_three_is_vendored() -> None:
    """Every relative import of the page's modules names a file in service/static/, the import
    map points at the vendored three.js, and the vendored build is the pinned npm package's."""
    html = (STATIC / "index.html").read_text()
    imap = json.loads(re.search(r'<script type="importmap">(.*?)</script>', html, re.S).group(1))
    assert imap["imports"]["three"] == "./static/three.module.min.js"
    assert not re.search(r"https?://", html), "no CDN or other host at run time"
    for js in STATIC.glob("*.js"):
        code = re.sub(r"/\*.*?\*/", "", js.read_text(), flags=re.S)  # doc comments show example imports
        for spec in re.findall(r"""(?:from|import)\s*["']([^"']+)["']""", code):
            if spec == "three":
                continue
            assert spec.startswith("./") and (STATIC / spec[2:]).is_file(), f"{js.name} imports {spec}"
    # three r17x+ splits its build in two: the module imports the core.
    assert 'from"./three.core.min.js"' in (STATIC / "three.module.min.js").read_text()
    size = sum((STATIC / f).stat().st_size for f in ("three.module.min.js", "three.core.min.js"))
    assert size < 1_000_000
    assert "MIT" in (STATIC / "three.LICENSE.txt").read_text()
    pinned = json.loads((WEB / "package.json").read_text())["devDependencies"]["three"]
    pkg = WEB / "node_modules" / "three"
    if pkg.is_dir():
        assert json.loads((pkg / "package.json").read_text())["version"] == pinned
        for f in ("three.module.min.js", "three.core.min.js"):
            assert (pkg / "build" / f).read_bytes() == (STATIC / f).read_bytes(), f
        assert (pkg / "examples/jsm/controls/OrbitControls.js").read_bytes() == (STATIC / "OrbitControls.js").read_bytes()


def test_page_bvh_code_matches_the_motion_core(tmp_path: Path) -> None:
    """The page draws what the service means: service/static/bvh.js (run by node) gives the
    joints' world positions that motion.kinematics.fk gives, End Sites included."""
    node = shutil.which("node")
    if node is None:
        if os.environ.get("CI"):
            pytest.fail("node not found: CI must run the page's BVH code")
        pytest.skip("node not found")
    from dmin.motion.kinematics import fk
    from dmin.motion.quat import mul_vec

    for name in (BEFORE, "dataset-2_walk-turn-left_exhausted_038.bvh"):
        r = subprocess.run([node, str(WEB / "fk.mjs"), str(BANDAI / name)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        js = json.loads(r.stdout)
        m = read_bvh(BANDAI / name)
        grot, gpos = fk(m.lrot, m.lpos, m.parents)
        got = np.asarray(js["positions"]).reshape(js["numFrames"], len(js["names"]), 3)
        joints = [k for k, end in enumerate(js["isEnd"]) if not end]
        assert [js["names"][k] for k in joints] == m.names and js["numFrames"] == m.num_frames
        np.testing.assert_allclose(got[:, joints], gpos, atol=1e-3)
        # End Sites: the tip past each leaf joint.
        for k, end in enumerate(js["isEnd"]):
            if end:
                j = m.names.index(js["names"][k].removesuffix("_end"))
                tip = gpos[:, j] + mul_vec(grot[:, j], np.asarray(m.end_sites[j]))
                np.testing.assert_allclose(got[:, k], tip, atol=1e-3)
        assert js["names"][js["trajectory"]] == "Hips"
        assert js["frameTime"] == pytest.approx(m.frame_time)


@pytest.fixture(scope="module")
def client(onnx_pair: tuple[Path, Path]):
    settings = Settings(generator_path=onnx_pair[0], ain_path=onnx_pair[1], api_token="tok", warmup=False)
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        yield c


def test_page_routes(client: TestClient) -> None:
    # The page and its scripts hold no data: open even with DMIN_API_TOKEN set.
    r = client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html") and "importmap" in r.text
    for name, mt in (("app.js", "text/javascript"), ("three.module.min.js", "text/javascript"), ("style.css", "text/css")):
        r = client.get(f"/static/{name}")
        assert r.status_code == 200 and r.headers["content-type"].startswith(mt), name
        assert r.headers["cache-control"] == "no-cache"
    for bad in ("nope.js", "..%2Fapp.py", ".hidden.js", "index.htm"):
        r = client.get(f"/static/{bad}")
        assert r.status_code == 404 and r.json()["error"]["code"] == "not_found", bad
    # What the page calls still needs the token: the clips and the API.
    assert client.get("/examples/walk.bvh").status_code == 401
    r = client.get("/examples/walk.bvh", headers={"Authorization": "Bearer tok"})
    assert r.status_code == 200 and r.text.startswith("HIERARCHY")
    assert client.get("/model").status_code == 401
    # Not in the API schema.
    paths = client.get("/openapi.json", headers={"Authorization": "Bearer tok"}).json()["paths"]
    assert "/" not in paths and not any(p.startswith("/static") for p in paths)


def test_page_script_ids_are_in_the_page() -> None:
    """Every element app.js looks up by id is in index.html (a missing one throws at run time)."""
    html = (STATIC / "index.html").read_text()
    ids = set(re.findall(r'\bid="([^"]+)"', html))
    used = set(re.findall(r"""\$\(["']([\w-]+)["']\)""", (STATIC / "app.js").read_text()))
    assert {"rig", "rig-title", "rig-joints", "rig-carried", "rig-missing"} <= used
    assert used <= ids, sorted(used - ids)


def test_page_rig_panel_shows_the_rig_answer(client: TestClient) -> None:
    """The Rig panel's content (service/static/rig.js, run by node) from real POST /rig answers:
    the mapping row by row, carried and missing joints, up axis, scale, frame rate; a rate DMIN
    refuses is said. (The browser run, tests/web/preview.mjs, does not look at the panel yet.)"""
    node = shutil.which("node")
    if node is None:
        if os.environ.get("CI"):
            pytest.fail("node not found: CI must run the page's rig panel code")
        pytest.skip("node not found")
    walk = (ROOT / "service" / "examples" / "walk.bvh").read_text()
    cmu = (ROOT / "tests" / "fixtures" / "cmu" / "salsa_01_cut.bvh").read_text()
    slow = re.sub(r"^Frame Time:.*$", "Frame Time: 0.2", walk, count=1, flags=re.M)
    auth = {"Authorization": "Bearer tok"}
    answers = []
    for text in (walk, cmu, slow):
        r = client.post("/rig", json={"clip": {"bvh": text}}, headers=auth)
        assert r.status_code == 200, r.text
        answers.append(r.json())
    code = (f"import {{ rigSummary, rigFailure }} from {json.dumps((STATIC / 'rig.js').as_uri())};"
            "const a = JSON.parse((await import('node:fs')).readFileSync(0, 'utf8'));"
            "console.log(JSON.stringify([...a.map((x, k) => rigSummary(x, `clip${k}.bvh`)), rigFailure('no legs', 'x.bvh')]));")
    r = subprocess.run([node, "--input-type=module", "-e", code], input=json.dumps(answers), capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    bandai, foreign, refused, failed = json.loads(r.stdout)
    assert bandai["title"] == "clip0.bvh: 22 joints mapped, native (the model's own skeleton)" and bandai["ok"]
    assert bandai["rows"] == [list(kv) for kv in answers[0]["joints"].items()] and bandai["warning"] == ""
    assert dict(bandai["facts"]) == {"up axis": "y", "scale": "\u00d71", "frame rate": "30 fps", "frames": "41"}
    assert bandai["missing"] == "Every model joint found." and bandai["carried"] == "No joints carried."
    assert foreign["title"].startswith("clip1.bvh: 19 joints mapped, retargeted") and ["lThigh", "UpperLeg_L"] in foreign["rows"]
    assert "lIndex1" in foreign["carried"] and foreign["missing"].endswith("Toes_L, Toes_R")
    assert dict(foreign["facts"])["frame rate"] == "60 fps (resampled to 30)"
    assert not refused["ok"] and "unsupported_frame_rate" in refused["warning"]
    assert not failed["ok"] and failed["warning"] == "no legs" and failed["rows"] == []


# ----------------------------------------------------------------------------- in Chromium


def _browser_tools() -> tuple[str, str] | str:
    node = shutil.which("node")
    chromium = os.environ.get("DMIN_CHROMIUM", "/usr/bin/chromium")
    if node is None:
        return "node not found"
    if not (WEB / "node_modules" / "playwright-core").is_dir():
        return "tests/web/node_modules missing (cd tests/web && npm ci)"
    if not Path(chromium).exists():
        return f"no Chromium at {chromium} (apt-get install chromium)"
    return node, chromium


@pytest.fixture(scope="module")
def browser_tools() -> tuple[str, str]:
    tools = _browser_tools()
    if isinstance(tools, str):
        if os.environ.get("CI"):
            pytest.fail(tools + ": CI must run the browser test")
        pytest.skip(tools)
    return tools


@pytest.mark.slow
def test_preview_page_in_chromium(browser_tools: tuple[str, str], onnx_pair: tuple[Path, Path], tmp_path: Path) -> None:
    node, chromium = browser_tools
    out = tmp_path / "out"
    out.mkdir()
    with live_server(onnx_pair[0], onnx_pair[1], tmp_path / "server.log", token="web-tok") as base:
        r = subprocess.run([node, str(WEB / "preview.mjs"), "--url", base, "--before", str(BANDAI / BEFORE),
                            "--after", str(BANDAI / AFTER), "--out", str(out), "--frames", "30",
                            "--chromium", chromium, "--token", "web-tok"],
                           capture_output=True, text=True, timeout=240, cwd=WEB)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["errors"] == [], res["errors"]
    # Before the token was typed in, the page's one call (GET /model) was refused, and it said so.
    assert res["before_token"] and all("401" in e for e in res["before_token"])

    nb, na = read_bvh(BANDAI / BEFORE).num_frames, read_bvh(BANDAI / AFTER).num_frames
    assert res["frames"] == 30 and res["segments"] == [nb, 30, na] and res["numFrames"] == nb + 30 + na
    assert res["playing"] and res["paused"]
    assert res["label_transition"].endswith("transition") and res["label_before"].endswith("before")
    # Frames render: the canvas changes from frame to frame, and only transition frames show the
    # transition colour (the ground trail keeps a thin orange line in every frame).
    c = res["census"]
    assert c["before"]["lit"] > 2000 and c["transition"]["lit"] > 2000
    assert res["changed_before_transition"] > 0.01 and res["changed_transition_after"] > 0.01
    assert c["transition"]["orange"] > 5 * max(c["before"]["orange"], c["after"]["orange"], 100)
    # Interp beside: a green figure at the same frame, same gap, method slerp.
    assert res["interp_method"] == "slerp" and res["interp_frames"] == 30
    assert c["interp"]["green"] > 2000 and c["transition"]["green"] == 0

    # The download is the stitched clip, and the project's parser reads it.
    m = read_bvh(Path(res["download_path"]))
    assert m.num_frames == nb + 30 + na and res["download_name"].endswith(".bvh")
    np.testing.assert_allclose(m.lpos[:nb], read_bvh(BANDAI / BEFORE).lpos, atol=1e-4)

    # The bundled pair, and the AIN's choice of length.
    assert res["example_names"].startswith("walk.bvh (41 frames)") and res["frames_disabled_with_auto"]
    a = res["auto"]
    assert a["source"] == "ain" and "chosen by the AIN" in res["auto_status"]
    assert a["segments"] == [41, a["frames"], 41] and a["numFrames"] == 82 + a["frames"]

    # Keys from both clips: listed by transition frame, sent, marked on the timeline, and the
    # stitched answer holds each key's pose at its frame (the bundled walk -> wave, 41 frames each).
    assert "Key not added: the clip has frames 1\u201341, not 99" in res["key_refused"]
    assert res["key_list"] == ["frame 10 \u2190 before frame 20", "frame 22 \u2190 after frame 5"]
    assert res["keys_sent"] == [10, 22] and "through 2 keys" in res["keys_status"]
    assert [float(x.rstrip("%")) for x in res["key_marks"]] == pytest.approx([100 * 50 / 111, 100 * 62 / 111], abs=1e-3)
    assert res["label_key"].endswith("transition \u00b7 key") and res["label_after_key"].endswith("transition")
    k = read_bvh(Path(res["keys_bvh_path"]))
    walk, wave = read_bvh(ROOT / "service" / "examples" / "walk.bvh"), read_bvh(ROOT / "service" / "examples" / "wave.bvh")
    assert k.num_frames == 41 + 30 + 41
    for frame, clip, src in ((10, walk, 19), (22, wave, 4)):
        d = np.abs(np.sum(k.lrot[41 + frame - 1] * clip.lrot[src], axis=-1))
        assert np.degrees(2 * np.arccos(np.clip(d, 0, 1))).max() < 1e-3
        np.testing.assert_allclose(k.lpos[41 + frame - 1, 0], clip.lpos[src, 0], atol=1e-3)
    assert "keys[0]: frame 10 is outside the transition's 1..8" in res["keys_outside"]
    assert "(change or remove that key)" in res["keys_outside"] and res["keys_marked"] == [res["key_list"][0]]
    assert "keys need a set gap: turn auto off" in res["keys_auto"]
    assert res["keys_cleared"] == 0
    assert len(res["keys_refusals"]) == 2 and all("422" in e for e in res["keys_refusals"])

    shot = out / "web-preview.png"
    assert shot.stat().st_size > 10_000
    keep = ROOT / "artifacts" / "web"
    keep.mkdir(parents=True, exist_ok=True)
    shutil.copy(shot, keep / "web-preview.png")
    shutil.copy(out / "web-keys.png", keep / "web-keys.png")
    if os.environ.get("DMIN_UPDATE_DOC_IMAGES"):
        shutil.copy(shot, ROOT / "docs" / "images" / "web-preview.png")
