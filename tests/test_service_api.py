"""The HTTP API in-process (FastAPI's TestClient): routes, error shape, limits, auth, metrics."""

from __future__ import annotations

import json
import os
import re
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from dmin.motion.bvh import parse_bvh
from dmin.motion.clipjson import clip_to_motion, motion_to_clip
from dmin.service.app import create_app
from dmin.service.settings import Settings
from fastapi.testclient import TestClient
from readiness import wait_ready

ROOT = Path(__file__).resolve().parent.parent
WALK = (ROOT / "service" / "examples" / "walk.bvh").read_text()
WAVE = (ROOT / "service" / "examples" / "wave.bvh").read_text()
BODY = {"before": {"bvh": WALK}, "after": {"bvh": WAVE}, "frames": 30}


def _client(onnx_pair: tuple[Path, Path], **kw: object) -> TestClient:
    settings = Settings(generator_path=onnx_pair[0], ain_path=onnx_pair[1], **kw)
    return TestClient(create_app(settings), raise_server_exceptions=False)



@pytest.fixture(scope="module")
def client(onnx_pair: tuple[Path, Path]) -> Iterator[TestClient]:
    with _client(onnx_pair) as c:
        wait_ready(c)
        yield c


def _error(r, status: int, code: str | None = None) -> dict:
    assert r.status_code == status, r.text
    body = r.json()
    assert set(body) == {"error"} and {"code", "message", "details", "request_id"} <= set(body["error"])
    assert body["error"]["request_id"] == r.headers["x-request-id"]
    if code is not None:
        assert body["error"]["code"] == code, body
    return body["error"]


# ---------------------------------------------------------------- health, model, docs


def test_health_ready_model(client: TestClient) -> None:
    assert client.get("/health").json() == {"status": "ok"}
    assert client.get("/ready").json()["ready"] is True
    m = client.get("/model").json()
    assert m["layout"]["names"][1] == "Hips" and m["classes"] == [5, 25, 45, 65, 85]
    assert m["generator"]["metadata"]["dmin.license"]
    assert [i["name"] for i in m["generator"]["inputs"]] == ["motion", "mask"]
    assert m["limits"]["max_body_bytes"] == 16 * 1024 * 1024 and m["limits"]["max_gap"] == 90


