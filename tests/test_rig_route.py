"""POST /rig in-process (FastAPI's TestClient): the mapping a transition would use for one clip's
rig, its errors in the service's error shape, and the token."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import pytest
from dmin.motion.bvh import read_bvh
from dmin.motion.clipjson import motion_to_clip
from dmin.service.app import create_app
from dmin.service.errors import APIError
from dmin.service.pipeline import Pipeline
from dmin.service.routes.rig import RigRequest, inspect_rig
from dmin.service.schemas import BVHClip
from dmin.service.settings import Settings
from fastapi.testclient import TestClient
from readiness import wait_ready

ROOT = Path(__file__).resolve().parent.parent
WALK_PATH = ROOT / "service" / "examples" / "walk.bvh"
WALK = WALK_PATH.read_text()
CMU = ROOT / "tests" / "fixtures" / "cmu" / "salsa_01_cut.bvh"
# The Bandai joints under Mixamo's names (its root has no Mixamo counterpart: a plain name).
MIXAMO = {
    "joint_Root": "Root", "Hips": "Hips", "Spine": "Spine", "Chest": "Spine1", "Neck": "Neck", "Head": "Head",
    "Shoulder_L": "LeftShoulder", "UpperArm_L": "LeftArm", "LowerArm_L": "LeftForeArm", "Hand_L": "LeftHand",
    "Shoulder_R": "RightShoulder", "UpperArm_R": "RightArm", "LowerArm_R": "RightForeArm", "Hand_R": "RightHand",
    "UpperLeg_L": "LeftUpLeg", "LowerLeg_L": "LeftLeg", "Foot_L": "LeftFoot", "Toes_L": "LeftToeBase",
    "UpperLeg_R": "RightUpLeg", "LowerLeg_R": "RightLeg", "Foot_R": "RightFoot", "Toes_R": "RightToeBase",
}  # fmt: skip
NOT_HUMANOID = """HIERARCHY
ROOT base
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT arm
  {
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 5 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333
0 0 0 0 0 0 0 0 0
0 0 0 0 0 0 0 0 0
"""


def _renamed(text: str, names: dict[str, str], prefix: str = "") -> str:
    return re.sub(r"^(\s*(?:ROOT|JOINT)\s+)(\S+)", lambda m: m.group(1) + prefix + names[m.group(2)], text, flags=re.M)


def _retimed(text: str, frame_time: float) -> str:
    return re.sub(r"^Frame Time:.*$", f"Frame Time: {frame_time:.7f}", text, count=1, flags=re.M)


def _client(onnx_pair: tuple[Path, Path], **kw: object) -> TestClient:
    settings = Settings(generator_path=onnx_pair[0], ain_path=onnx_pair[1], **kw)
    return TestClient(create_app(settings), raise_server_exceptions=False)


@pytest.fixture(scope="module")
def client(onnx_pair: tuple[Path, Path]) -> Iterator[TestClient]:
    with _client(onnx_pair) as c:
        wait_ready(c)
        yield c


@pytest.fixture(scope="module")
def model_names(client: TestClient) -> list[str]:
    return client.get("/model").json()["layout"]["names"]


def _error(r, status: int, code: str) -> dict:
    assert r.status_code == status, r.text
    body = r.json()
    assert set(body) == {"error"} and {"code", "message", "details", "request_id"} <= set(body["error"])
    assert body["error"]["code"] == code, body
    return body["error"]


def test_rig_bandai_example_is_native(client: TestClient, model_names: list[str]) -> None:
    r = client.post("/rig", json={"clip": {"bvh": WALK}})
    assert r.status_code == 200, r.text
    got = r.json()
    assert got["kind"] == "native" and got["supported"] is True and got["reason"] is None
    # Every body role found, and every joint (the root too) fed to the model as itself.
    assert len(got["roles"]) == 21 and got["roles"]["hips"] == "Hips" and got["roles"]["toes_l"] == "Toes_L"
    assert got["joints"] == {n: n for n in model_names}
    assert got["carried"] == [] and got["missing"] == []
    assert got["up"] == "y" and got["scale"] == pytest.approx(1.0, abs=1e-6)
    m = read_bvh(WALK_PATH)
    assert got["frames"] == m.num_frames and got["fps"] == pytest.approx(m.fps) and got["model_fps"] == pytest.approx(30.0)


def test_rig_mixamo_names_find_every_model_joint(client: TestClient, model_names: list[str]) -> None:
    r = client.post("/rig", json={"clip": {"bvh": _renamed(WALK, MIXAMO, "mixamorig:")}})
    assert r.status_code == 200, r.text
    got = r.json()
    assert got["kind"] == "native"  # the model's skeleton and zero pose under other names
    assert got["joints"] == {f"mixamorig:{MIXAMO[n]}": n for n in model_names}
    assert got["missing"] == [] and got["carried"] == []
    assert got["roles"]["upper_leg_l"] == "mixamorig:LeftUpLeg" and got["roles"]["chest"] == "mixamorig:Spine1"


def test_rig_json_clip_form_answers_like_bvh(client: TestClient) -> None:
    clip = motion_to_clip(read_bvh(WALK_PATH))
    a = client.post("/rig", json={"clip": clip}).json()
    b = client.post("/rig", json={"clip": {"bvh": WALK}}).json()
    assert a["joints"] == b["joints"] and a["kind"] == b["kind"] == "native" and a["frames"] == b["frames"]


def test_rig_foreign_rig_is_retargeted(client: TestClient, model_names: list[str]) -> None:
    """A CMU (cgspeed) clip at 60 fps: fingers, eyes and buttocks carried, no toes."""
    m = read_bvh(CMU)
    got = client.post("/rig", json={"clip": {"bvh": CMU.read_text()}}).json()
    assert got["kind"] == "retarget" and got["supported"] is True
    assert got["joints"]["lThigh"] == "UpperLeg_L" and got["joints"]["rShin"] == "LowerLeg_R"
    assert got["joints"]["hip"] == "Hips" and got["joints"]["abdomen"] == "Spine"
    assert got["missing"] == ["Toes_L", "Toes_R"]
    assert {"lIndex1", "rThumb2", "leftEye"} <= set(got["carried"])
    # Each clip joint is either read by the model or carried, never both, never dropped.
    assert sorted([*got["joints"], *got["carried"]]) == sorted(m.names)
    assert set(got["joints"].values()) | set(got["missing"]) <= set(model_names)
    assert got["up"] == "y" and 0.5 < got["scale"] < 2.0  # centimetres, like the model
    assert got["fps"] == pytest.approx(m.fps, rel=1e-4) and got["frames"] == m.num_frames


def test_rig_answer_is_what_interpolate_uses(client: TestClient) -> None:
    """A rig /rig calls supported interpolates with method dmin, in the clip's own joints."""
    text = CMU.read_text()
    assert client.post("/rig", json={"clip": {"bvh": text}}).json()["supported"]
    r = client.post("/interpolate", json={"before": {"bvh": text}, "after": {"bvh": text}, "frames": 20, "method": "dmin"})
    assert r.status_code == 200, r.text
    assert r.json()["joints"] == read_bvh(CMU).names


def test_rig_up_axis_override(client: TestClient) -> None:
    got = client.post("/rig", json={"clip": {"bvh": WALK}, "up": "z"}).json()
    # Not Y up is not the model's world: a retarget, with the axis as asked.
    assert got["kind"] == "retarget" and got["up"] == "z"
    _error(client.post("/rig", json={"clip": {"bvh": WALK}, "up": "w"}), 422, "validation_error")


def test_rig_frame_rates(client: TestClient) -> None:
    got = client.post("/rig", json={"clip": {"bvh": _retimed(WALK, 1 / 120)}}).json()
    assert got["supported"] is True and got["fps"] == pytest.approx(120.0, rel=1e-4)
    # Out of range: the mapping is still shown, with the reason method dmin would refuse it.
    got = client.post("/rig", json={"clip": {"bvh": _retimed(WALK, 0.2)}}).json()
    assert got["kind"] == "native" and got["supported"] is False
    assert got["reason"].startswith("unsupported_frame_rate") and "10 to 240" in got["reason"]


def test_rig_not_humanoid(client: TestClient) -> None:
    e = _error(client.post("/rig", json={"clip": {"bvh": NOT_HUMANOID}}), 422, "not_humanoid")
    assert "upper_leg_l" in e["details"]["missing_roles"]


def test_rig_bad_joint_map(client: TestClient) -> None:
    mixamo = _renamed(WALK, MIXAMO, "mixamorig:")
    e = _error(client.post("/rig", json={"clip": {"bvh": mixamo}, "joint_map": {"nope": "Hips"}}), 422, "invalid_joint_map")
    assert e["details"]["unknown"] == ["nope"]
    e = _error(client.post("/rig", json={"clip": {"bvh": mixamo}, "joint_map": {"mixamorig:Hips": "Pelvis"}}), 422,
               "invalid_joint_map")
    assert e["details"]["unknown_model_joints"] == ["Pelvis"]
    both = {"mixamorig:LeftUpLeg": "UpperLeg_L", "mixamorig:RightUpLeg": "UpperLeg_L"}
    e = _error(client.post("/rig", json={"clip": {"bvh": mixamo}, "joint_map": both}), 422, "invalid_joint_map")
    assert e["details"]["model_joint"] == "UpperLeg_L"
    # Knee and ankle swapped: the ankle's joint is not below the knee's.
    swapped = {"mixamorig:LeftFoot": "LowerLeg_L", "mixamorig:LeftLeg": "Foot_L"}
    e = _error(client.post("/rig", json={"clip": {"bvh": mixamo}, "joint_map": swapped}), 422, "hierarchy_mismatch")
    assert e["details"]["joint"] == "mixamorig:LeftLeg" and e["details"]["expected_ancestor"] == "mixamorig:LeftFoot"


def test_rig_partial_joint_map_overrides(client: TestClient) -> None:
    """A map naming one joint keeps the recognition for the rest: a CMU rig whose chest is
    declared to be its abdomen."""
    got = client.post("/rig", json={"clip": {"bvh": CMU.read_text()}, "joint_map": {"abdomen": "Chest"}})
    assert got.status_code == 200, got.text
    j = got.json()["joints"]
    assert j["abdomen"] == "Chest" and j["lThigh"] == "UpperLeg_L" and "Chest" not in [v for k, v in j.items() if k != "abdomen"]


def test_rig_bad_bodies(client: TestClient) -> None:
    e = _error(client.post("/rig", json={"clip": {"bvh": "HIERARCHY\nnope"}}), 422, "invalid_bvh")
    assert e["details"]["clip"] == "clip"
    _error(client.post("/rig", json={"clip": {"bvh": ""}}), 422, "invalid_bvh")
    _error(client.post("/rig", json={"clip": {"bvh": WALK}, "frames": 3}), 422, "validation_error")
    _error(client.post("/rig", content=b"", headers={"Content-Type": "application/json"}), 400, "empty_body")
    _error(client.post("/rig", content=b"clip", headers={"Content-Type": "text/plain"}), 415, "unsupported_media_type")
    _error(client.post("/rig", content=b'{"clip": {"bvh": ""}}'), 415, "unsupported_media_type")  # no Content-Type


def test_rig_needs_a_model() -> None:
    req = RigRequest(clip=BVHClip(bvh=WALK))
    with pytest.raises(APIError) as e:
        inspect_rig(Pipeline(None), req)
    assert e.value.status == 503 and e.value.code == "model_unavailable"


def test_rig_token(onnx_pair: tuple[Path, Path]) -> None:
    with _client(onnx_pair, api_token="s3cret") as c:
        wait_ready(c)
        body = {"clip": {"bvh": WALK}}
        _error(c.post("/rig", json=body), 401, "unauthorized")
        _error(c.post("/rig", json=body, headers={"Authorization": "Bearer wrong"}), 401, "unauthorized")
        r = c.post("/rig", json=body, headers={"Authorization": "Bearer s3cret"})
        assert r.status_code == 200 and r.json()["kind"] == "native"


def test_rig_in_openapi(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    op = spec["paths"]["/rig"]["post"]
    schema = op["requestBody"]["content"]["application/json"]["schema"]
    assert schema["required"] == ["clip"] and set(schema["properties"]) == {"clip", "joint_map", "up"}
    assert "RigResponse" in spec["components"]["schemas"]
    refs = set(re.findall(r"#/components/schemas/(\w+)", str(op)))
    assert refs <= set(spec["components"]["schemas"])