def test_ready_is_503_during_the_warm_up(onnx_pair: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    """A warm-up held on an event: /ready (and every model route) answers 503 until it passes,
    /health is 200 all along, and /ready turns 200 once the warm-up is let through."""
    from dmin.service.engine import Engine

    release = threading.Event()
    entered = threading.Event()
    real = Engine.warm_up

    def held(self: Engine) -> None:
        entered.set()
        assert release.wait(60), "the test never released the warm-up"
        real(self)

    monkeypatch.setattr(Engine, "warm_up", held)
    with _client(onnx_pair) as c:
        try:
            assert entered.wait(60), "the warm-up thread never started"
            r = c.get("/ready")
            assert r.status_code == 503 and r.json() == {"ready": False, "detail": "loading models / warming up"}
            assert c.get("/health").status_code == 200
            _error(c.get("/model"), 503, "not_ready")
            _error(c.post("/interpolate", json=BODY), 503, "not_ready")
        finally:
            release.set()
        wait_ready(c)
        assert c.get("/model").status_code == 200


def _strings(obj: object) -> list[str]:
    if isinstance(obj, dict):
        return [*obj, *(t for v in obj.values() for t in _strings(v))]
    if isinstance(obj, list):
        return [t for v in obj for t in _strings(v)]
    return [obj] if isinstance(obj, str) else []


_ABSOLUTE_PATH = re.compile(r"(?:/|~|[A-Za-z]:[\\/]|\\\\)")


@pytest.mark.parametrize("models", ["fixture", "shipped"])
def test_model_shows_no_absolute_paths(onnx_pair: tuple[Path, Path], models: str) -> None:
    """File names and versions, never a path of the serving host or of the training machine
    (the shipped models' training config names its cache and output folders)."""
    gen, ain = onnx_pair
    if models == "shipped":
        gen, ain = ROOT / "service" / "models" / gen.name, ROOT / "service" / "models" / ain.name
        if not gen.is_file():
            pytest.skip("no shipped models")
    with _client((gen, ain), warmup=False) as c:
        m = c.get("/model").json()
    texts = _strings(m)
    leaks = [t for t in texts if t.startswith(("/", "~")) or str(ROOT) in t or str(gen.parent) in t]
    assert not leaks, leaks
    assert m["generator"]["path"] == gen.name and m["ain"]["path"] == ain.name
    assert m["generator"]["metadata"]["dmin.model_version"]
    if models == "shipped":
        train = m["generator"]["metadata"]["dmin.config"]["train"]
        # the cache and run folder as the training command named them, never absolute
        assert train["cache"].endswith(".npz") and train["out"], train
        assert not any(_ABSOLUTE_PATH.match(train[k]) for k in ("cache", "out")), train


def test_openapi_documents_the_bodies(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    body = spec["paths"]["/interpolate"]["post"]["requestBody"]["content"]
    assert set(body) == {"application/json", "multipart/form-data"}
    assert {"InterpolateRequest", "BatchRequest", "LengthRequest", "InterpolateResponse"} <= set(
        spec["components"]["schemas"]
    )
    assert "/predict-length" in spec["paths"] and "/benchmark" in spec["paths"]
    assert client.get("/docs").status_code == 200


def test_not_found_and_method_not_allowed(client: TestClient) -> None:
    _error(client.get("/nope"), 404, "not_found")
    _error(client.get("/interpolate"), 405, "method_not_allowed")


# ---------------------------------------------------------------- interpolate


def test_interpolate_json(client: TestClient) -> None:
    r = client.post("/interpolate", json=BODY)
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["frames"] == 30 and d["frames_source"] == "request" and d["method"] == "dmin"
    assert d["fps"] == pytest.approx(30, rel=1e-4) and d["joints"][:2] == ["joint_Root", "Hips"]
    rot = np.asarray(d["transition"]["rotations"])
    assert rot.shape == (30, 22, 4)
    np.testing.assert_allclose(np.linalg.norm(rot, axis=-1), 1, atol=1e-5)
    assert np.asarray(d["transition"]["root_positions"]).shape == (30, 3)
    assert np.asarray(d["transition"]["trajectory"]).shape == (30, 3)
    assert d["bvh"] is None and d["ik_applied"] is True
    assert {"parse", "ain", "generator", "ik", "total"} <= set(d["timing_ms"])


def test_interpolate_bvh_out_and_context(client: TestClient) -> None:
    d = client.post("/interpolate", json={**BODY, "output": "bvh", "frames": 12}).json()
    out = parse_bvh(d["bvh"])
    assert out.num_frames == 12 and out.names == parse_bvh(WALK).names
    d = client.post("/interpolate", json={**BODY, "output": "bvh", "include_context": True}).json()
    out, a, b = parse_bvh(d["bvh"]), parse_bvh(WALK), parse_bvh(WAVE)
    assert out.num_frames == a.num_frames + 30 + b.num_frames
    np.testing.assert_allclose(out.lpos[: a.num_frames], a.lpos, atol=1e-4)
    np.testing.assert_allclose(out.lpos[-b.num_frames :], b.lpos, atol=1e-4)


def test_interpolate_ain_and_slerp(client: TestClient) -> None:
    d = client.post("/interpolate", json={**BODY, "frames": None}).json()
    assert d["frames_source"] == "ain" and d["frames"] in (5, 25, 45, 65, 85)
    d = client.post(
        "/interpolate",
        json={"before": BODY["before"], "after": BODY["after"], "method": "slerp", "frames": 8},
    ).json()
    assert d["method"] == "slerp" and d["frames"] == 8 and d["ik_applied"] is False


def test_interpolate_clip_form(client: TestClient) -> None:
    before, after = motion_to_clip(parse_bvh(WALK)), motion_to_clip(parse_bvh(WAVE))
    d = client.post(
        "/interpolate", json={"before": before, "after": after, "frames": 10, "output": "bvh"}
    ).json()
    via_bvh = client.post("/interpolate", json={**BODY, "frames": 10}).json()
    np.testing.assert_allclose(d["transition"]["rotations"], via_bvh["transition"]["rotations"], atol=1e-4)
    # The transition plus the clip's skeleton and fps is itself a clip.
    m = clip_to_motion({"skeleton": before["skeleton"], "fps": d["fps"], **d["transition"]})
    assert m.num_frames == 10
    np.testing.assert_allclose(m.lpos, parse_bvh(d["bvh"]).lpos, atol=1e-4)
    bad = {**before, "rotations": before["rotations"][:-1]}
    e = _error(client.post("/interpolate", json={"before": bad, "after": after}), 422, "invalid_clip")
    assert "root_positions" in e["message"] or "rotations" in e["message"]


def test_interpolate_reports_the_self_check(client: TestClient) -> None:
    """A pair long enough to check says what the check found, in JSON and multipart; the
    bundled 41-frame clips are too short for a 30-frame gap."""
    walk = (ROOT / "tests" / "fixtures" / "bandai" / "dataset-2_walk_normal_010.bvh").read_text()
    run = (ROOT / "tests" / "fixtures" / "bandai" / "dataset-2_run_active_048.bvh").read_text()
    d = client.post("/interpolate", json={"before": {"bvh": walk}, "after": {"bvh": run}, "frames": 30}).json()
    check = d["self_check"]
    assert set(check) == {"method", "dmin_error", "slerp_error", "base_error", "stretches"} and check["method"] == d["method"]
    assert check["stretches"] == 2 and check["base_error"] is None  # a pair that moves
    assert (check["method"] == "slerp") == (check["slerp_error"] < check["dmin_error"])
    assert d["ik_applied"] is (check["method"] == "dmin") and d["timing_ms"]["check"] > 0
    assert client.post("/interpolate", json=BODY).json()["self_check"] is None
    files = {"before": ("walk.bvh", walk), "after": ("run.bvh", run)}
    off = client.post("/interpolate", files=files, data={"frames": "30", "self_check": "false"}).json()
    assert off["self_check"] is None and off["method"] == "dmin"


def test_clips_at_two_frame_rates_over_every_route(client: TestClient) -> None:
    """A 30 fps walk and the wave at 60 fps (every second frame the 30 fps wave's), as JSON, as
    uploaded files and as a batch item: answered in the walk's rate, as the 30 fps pair is."""
    from dataclasses import replace

    from dmin.motion.bvh import write_bvh
    from dmin.motion.resample import resample

    wave = parse_bvh(WAVE)
    r, p = resample(wave.lrot, wave.lpos, np.arange(0.0, 2 * (wave.num_frames - 1) + 1e-9) / 2)
    wave60 = write_bvh(replace(wave, lrot=r, lpos=p, frame_time=wave.frame_time / 2))
    same = client.post("/interpolate", json={**BODY, "after": {"bvh": write_bvh(wave)}}).json()
    answers = [
        client.post("/interpolate", json={**BODY, "after": {"bvh": wave60}}).json(),
        client.post("/interpolate", files={"before": ("walk.bvh", WALK), "after": ("wave.bvh", wave60)}, data={"frames": "30"}).json(),
        client.post("/interpolate/batch", json={"items": [{**BODY, "after": {"bvh": wave60}}]}).json()["results"][0],
    ]
    for got in answers:
        assert (got["frames"], got["fps"]) == (30, same["fps"])
        np.testing.assert_allclose(got["transition"]["rotations"], same["transition"]["rotations"], atol=1e-9)
    length = client.post("/predict-length", json={"before": {"bvh": WALK}, "after": {"bvh": wave60}}).json()
    assert length == client.post("/predict-length", json={"before": {"bvh": WALK}, "after": {"bvh": write_bvh(wave)}}).json()


def test_interpolate_multipart(client: TestClient) -> None:
    files = {"before": ("walk.bvh", WALK), "after": ("wave.bvh", WAVE)}
    r = client.post("/interpolate", files=files, data={"frames": "15", "output": "bvh", "ik": "false"})
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["frames"] == 15 and d["ik_applied"] is False and parse_bvh(d["bvh"]).num_frames == 15
    r = client.post("/interpolate", files=files, data={"frames": "", "method": "dmin"})
    assert r.json()["frames_source"] == "ain"
    e = _error(client.post("/interpolate", files={"before": ("a.bvh", WALK)}), 422, "validation_error")
    assert "after" in e["message"]
    _error(client.post("/interpolate", files=files, data={"bogus": "1"}), 422, "validation_error")
    _error(client.post("/interpolate", files=files, data={"frames": "many"}), 422, "validation_error")
    _error(client.post("/interpolate", files=files, data={"joint_map": "{"}), 400, "malformed_json")


# ---------------------------------------------------------------- client mistakes


@pytest.mark.parametrize(
    "content, status, code",
    [
        (b"", 400, "empty_body"),
        (b"{not json", 400, "malformed_json"),
        (b"[" * 200 + b"]" * 200, 400, "json_too_deep"),
        (json.dumps({"before": {"bvh": WALK}}).encode(), 422, "validation_error"),
        (json.dumps({**BODY, "frames": "ten"}).encode(), 422, "validation_error"),
        (json.dumps({**BODY, "frames": 0}).encode(), 422, "validation_error"),
        (json.dumps({**BODY, "frames": 500}).encode(), 422, "gap_too_long"),
        (json.dumps({**BODY, "method": "magic"}).encode(), 422, "validation_error"),
        (json.dumps({**BODY, "typo": 1}).encode(), 422, "validation_error"),
        (json.dumps({**BODY, "before": {"bvh": "HIERARCHY\nROOT x\n{"}}).encode(), 422, "invalid_bvh"),
        (json.dumps({**BODY, "before": {"bvh": ""}}).encode(), 422, "invalid_bvh"),
        (json.dumps({**BODY, "before": 7}).encode(), 422, "validation_error"),
        (json.dumps([1, 2]).encode(), 422, "validation_error"),
    ],
)
def test_client_mistakes_are_4xx(client: TestClient, content: bytes, status: int, code: str) -> None:
    r = client.post("/interpolate", content=content, headers={"content-type": "application/json"})
    e = _error(r, status, code)
    assert e["message"]
    assert len(r.content) < 20_000  # the offending input is not echoed back


def test_bvh_error_names_the_line(client: TestClient) -> None:
    lines = WALK.split("\n")
    lines[lines.index("MOTION") + 3] = "1 2 3"
    e = _error(
        client.post("/interpolate", json={**BODY, "before": {"bvh": "\n".join(lines)}}), 422, "invalid_bvh"
    )
    assert e["details"]["clip"] == "before" and e["details"]["line"] is not None


def test_unsupported_media_type(client: TestClient) -> None:
    _error(
        client.post("/interpolate", content=b"x", headers={"content-type": "text/plain"}),
        415,
        "unsupported_media_type",
    )


def test_body_limit(onnx_pair: tuple[Path, Path]) -> None:
    with _client(onnx_pair, max_body_bytes=4096) as c:
        _error(c.post("/interpolate", json=BODY), 413, "body_too_large")  # by Content-Length, even before ready
        wait_ready(c)  # a streamed body is counted as the route reads it, after the readiness check

        def chunks() -> Iterator[bytes]:  # no Content-Length: counted as it streams
            for _ in range(10):
                yield b" " * 1000

        _error(
            c.post("/interpolate", content=chunks(), headers={"content-type": "application/json"}),
            413,
            "body_too_large",
        )
        assert c.get("/health").status_code == 200


def test_skeleton_mismatch_names_the_joints(client: TestClient) -> None:
    before = WALK.replace("JOINT Head\n", "JOINT Kopf\n")
    after = WAVE.replace("JOINT Head\n", "JOINT Kopf\n")
    # The rig recognition takes the neck's child for the head; joint_map says so explicitly.
    found = client.post("/interpolate", json={**BODY, "before": {"bvh": before}, "after": {"bvh": after}})
    r = client.post(
        "/interpolate",
        json={**BODY, "before": {"bvh": before}, "after": {"bvh": after}, "joint_map": {"Kopf": "Head"}},
    )
    assert r.status_code == 200 and "Kopf" in r.json()["joints"]
    assert found.status_code == 200 and found.json()["transition"] == r.json()["transition"]
    e = _error(client.post("/interpolate", json={**BODY, "after": {"bvh": after}}), 422, "skeleton_mismatch")
    assert e["details"]["only_in_before"] == ["Head"]


# ---------------------------------------------------------------- batch, length


def test_batch(client: TestClient) -> None:
    items = [
        BODY,
        {**BODY, "frames": 10, "output": "bvh"},
        {**BODY, "before": {"bvh": "nonsense"}},
        {"before": 1},
    ]
    r = client.post("/interpolate/batch", json={"items": items})
    assert r.status_code == 200, r.text
    res = r.json()["results"]
    assert len(res) == 4
    assert res[0]["frames"] == 30 and res[1]["frames"] == 10 and parse_bvh(res[1]["bvh"]).num_frames == 10
    assert res[2]["error"]["code"] == "invalid_bvh" and res[3]["error"]["code"] == "validation_error"
    _error(client.post("/interpolate/batch", json={"items": []}), 422, "validation_error")
    _error(client.post("/interpolate/batch", json=[BODY]), 422, "validation_error")
    _error(client.post("/interpolate/batch", json={"items": [BODY] * 65}), 422, "too_many_items")


def test_predict_length(client: TestClient) -> None:
    d = client.post("/predict-length", json={"before": BODY["before"], "after": BODY["after"]}).json()
    assert d["frames"] in d["classes"] and len(d["probabilities"]) == len(d["classes"])
    assert abs(sum(d["probabilities"]) - 1) < 1e-4
    _error(client.post("/predict-length", json={"before": BODY["before"]}), 422, "validation_error")


# ---------------------------------------------------------------- metrics, benchmark


def test_metrics(client: TestClient) -> None:
    client.post("/interpolate", json=BODY)
    text = client.get("/metrics").text
    assert 'dmin_http_requests_total{method="POST",route="/interpolate",status="200"}' in text
    assert "dmin_http_request_duration_seconds_bucket" in text
    assert "dmin_generator_forward_seconds_bucket" in text
    assert 'route="/nope"' not in text  # unmatched paths share one label
    walk = (ROOT / "tests" / "fixtures" / "bandai" / "dataset-2_walk_normal_010.bvh").read_text()
    before = _self_checks(text)
    d = client.post("/interpolate", json={"before": {"bvh": walk}, "after": {"bvh": WAVE}, "frames": 30}).json()
    after = _self_checks(client.get("/metrics").text)
    assert d["self_check"] is not None
    assert after[d["self_check"]["method"]] == before.get(d["self_check"]["method"], 0.0) + 1


def _self_checks(text: str) -> dict[str, float]:
    """dmin_self_checks_total by method, from the Prometheus text."""
    out = {}
    for line in text.splitlines():
        if line.startswith("dmin_self_checks_total{"):
            out[line.split('"')[1]] = float(line.rsplit(" ", 1)[1])
    return out


def test_benchmark(client: TestClient) -> None:
    d = client.get("/benchmark", params={"runs": 3, "frames": "15,30"}).json()
    assert d["frames"] == [15, 30] and d["runs"] == 3
    for n in ("15", "30"):
        for stage in ("parse", "generator", "ik", "pipeline"):
            s = d["ms"][n][stage]
            assert 0 <= s["p50"] <= s["p95"] <= s["p99"]
    _error(client.get("/benchmark", params={"runs": 10_000}), 422, "too_many_runs")
    _error(client.get("/benchmark", params={"frames": "0"}), 422, "gap_too_long")
    _error(client.get("/benchmark", params={"frames": "x"}), 422, "validation_error")
    _error(client.get("/benchmark", params={"frames": "\u0661\u0665"}), 422, "validation_error")  # Arabic-Indic 15
    # within the runs limit, over the work budget: 200 runs of ten 90-frame gaps
    e = _error(client.get("/benchmark", params={"runs": 200, "frames": ",".join(["90"] * 10)}), 422, "too_much_work")
    assert e["details"] == {"work": 180_000, "limit": 6000}


# ---------------------------------------------------------------- faults, auth, CORS


def test_fault_is_500_with_request_id_and_server_survives(
    client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    pipeline = client.app.state.dmin.pipeline

    def boom(items):
        raise RuntimeError("simulated fault")

    monkeypatch.setattr(pipeline, "_run_generator", boom)
    r = client.post("/interpolate", json=BODY, headers={"x-request-id": "abc-123"})
    e = _error(r, 500, "internal_error")
    assert e["request_id"] == "abc-123" and "simulated" not in r.text
    res = client.post("/interpolate/batch", json={"items": [BODY]}).json()["results"]
    assert res[0]["error"]["code"] == "internal_error"
    monkeypatch.undo()
    assert client.post("/interpolate", json=BODY).status_code == 200


def test_token(onnx_pair: tuple[Path, Path]) -> None:
    with _client(onnx_pair, api_token="s3cret") as c:
        wait_ready(c)
        assert c.get("/health").status_code == 200 and c.get("/ready").status_code == 200
        for path in ("/model", "/metrics", "/openapi.json", "/docs", "/benchmark?runs=1&frames=5"):
            e = _error(c.get(path), 401, "unauthorized")
            assert "Bearer" in e["message"]
        _error(c.post("/interpolate", json=BODY), 401)
        _error(c.post("/interpolate", json=BODY, headers={"Authorization": "Bearer wrong"}), 401)
        _error(c.post("/interpolate", json=BODY, headers={"Authorization": "Basic s3cret"}), 401)
        ok = {"Authorization": "Bearer s3cret"}
        assert c.post("/interpolate", json=BODY, headers=ok).status_code == 200
        assert c.get("/model", headers=ok).status_code == 200
        # Every route of the app but the open ones, whatever routes are added later: a wrong
        # token is a 401 before the body is read.
        from fastapi.routing import APIRoute

        def walk(routes: list) -> Iterator[APIRoute]:
            for r in routes:
                if isinstance(r, APIRoute):
                    yield r
                elif hasattr(r, "original_router"):  # an included router (FastAPI >= 0.13x)
                    yield from walk(r.original_router.routes)

        open_paths = {"/health", "/ready", "/", "/static/{name}"}
        routes = [r for r in walk(c.app.routes) if r.path not in open_paths]  # type: ignore[attr-defined]
        assert {"/predict-length", "/interpolate/batch", "/rig"} <= {r.path for r in routes}
        for route in routes:
            path = route.path.replace("{name}", "walk.bvh")
            for method in route.methods - {"HEAD"}:
                r = c.request(method, path, json=BODY, headers={"Authorization": "Bearer wrong"})
                _error(r, 401, "unauthorized")
        assert c.post("/predict-length", json={"before": BODY["before"], "after": BODY["after"]}, headers=ok).status_code == 200


def test_ain_answer_is_clamped_to_max_gap(onnx_pair: tuple[Path, Path]) -> None:
    """DMIN_MAX_GAP bounds the AIN's choice too (its classes start at 5 frames), on both routes."""
    with _client(onnx_pair, max_gap=3) as c:
        wait_ready(c)
        d = c.post("/interpolate", json={**BODY, "frames": None}).json()
        assert d["frames_source"] == "ain" and d["frames"] == 3 and len(d["transition"]["rotations"]) == 3
        d = c.post("/predict-length", json={"before": BODY["before"], "after": BODY["after"]}).json()
        assert d["frames"] == 3
        _error(c.post("/interpolate", json={**BODY, "frames": 4}), 422, "gap_too_long")


def test_work_budgets_from_the_environment(onnx_pair: tuple[Path, Path]) -> None:
    with _client(onnx_pair, max_work=1000, max_output=500) as c:
        wait_ready(c)
        e = _error(c.post("/interpolate", json=BODY), 422, "too_much_work")
        assert e["details"]["budget"] == "DMIN_MAX_WORK" and "DMIN_MAX_WORK" in e["message"]
        res = c.post("/interpolate/batch", json={"items": [BODY]}).json()["results"]
        assert res[0]["error"]["code"] == "too_much_work"
        m = c.get("/model").json()
        assert m["limits"]["max_work"] == 1000 and m["limits"]["max_output"] == 500


def test_cors(onnx_pair: tuple[Path, Path], client: TestClient) -> None:
    hdr = {"Origin": "https://example.org"}
    assert "access-control-allow-origin" not in client.get("/health", headers=hdr).headers
    with _client(onnx_pair, cors_origins=["https://example.org"]) as c:
        r = c.options("/interpolate", headers={**hdr, "Access-Control-Request-Method": "POST"})
        assert r.headers.get("access-control-allow-origin") == "https://example.org"


def test_settings_from_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DMIN_MAX_BODY_BYTES", "2048")
    monkeypatch.setenv("DMIN_CORS_ORIGINS", "https://a.example, https://b.example")
    monkeypatch.setenv("DMIN_API_TOKEN", "")
    s = Settings()
    assert s.max_body_bytes == 2048 and s.cors_origins == ["https://a.example", "https://b.example"]
    assert s.api_token is None
    assert s.generator_path.name == "dmin-generator.onnx" and s.generator_path.parent.name == "models"


def test_missing_model_fails_at_start(tmp_path: Path) -> None:
    app = create_app(Settings(generator_path=tmp_path / "none.onnx", ain_path=tmp_path / "none2.onnx"))
    with pytest.raises(Exception, match="not found"), TestClient(app):
        pass


def test_malloc_arenas_are_capped_at_start(onnx_pair: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    import platform

    import dmin.service.app as app_module

    calls: list[int] = []
    monkeypatch.setattr(app_module, "limit_malloc_arenas", lambda n: calls.append(n) or True)
    create_app(Settings(generator_path=onnx_pair[0], ain_path=onnx_pair[1]))
    create_app(Settings(generator_path=onnx_pair[0], ain_path=onnx_pair[1], malloc_arenas=0))
    assert calls == [2]  # the default; 0 leaves glibc alone
    monkeypatch.undo()
    if platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
        assert app_module.limit_malloc_arenas(2) is True


def test_malloc_thresholds_are_fixed_at_start(onnx_pair: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    import dmin.service.app as app_module

    calls: list[int] = []
    monkeypatch.setattr(app_module, "fix_thresholds", lambda n: calls.append(n) or True)
    create_app(Settings(generator_path=onnx_pair[0], ain_path=onnx_pair[1]))
    create_app(Settings(generator_path=onnx_pair[0], ain_path=onnx_pair[1], malloc_trim_from=0))
    assert calls == [8 << 20]  # the default; 0 leaves glibc's sliding thresholds


def test_heavy_requests_give_memory_back(client: TestClient, monkeypatch: pytest.MonkeyPatch) -> None:
    """After a request that moved a megabyte or more the freed heap goes back to the kernel
    (service.memory); small requests do not pay for a trim."""
    from dmin.service import memory

    calls: list[int] = []
    monkeypatch.setattr(memory, "release_soon", lambda: calls.append(1) or True)
    assert client.get("/health").status_code == 200
    assert calls == []
    big = {**BODY, "before": {"bvh": WALK + " " * memory.TRIM_FROM}}
    assert client.post("/interpolate", json=big).status_code == 200
    assert calls == [1]


def test_memory_release_without_glibc(monkeypatch: pytest.MonkeyPatch) -> None:
    import platform

    from dmin.service import memory

    if platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
        assert memory.release_soon() is True
        assert isinstance(memory.release(), bool)
    monkeypatch.setattr(memory, "_TRIM", None)
    assert memory.release() is False and memory.release_soon() is False


def test_large_bodies_are_parsed_off_the_event_loop(client: TestClient, monkeypatch: pytest.MonkeyPatch) -> None:
    """A body of body.OFF_LOOP_FROM bytes or more is parsed in a worker thread (orjson and
    pydantic hold the event loop for as long as the body is large); a small one is not."""
    import dmin.service.body as body

    seen: list[str] = []
    real = body.run_cpu

    async def spy(fn, *args, **kw):
        seen.append(getattr(fn, "__name__", "?"))
        return await real(fn, *args, **kw)

    monkeypatch.setattr(body, "run_cpu", spy)
    from dmin.motion.bvh import write_bvh

    short = write_bvh(parse_bvh(WALK).slice(0, 3))
    small = {"before": {"bvh": short}, "after": {"bvh": short}, "frames": 5}
    assert len(json.dumps(small)) < body.OFF_LOOP_FROM
    assert client.post("/interpolate", json=small).status_code == 200
    assert seen == []
    pad = " " * body.OFF_LOOP_FROM
    big = {**BODY, "before": {"bvh": WALK + pad}}
    assert client.post("/interpolate", json=big).status_code == 200
    assert client.post("/interpolate/batch", json={"items": [big]}).status_code == 200
    assert client.post("/predict-length", json={"before": big["before"], "after": BODY["after"]}).status_code == 200
    assert seen == ["parse_model", "load_json", "parse_model"]


def test_cpu_work_runs_on_at_most_one_thread_per_core() -> None:
    """service.offload: however many requests offload work at once, at most as many threads
    as there are cores run it (the event loop then waits behind no more of them)."""
    import threading

    import anyio
    from dmin.service import offload

    lock = threading.Lock()
    running, peak = [0], [0]
    go = threading.Event()

    def work(k: int) -> int:
        with lock:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
        go.wait(0.05)  # long enough for the others to pile up if they could
        with lock:
            running[0] -= 1
        return k

    async def main() -> list[int]:
        out: list[int] = []

        async def one(k: int) -> None:
            out.append(await offload.run_cpu(work, k))

        async with anyio.create_task_group() as tg:
            for k in range(4 * offload.cores() + 2):
                tg.start_soon(one, k)
        return out

    done = anyio.run(main)
    assert sorted(done) == list(range(4 * offload.cores() + 2))
    assert 1 <= peak[0] <= offload.cores()


def test_heavy_work_runs_one_request_at_a_time() -> None:
    """service.offload's heavy lane: however many large requests offload work at once, one runs
    (the event loop then competes for the GIL with one of them); ordinary work is not held."""
    import threading

    import anyio
    from dmin.service import offload

    lock = threading.Lock()
    running, peak = {"heavy": 0, "light": 0, "any": 0}, {"heavy": 0, "light": 0, "any": 0}

    def work(kind: str) -> str:
        with lock:
            for k in {kind, "any"}:
                running[k] += 1
                peak[k] = max(peak[k], running[k])
        threading.Event().wait(0.02)  # long enough for the others to pile up if they could
        with lock:
            for k in {kind, "any"}:
                running[k] -= 1
        return kind

    async def main() -> list[str]:
        out: list[str] = []

        async def one(kind: str) -> None:
            out.append(await offload.run_cpu(work, kind, heavy=kind == "heavy"))

        async with anyio.create_task_group() as tg:
            for k in range(12):
                tg.start_soon(one, "heavy" if k % 2 else "light")
        return out

    done = anyio.run(main)
    assert sorted(done) == ["heavy"] * 6 + ["light"] * 6
    assert peak["heavy"] == 1
    assert peak["any"] <= offload.cores()


def test_large_requests_skip_the_micro_batcher(client: TestClient) -> None:
    """A body of offload.HEAVY_FROM bytes or more runs alone in the heavy lane, not through the
    micro-batcher; the answer is the same."""
    from dmin.service import offload

    batcher = client.app.state.dmin.batcher
    n = batcher.items
    small = client.post("/interpolate", json=BODY)
    assert small.status_code == 200 and batcher.items == n + 1
    big = {**BODY, "before": {"bvh": WALK + " " * offload.HEAVY_FROM}}
    r = client.post("/interpolate", json=big)
    assert r.status_code == 200 and batcher.items == n + 1
    assert r.json()["transition"] == small.json()["transition"]


def test_gil_switch_interval_is_a_setting(onnx_pair: tuple[Path, Path]) -> None:
    """DMIN_GIL_SWITCH_MS sets the interpreter's thread switch interval when the app is made."""
    import sys

    old = sys.getswitchinterval()
    try:
        _client(onnx_pair, gil_switch_ms=2.5)
        assert sys.getswitchinterval() == pytest.approx(0.0025)
        _client(onnx_pair)
        assert sys.getswitchinterval() == pytest.approx(Settings().gil_switch_ms / 1000)
    finally:
        sys.setswitchinterval(old)


def test_jit_is_a_setting(onnx_pair: tuple[Path, Path]) -> None:
    """DMIN_JIT=false runs the numpy functions; true compiles the kernels where numba is
    installed (the jit extra), before the models load."""
    from dmin.motion import jit
    from dmin.service.state import ServiceState

    available = jit.enable()
    try:
        for on in (False, True, False):
            state = ServiceState(Settings(generator_path=onnx_pair[0], ain_path=onnx_pair[1], jit=on, warmup=False))
            state.load()
            try:
                assert state.jit == jit.ENABLED == (on and available)
            finally:
                state.close()
    finally:
        if available:
            jit.enable()


def test_jit_cache_seed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, onnx_pair: tuple[Path, Path]) -> None:
    """DMIN_JIT_CACHE_SEED: the seed's files that NUMBA_CACHE_DIR lacks are copied there before
    the kernels load (same relative paths); a file already there is kept; without
    NUMBA_CACHE_DIR, or without the seed folder, nothing is copied."""
    from dmin.motion import jit
    from dmin.service.state import ServiceState

    seed, cache = tmp_path / "seed", tmp_path / "cache"
    (seed / "work" / "motion").mkdir(parents=True)
    (seed / "work" / "motion" / "fast_rig.fit_pose-1.py311.nbi").write_bytes(b"index")
    (seed / "work" / "motion" / "fast_rig.fit_pose-1.py311.1.nbc").write_bytes(b"code")
    (cache / "work" / "motion").mkdir(parents=True)
    (cache / "work" / "motion" / "fast_rig.fit_pose-1.py311.nbi").write_bytes(b"newer")
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    assert jit.seed_cache(seed) == 0 and not (cache / "work" / "motion" / "fast_rig.fit_pose-1.py311.1.nbc").exists()
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(cache))
    assert jit.seed_cache(tmp_path / "absent") == 0
    state = ServiceState(Settings(generator_path=onnx_pair[0], ain_path=onnx_pair[1], jit=False, jit_cache_seed=seed, warmup=False))
    state.load()  # DMIN_JIT=false: the seed is not read
    state.close()
    assert not (cache / "work" / "motion" / "fast_rig.fit_pose-1.py311.1.nbc").exists()
    assert jit.seed_cache(seed) == 1
    assert (cache / "work" / "motion" / "fast_rig.fit_pose-1.py311.1.nbc").read_bytes() == b"code"
    assert (cache / "work" / "motion" / "fast_rig.fit_pose-1.py311.nbi").read_bytes() == b"newer"
    assert jit.seed_cache(seed) == 0
    blocked = tmp_path / "a-file"
    blocked.write_text("")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(blocked / "cache"))  # cannot be made: a file's child
    assert jit.seed_cache(seed) == 0


def test_batch_size_limit_and_timing(onnx_pair: tuple[Path, Path]) -> None:
    """DMIN_MAX_BATCH_ITEMS items are served, one more is 422; the batch's total time is the
    pipeline's own, within the call's wall time."""
    import time

    with _client(onnx_pair, max_batch_items=2) as c:
        wait_ready(c)
        t0 = time.perf_counter()
        r = c.post("/interpolate/batch", json={"items": [BODY, BODY]})
        wall_ms = 1000 * (time.perf_counter() - t0)
        assert r.status_code == 200 and len(r.json()["results"]) == 2
        assert 0 < r.json()["timing_ms"]["total"] <= wall_ms
        e = _error(c.post("/interpolate/batch", json={"items": [BODY] * 3}), 422, "too_many_items")
        assert e["details"] == {"items": 3, "limit": 2}


def test_benchmark_bounds_at_their_edges(onnx_pair: tuple[Path, Path]) -> None:
    """runs x the sum of the gaps equal to DMIN_MAX_BENCHMARK_WORK runs, one more frame is 422;
    gaps of 1 and of the model's longest are valid, 0 and one more are not."""
    with _client(onnx_pair, max_benchmark_work=6) as c:
        wait_ready(c)
        assert c.get("/benchmark?runs=2&frames=1,2").status_code == 200
        e = _error(c.get("/benchmark?runs=1&frames=7"), 422, "too_much_work")
        assert e["details"] == {"work": 7, "limit": 6}
        _error(c.get("/benchmark?runs=1&frames=0"), 422, "gap_too_long")
    with _client(onnx_pair) as c:
        wait_ready(c)
        top = c.get("/model").json()["limits"]["max_gap"]
        assert c.get(f"/benchmark?runs=1&frames=1,{top}").status_code == 200
        _error(c.get(f"/benchmark?runs=1&frames={top + 1}"), 422, "gap_too_long")


@pytest.mark.parametrize(
    "cores, processes, expected", [(2, 1, 2), (2, 2, 1), (1, 1, 1), (16, 1, 2), (16, 8, 2), (16, 16, 1), (3, 2, 1)]
)
def test_default_batch_workers(monkeypatch: pytest.MonkeyPatch, cores: int, processes: int, expected: int) -> None:
    """Two batch workers where each server process has two cores, else one."""
    from dmin.service import batcher, offload

    monkeypatch.setattr(offload, "cores", lambda: cores)
    assert batcher.default_workers(processes) == expected


@pytest.mark.parametrize("setting, processes", [(0, 1), (0, 64), (3, 64)])
def test_batcher_takes_its_workers_from_the_settings(
    onnx_pair: tuple[Path, Path], setting: int, processes: int
) -> None:
    """DMIN_BATCH_WORKERS, or 0: the default for DMIN_WORKERS processes (each process builds its
    app with the process count, which `dmin serve --workers` passes on)."""
    from dmin.service.batcher import default_workers

    with _client(onnx_pair, batch_workers=setting, workers=processes) as c:
        wait_ready(c)
        assert c.app.state.dmin.batcher.workers == (setting or default_workers(processes))
        assert len(c.app.state.dmin.batcher._tasks) == c.app.state.dmin.batcher.workers


def test_serve_passes_the_process_count_on(monkeypatch: pytest.MonkeyPatch, onnx_pair: tuple[Path, Path]) -> None:
    """`dmin serve --workers 2` starts its workers with DMIN_WORKERS=2 in their environment, from
    which each builds its settings."""
    import argparse

    from dmin.service import cli, workers

    seen: dict[str, object] = {}

    def run(host: str, port: int, n: int, config: dict) -> int:
        seen.update(n=n, env=dict(os.environ), config=config)
        return 0

    monkeypatch.setattr(workers, "run", run)
    monkeypatch.setattr(workers, "supported", lambda: True)
    monkeypatch.setattr(cli.signal, "signal", lambda *a: None)  # this process's SIGTERM stays
    monkeypatch.delenv("DMIN_WORKERS", raising=False)
    args = argparse.Namespace(generator=str(onnx_pair[0]), ain=str(onnx_pair[1]), host="127.0.0.1", port=0, workers=2)
    with monkeypatch.context() as m:
        m.setattr(os, "environ", dict(os.environ))  # _serve writes the workers' environment here
        assert cli._serve(args) == 0
    assert seen["n"] == 2 and seen["env"]["DMIN_WORKERS"] == "2"  # type: ignore[index]
    assert "host" not in seen["config"] and seen["config"]["timeout_graceful_shutdown"] == 5  # type: ignore[operator,index]
