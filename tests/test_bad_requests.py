"""A corpus of hand-made bad requests, each with the status and error code it must get.

Every case runs in-process against the real app (TestClient) with the bundled model pair. No
case may produce a 5xx; each gets the error shape with the request id. A few valid-but-odd
requests (non-unit quaternions, which docs/clip-format.md says are normalised) are here too,
with their 200.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from dmin.motion.bvh import parse_bvh
from dmin.motion.clipjson import motion_to_clip
from dmin.service.app import create_app
from dmin.service.settings import Settings
from fastapi.testclient import TestClient
from readiness import wait_ready

ROOT = Path(__file__).resolve().parent.parent
WALK = (ROOT / "service" / "examples" / "walk.bvh").read_text()
WAVE = (ROOT / "service" / "examples" / "wave.bvh").read_text()
BODY: dict[str, Any] = {"before": {"bvh": WALK}, "after": {"bvh": WAVE}, "frames": 20}
TOKEN = "s3cret-token"


def _clip(text: str) -> dict[str, Any]:
    return motion_to_clip(parse_bvh(text))


WALK_CLIP = _clip(WALK)
WAVE_CLIP = _clip(WAVE)
_MOTION_AT = WALK.index("MOTION")
_FIRST_ROW = WALK.index("\n", WALK.index("Frame Time:")) + 1


def multipart(fields: list[tuple[str, str]], end: bytes = b"--XyZ--\r\n") -> dict[str, Any]:
    """Request kwargs for a multipart body built by hand (boundary XyZ), ending with ``end``."""
    parts = b"".join(
        b"--XyZ\r\nContent-Disposition: form-data; name=\"%s\"\r\n\r\n%s\r\n" % (k.encode(), v.encode())
        for k, v in fields
    )
    return {"content": parts + end, "headers": {"content-type": "multipart/form-data; boundary=XyZ"}}


FORM = [("before", WALK), ("after", WAVE)]
BOM = b"\xef\xbb\xbf"


def bvh(fn: Callable[[str], str]) -> dict[str, Any]:
    """The body with ``before`` replaced by a mutated walk.bvh."""
    return {**BODY, "before": {"bvh": fn(WALK)}}


def clip(fn: Callable[[dict[str, Any]], None], which: str = "before") -> dict[str, Any]:
    """The body in the JSON clip form with one clip broken in place by ``fn``."""
    c = copy.deepcopy(WALK_CLIP if which == "before" else WAVE_CLIP)
    fn(c)
    body = {**BODY, "before": copy.deepcopy(WALK_CLIP), "after": copy.deepcopy(WAVE_CLIP)}
    body[which] = c
    return body


def _row_edit(text: str, edit: Callable[[list[str]], list[str]]) -> str:
    end = text.index("\n", _FIRST_ROW)
    vals = text[_FIRST_ROW:end].split()
    return text[:_FIRST_ROW] + " ".join(edit(vals)) + text[end:]


def _set(c: dict[str, Any], path: tuple[Any, ...], value: Any) -> None:
    for p in path[:-1]:
        c = c[p]
    c[path[-1]] = value


def _nested(depth: int) -> bytes:
    return b'{"before": ' + b"[" * depth + b"]" * depth + b"}"


AUTH = {"Authorization": f"Bearer {TOKEN}"}

# (id, client, method, path, request kwargs, status, code). client: "default", "token" (with
# DMIN_API_TOKEN set), "small" (DMIN_MAX_BODY_BYTES=4096).
# fmt: off
CASES: list[tuple[str, str, str, str, dict[str, Any], int, str]] = [
    # ---- malformed BVH, every kind motion.bvh names
    ("bvh-empty", "default", "POST", "/interpolate", {"json": bvh(lambda t: "")}, 422, "invalid_bvh"),
    ("bvh-not-bvh", "default", "POST", "/interpolate", {"json": bvh(lambda t: "hello")}, 422, "invalid_bvh"),
    ("bvh-extra-close-brace", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t[:_MOTION_AT] + "}\n" + t[_MOTION_AT:])}, 422, "invalid_bvh"),
    ("bvh-missing-close-brace", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t[: t.rindex("}", 0, _MOTION_AT)] + t[t.rindex("}", 0, _MOTION_AT) + 1:])},
     422, "invalid_bvh"),
    ("bvh-unknown-channel", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t.replace("Zrotation", "Wrotation", 1))}, 422, "invalid_bvh"),
    ("bvh-channel-twice", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t.replace("Zrotation Xrotation", "Xrotation Xrotation", 1))}, 422, "invalid_bvh"),
    ("bvh-channel-count-mismatch", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t.replace("CHANNELS 6", "CHANNELS 5", 1))}, 422, "invalid_bvh"),
    ("bvh-seven-channels", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t.replace("CHANNELS 6 Xposition", "CHANNELS 7 Xposition Zposition", 1))},
     422, "invalid_bvh"),
    ("bvh-offset-two-numbers", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t.replace("OFFSET 15.7357 0.0 0.0", "OFFSET 15.7357 0.0", 1))}, 422, "invalid_bvh"),
    ("bvh-too-few-values", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: _row_edit(t, lambda v: v[:-1]))}, 422, "invalid_bvh"),
    ("bvh-too-many-values", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: _row_edit(t, lambda v: [*v, "1.0"]))}, 422, "invalid_bvh"),
    ("bvh-non-numeric", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: _row_edit(t, lambda v: ["abc", *v[1:]]))}, 422, "invalid_bvh"),
    ("bvh-nan", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: _row_edit(t, lambda v: ["nan", *v[1:]]))}, 422, "invalid_bvh"),
    ("bvh-inf", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: _row_edit(t, lambda v: ["-inf", *v[1:]]))}, 422, "invalid_bvh"),
    ("bvh-overflow", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: _row_edit(t, lambda v: ["1e999", *v[1:]]))}, 422, "invalid_bvh"),
    ("bvh-zero-frames", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t.replace("Frames:\t41", "Frames:\t0"))}, 422, "invalid_bvh"),
    ("bvh-frames-count-high", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t.replace("Frames:\t41", "Frames:\t42"))}, 422, "invalid_bvh"),
    ("bvh-frames-count-low", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t.replace("Frames:\t41", "Frames:\t40"))}, 422, "invalid_bvh"),
    ("bvh-frames-over-limit", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t.replace("Frames:\t41", "Frames:\t20001"))}, 422, "invalid_bvh"),
    # header numbers in digits int()/float() read but BVH does not: superscripts were a 500,
    # Arabic-Indic and fullwidth digits were read as numbers
    ("bvh-frames-superscript", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t.replace("Frames:\t41", "Frames:\t\u2074\u00b9"))}, 422, "invalid_bvh"),
    ("bvh-frames-arabic-indic", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t.replace("Frames:\t41", "Frames:\t\u0664\u0661"))}, 422, "invalid_bvh"),
    ("bvh-frames-5000-digits", "default", "POST", "/interpolate",  # past int()'s digit limit: was a 500
     {"json": bvh(lambda t: t.replace("Frames:\t41", "Frames:\t" + "9" * 5000))}, 422, "invalid_bvh"),
    ("bvh-channels-superscript", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t.replace("CHANNELS 6", "CHANNELS \u2076", 1))}, 422, "invalid_bvh"),
    ("bvh-channels-fullwidth", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t.replace("CHANNELS 6", "CHANNELS \uff16", 1))}, 422, "invalid_bvh"),
    ("bvh-offset-fullwidth", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t.replace("OFFSET 15.7357", "OFFSET \uff115.7357", 1))}, 422, "invalid_bvh"),
    ("bvh-frame-time-arabic-indic", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t.replace("Frame Time:\t0.0333333", "Frame Time:\t\u0660.0333333"))}, 422, "invalid_bvh"),
    ("bvh-frame-time-underscore", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t.replace("Frame Time:\t0.0333333", "Frame Time:\t0.033_3333"))}, 422, "invalid_bvh"),
    ("bvh-zero-frame-time", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t.replace("Frame Time:\t0.0333333", "Frame Time:\t0"))}, 422, "invalid_bvh"),
    ("bvh-negative-frame-time", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t.replace("Frame Time:\t0.0333333", "Frame Time:\t-0.0333333"))},
     422, "invalid_bvh"),
    ("bvh-duplicate-joint", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t.replace("JOINT Spine\n", "JOINT Hips\n", 1))}, 422, "invalid_bvh"),
    ("bvh-keyword-as-name", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t.replace("JOINT Spine\n", "JOINT OFFSET\n", 1))}, 422, "invalid_bvh"),
    ("bvh-truncated-hierarchy", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t[: _MOTION_AT // 2])}, 422, "invalid_bvh"),
    ("bvh-truncated-motion", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t[: (_FIRST_ROW + len(t)) // 2])}, 422, "invalid_bvh"),
    ("bvh-no-motion-section", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t[:_MOTION_AT])}, 422, "invalid_bvh"),
    ("bvh-nul-bytes", "default", "POST", "/interpolate",
     {"json": bvh(lambda t: t.replace("JOINT Spine", "JOINT Sp\x00ine", 1))}, 422, "invalid_bvh"),
    ("bvh-binary-garbage-multipart", "default", "POST", "/interpolate",
     {"files": {"before": ("a.bvh", bytes(range(256)) * 8), "after": ("b.bvh", WAVE)}}, 422, "invalid_bvh"),
    ("bvh-garbage-text-multipart", "default", "POST", "/interpolate",
     {"files": {"before": ("a.bvh", "HIERARCHY\n{{{{}}}}\x7f"), "after": ("b.bvh", WAVE)}}, 422, "invalid_bvh"),
    # ---- skeletons and frame rates
    ("not-a-humanoid-dmin", "default", "POST", "/interpolate",
     {"json": {**BODY, "before": {"bvh": WALK.replace("UpperLeg_", "Tentacle_")},
               "after": {"bvh": WAVE.replace("UpperLeg_", "Tentacle_")}}}, 422, "not_humanoid"),
    ("before-after-different-skeletons", "default", "POST", "/interpolate",
     {"json": {**BODY, "method": "slerp", "after": {"bvh": WAVE.replace("JOINT Head\n", "JOINT Kopf\n")}}},
     422, "skeleton_mismatch"),
    ("after-fps-out-of-range", "default", "POST", "/interpolate",
     {"json": {**BODY, "method": "slerp", "after": {"bvh": WAVE.replace("Frame Time:\t0.0333333", "Frame Time:\t0.25")}}},
     422, "unsupported_frame_rate"),
    ("fps-out-of-range", "default", "POST", "/interpolate",
     {"json": clip(lambda c: None) | {"before": {**WALK_CLIP, "fps": 300.0}, "after": {**WAVE_CLIP, "fps": 300.0}}},
     422, "unsupported_frame_rate"),
    ("fps-too-low", "default", "POST", "/interpolate",
     {"json": clip(lambda c: None) | {"before": {**WALK_CLIP, "fps": 5.0}, "after": {**WAVE_CLIP, "fps": 5.0}}},
     422, "unsupported_frame_rate"),
    # ---- JSON clips
    ("clip-nan-literal", "default", "POST", "/interpolate",
     {"content": json.dumps(clip(lambda c: _set(c, ("root_positions", 0, 0), float("nan")))),
      "headers": {"content-type": "application/json"}}, 422, "invalid_clip"),
    ("clip-inf-literal", "default", "POST", "/interpolate",
     {"content": json.dumps(clip(lambda c: _set(c, ("rotations", 0, 0, 0), float("inf")))),
      "headers": {"content-type": "application/json"}}, 422, "invalid_clip"),
    ("clip-overflow-number", "default", "POST", "/interpolate",
     {"content": json.dumps(clip(lambda c: _set(c, ("root_positions", 0, 1), 1.5))).replace("1.5", "1e999", 1),
      "headers": {"content-type": "application/json"}}, 422, "invalid_clip"),
    ("clip-fps-400-digit-integer", "default", "POST", "/interpolate",  # was a 500 (OverflowError)
     {"content": json.dumps(clip(lambda c: c.update(fps=12345))).replace("12345", "9" * 400, 1),
      "headers": {"content-type": "application/json"}}, 422, "invalid_clip"),
    ("clip-channel-name-a-list", "default", "POST", "/interpolate",  # was a 500 (TypeError)
     {"json": clip(lambda c: _set(c, ("skeleton", "joints", 1, "channels"), [["Xrotation"]]))},
     422, "invalid_clip"),
    ("clip-number-as-string", "default", "POST", "/interpolate",
     {"json": clip(lambda c: _set(c, ("root_positions", 0, 0), "1.0"))}, 422, "invalid_clip"),
    ("clip-one-frame-is-padded", "default", "POST", "/interpolate",
     {"json": clip(lambda c: c.update(root_positions=c["root_positions"][:1], rotations=c["rotations"][:1],
                                      joint_positions={k: v[:1] for k, v in c.get("joint_positions", {}).items()}))},
     200, ""),  # docs/service.md "Short clips": the frame is repeated
    ("clip-no-frames", "default", "POST", "/interpolate",
     {"json": clip(lambda c: c.update(root_positions=[], rotations=[], joint_positions={}))}, 422, "invalid_clip"),
    ("clip-missing-fps", "default", "POST", "/interpolate", {"json": clip(lambda c: c.pop("fps"))}, 422, "invalid_clip"),
    ("clip-zero-fps", "default", "POST", "/interpolate", {"json": clip(lambda c: c.update(fps=0))}, 422, "invalid_clip"),
    ("clip-quaternion-three-numbers", "default", "POST", "/interpolate",
     {"json": clip(lambda c: _set(c, ("rotations", 0, 0), [1.0, 0.0, 0.0]))}, 422, "invalid_clip"),
    ("clip-quaternion-five-numbers", "default", "POST", "/interpolate",
     {"json": clip(lambda c: _set(c, ("rotations", 0, 0), [1.0, 0.0, 0.0, 0.0, 0.0]))}, 422, "invalid_clip"),
    ("clip-rotations-missing-joint", "default", "POST", "/interpolate",
     {"json": clip(lambda c: _set(c, ("rotations", 0), c["rotations"][0][:-1]))}, 422, "invalid_clip"),
    ("clip-rotations-flat", "default", "POST", "/interpolate",
     {"json": clip(lambda c: c.update(rotations=[1.0, 0.0, 0.0, 0.0]))}, 422, "invalid_clip"),
    ("clip-frames-disagree", "default", "POST", "/interpolate",
     {"json": clip(lambda c: c.update(root_positions=c["root_positions"][:-1]))}, 422, "invalid_clip"),
    ("clip-zero-quaternion", "default", "POST", "/interpolate",
     {"json": clip(lambda c: _set(c, ("rotations", -1, 3), [0.0, 0.0, 0.0, 0.0]))}, 422, "invalid_clip"),
    ("clip-non-unit-quaternion-is-normalised", "default", "POST", "/interpolate",
     {"json": clip(lambda c: c.update(rotations=[[[3 * x for x in q] for q in f] for f in c["rotations"]]))},
     200, ""),
    ("clip-unknown-parent", "default", "POST", "/interpolate",
     {"json": clip(lambda c: _set(c, ("skeleton", "joints", 2, "parent"), "Nobody"))}, 422, "invalid_clip"),
    ("clip-two-roots", "default", "POST", "/interpolate",
     {"json": clip(lambda c: _set(c, ("skeleton", "joints", 2, "parent"), None))}, 422, "invalid_clip"),
    ("clip-joint-not-object", "default", "POST", "/interpolate",
     {"json": clip(lambda c: _set(c, ("skeleton", "joints", 2), "Spine"))}, 422, "invalid_clip"),
    ("clip-is-a-list", "default", "POST", "/interpolate", {"json": {**BODY, "before": [1, 2]}}, 422, "validation_error"),
    # ---- gap length
    ("gap-zero", "default", "POST", "/interpolate", {"json": {**BODY, "frames": 0}}, 422, "validation_error"),
    ("gap-negative", "default", "POST", "/interpolate", {"json": {**BODY, "frames": -5}}, 422, "validation_error"),
    ("gap-above-max", "default", "POST", "/interpolate", {"json": {**BODY, "frames": 91}}, 422, "gap_too_long"),
    ("gap-huge", "default", "POST", "/interpolate", {"json": {**BODY, "frames": 10**30}}, 422, "gap_too_long"),
    ("gap-float", "default", "POST", "/interpolate", {"json": {**BODY, "frames": 2.5}}, 422, "validation_error"),
    ("gap-true", "default", "POST", "/interpolate", {"json": {**BODY, "frames": True}}, 422, "validation_error"),  # was 1
    ("gap-string", "default", "POST", "/interpolate", {"json": {**BODY, "frames": "30"}}, 422, "validation_error"),
    ("gap-float-integral", "default", "POST", "/interpolate", {"json": {**BODY, "frames": 30.0}}, 422, "validation_error"),
    ("gap-true-batch", "default", "POST", "/interpolate/batch", {"json": {"items": [{**BODY, "frames": True}]}},
     200, ""),  # the item's error is in its slot: test_strict_frames_in_a_batch
    ("gap-form-fullwidth", "default", "POST", "/interpolate", multipart([*FORM, ("frames", "\uff13\uff10")]),
     422, "validation_error"),
    ("gap-form-true", "default", "POST", "/interpolate", multipart([*FORM, ("frames", "true")]), 422, "validation_error"),
    ("gap-form-ok", "default", "POST", "/interpolate", multipart([*FORM, ("frames", " 0030 ")]), 200, ""),
    ("gap-slerp-above-max", "default", "POST", "/interpolate",
     {"json": {**BODY, "method": "slerp", "frames": 10_000}}, 422, "gap_too_long"),
    # ---- bodies
    ("body-over-limit", "small", "POST", "/interpolate", {"json": BODY}, 413, "body_too_large"),
    ("body-over-limit-chunked", "small", "POST", "/interpolate",
     {"content": iter([json.dumps(BODY).encode()]), "headers": {"content-type": "application/json"}},
     413, "body_too_large"),
    ("body-over-limit-batch", "small", "POST", "/interpolate/batch", {"json": {"items": [BODY]}},
     413, "body_too_large"),
    ("body-deeply-nested", "default", "POST", "/interpolate",
     {"content": _nested(10_000), "headers": {"content-type": "application/json"}}, 400, "json_too_deep"),
    ("body-deeply-nested-batch", "default", "POST", "/interpolate/batch",
     {"content": b'{"items": ' + b"[" * 5000 + b"]" * 5000 + b"}", "headers": {"content-type": "application/json"}},
     400, "json_too_deep"),
    ("body-nested-joint-map", "default", "POST", "/interpolate",
     {"json": {**BODY, "joint_map": {"a": {"b": "c"}}}}, 422, "validation_error"),
    ("body-empty", "default", "POST", "/interpolate",
     {"content": b"", "headers": {"content-type": "application/json"}}, 400, "empty_body"),
    ("body-malformed-json", "default", "POST", "/interpolate",
     {"content": b'{"before": ', "headers": {"content-type": "application/json"}}, 400, "malformed_json"),
    ("body-json-array", "default", "POST", "/interpolate", {"json": [BODY]}, 422, "validation_error"),
    ("body-not-utf8", "default", "POST", "/interpolate",
     {"content": b'{"before": "\xff\xfe"}', "headers": {"content-type": "application/json"}},
     400, "malformed_json"),
    ("body-json-bom", "default", "POST", "/interpolate",  # was 400: BVH accepts a BOM, so does JSON
     {"content": BOM + json.dumps(BODY).encode(), "headers": {"content-type": "application/json"}}, 200, ""),
    ("body-json-bom-batch", "default", "POST", "/interpolate/batch",
     {"content": BOM + json.dumps({"items": [BODY]}).encode(), "headers": {"content-type": "application/json"}},
     200, ""),
    ("body-json-bom-length", "default", "POST", "/predict-length",
     {"content": BOM + json.dumps({"before": BODY["before"], "after": BODY["after"]}).encode(),
      "headers": {"content-type": "application/json"}}, 200, ""),
    ("body-json-bom-only", "default", "POST", "/interpolate",
     {"content": BOM, "headers": {"content-type": "application/json"}}, 400, "empty_body"),
    # no Content-Type (or an empty one) was parsed as JSON: a cross-site page sends that without
    # a CORS preflight
    ("content-type-missing", "default", "POST", "/interpolate", {"content": json.dumps(BODY)}, 415,
     "unsupported_media_type"),
    ("content-type-empty", "default", "POST", "/interpolate",
     {"content": json.dumps(BODY), "headers": {"content-type": ""}}, 415, "unsupported_media_type"),
    ("content-type-missing-batch", "default", "POST", "/interpolate/batch",
     {"content": json.dumps({"items": [BODY]})}, 415, "unsupported_media_type"),
    ("content-type-missing-length", "default", "POST", "/predict-length",
     {"content": json.dumps({"before": BODY["before"], "after": BODY["after"]})}, 415, "unsupported_media_type"),
    ("content-type-json-suffix", "default", "POST", "/interpolate",
     {"content": json.dumps(BODY), "headers": {"content-type": "application/merge-patch+json"}},
     415, "unsupported_media_type"),
    ("content-type-form-urlencoded", "default", "POST", "/interpolate",
     {"content": json.dumps(BODY), "headers": {"content-type": "application/x-www-form-urlencoded"}},
     415, "unsupported_media_type"),
    ("content-type-huge", "default", "POST", "/interpolate",
     {"content": json.dumps(BODY), "headers": {"content-type": "text/" + "x" * 8000}}, 415, "unsupported_media_type"),
    ("content-type-json-with-charset", "default", "POST", "/interpolate",
     {"content": json.dumps(BODY), "headers": {"content-type": "Application/JSON; charset=utf-8"}}, 200, ""),
    # multipart: limits and truncation with documented codes (were http_400, or a dropped field)
    ("multipart-too-many-files", "default", "POST", "/interpolate",
     {"files": [("before", ("a.bvh", WALK)), ("after", ("b.bvh", WAVE))] + [("x", (f"{i}.bvh", "1")) for i in range(4)]},
     413, "too_many_parts"),
    ("multipart-too-many-fields", "default", "POST", "/interpolate",
     multipart([*FORM, *[(f"f{i}", "1") for i in range(40)]]), 413, "too_many_parts"),
    ("multipart-no-boundary", "default", "POST", "/interpolate",
     {"content": b"--XyZ\r\n", "headers": {"content-type": "multipart/form-data"}}, 400, "malformed_multipart"),
    ("multipart-garbage", "default", "POST", "/interpolate",
     {"content": b"--XyZ\r\n\x00\x01: \r\n", "headers": {"content-type": "multipart/form-data; boundary=XyZ"}},
     400, "malformed_multipart"),
    ("multipart-no-closing-boundary", "default", "POST", "/interpolate",  # was a 200 without the frames field
     multipart([*FORM, ("frames", "20")], end=b""), 400, "malformed_multipart"),
    ("multipart-cut-in-closing-boundary", "default", "POST", "/interpolate",
     multipart([*FORM, ("frames", "20")], end=b"--XyZ"), 400, "malformed_multipart"),
    ("multipart-cut-in-last-part", "default", "POST", "/interpolate",
     {**multipart([*FORM, ("frames", "20")], end=b""), "content": multipart([*FORM, ("frames", "20")])["content"][:-12]},
     400, "malformed_multipart"),
    ("multipart-epilogue-ok", "default", "POST", "/interpolate",
     multipart([*FORM, ("frames", "20")], end=b"--XyZ--\r\nepilogue text"), 200, ""),
    ("content-type-text", "default", "POST", "/interpolate",
     {"content": json.dumps(BODY), "headers": {"content-type": "text/plain"}}, 415, "unsupported_media_type"),
    ("content-type-xml", "default", "POST", "/interpolate",
     {"content": b"<a/>", "headers": {"content-type": "application/xml"}}, 415, "unsupported_media_type"),
    ("content-type-batch-form", "default", "POST", "/interpolate/batch",
     {"data": {"items": "x"}}, 415, "unsupported_media_type"),
    ("content-type-length-text", "default", "POST", "/predict-length",
     {"content": json.dumps(BODY), "headers": {"content-type": "text/csv"}}, 415, "unsupported_media_type"),
    # ---- unknown fields
    ("unknown-top-level-field", "default", "POST", "/interpolate", {"json": {**BODY, "typo": 1}},
     422, "validation_error"),
    ("unknown-field-in-bvh-clip", "default", "POST", "/interpolate",
     {"json": {**BODY, "before": {"bvh": WALK, "path": "/etc/passwd"}}}, 422, "invalid_clip"),
    ("unknown-field-in-json-clip", "default", "POST", "/interpolate",
     {"json": clip(lambda c: c.update(file="/etc/passwd"))}, 422, "invalid_clip"),
    ("unknown-field-length", "default", "POST", "/predict-length",
     {"json": {"before": BODY["before"], "after": BODY["after"], "frames": 3}}, 422, "validation_error"),
    ("unknown-form-field", "default", "POST", "/interpolate",
     {"files": {"before": ("a.bvh", WALK), "after": ("b.bvh", WAVE)}, "data": {"path": "/etc/passwd"}},
     422, "validation_error"),
    ("bad-method", "default", "POST", "/interpolate", {"json": {**BODY, "method": "magic"}}, 422, "validation_error"),
    ("bad-output", "default", "POST", "/interpolate", {"json": {**BODY, "output": "fbx"}}, 422, "validation_error"),
    ("joint-map-unknown-joint", "default", "POST", "/interpolate",
     {"json": {**BODY, "joint_map": {"Nobody": "Head"}}}, 422, "invalid_joint_map"),
    # ---- batches
    ("batch-empty", "default", "POST", "/interpolate/batch", {"json": {"items": []}}, 422, "validation_error"),
    ("batch-too-long", "default", "POST", "/interpolate/batch", {"json": {"items": [{}] * 65}},
     422, "too_many_items"),
    ("batch-items-not-list", "default", "POST", "/interpolate/batch", {"json": {"items": {"a": 1}}},
     422, "validation_error"),
    ("batch-extra-key", "default", "POST", "/interpolate/batch", {"json": {"items": [BODY], "x": 1}},
     422, "validation_error"),
    # ---- other routes
    ("benchmark-too-many-runs", "default", "GET", "/benchmark", {"params": {"runs": 10_000}}, 422, "too_many_runs"),
    ("benchmark-bad-frames", "default", "GET", "/benchmark", {"params": {"frames": "1,x"}}, 422, "validation_error"),
    ("example-path-traversal", "default", "GET", "/examples/..%2F..%2Fsettings.py", {}, 404, "not_found"),
    ("example-unknown", "default", "GET", "/examples/app.py", {}, 404, "not_found"),
    ("length-bad-bvh", "default", "POST", "/predict-length",
     {"json": {"before": {"bvh": "HIERARCHY"}, "after": BODY["after"]}}, 422, "invalid_bvh"),
    # ---- auth
    ("token-missing", "token", "POST", "/interpolate", {"json": BODY}, 401, "unauthorized"),
    ("token-wrong", "token", "POST", "/interpolate", {"json": BODY, "headers": {"Authorization": "Bearer nope"}},
     401, "unauthorized"),
    ("token-prefix", "token", "POST", "/interpolate",
     {"json": BODY, "headers": {"Authorization": f"Bearer {TOKEN[:-1]}"}}, 401, "unauthorized"),
    ("token-wrong-scheme", "token", "POST", "/interpolate",
     {"json": BODY, "headers": {"Authorization": f"Basic {TOKEN}"}}, 401, "unauthorized"),
    ("token-missing-batch", "token", "POST", "/interpolate/batch", {"json": {"items": [BODY]}}, 401, "unauthorized"),
    ("token-missing-model", "token", "GET", "/model", {}, 401, "unauthorized"),
    # trailing slashes: no redirect (it ran before auth and copied Host into Location)
    ("trailing-slash-model", "token", "GET", "/model/", {"headers": {"Host": "evil.example"}}, 404, "not_found"),
    ("trailing-slash-interpolate", "token", "POST", "/interpolate/", {"json": BODY}, 404, "not_found"),
    ("trailing-slash-health", "default", "GET", "/health/", {}, 404, "not_found"),
    ("token-ok-but-bad-body", "token", "POST", "/interpolate",
     {"json": {**BODY, "frames": 0}, "headers": AUTH}, 422, "validation_error"),
]
# fmt: on


def _make(onnx_pair: tuple[Path, Path], **kw: Any) -> TestClient:
    settings = Settings(generator_path=onnx_pair[0], ain_path=onnx_pair[1], **kw)
    return TestClient(create_app(settings), raise_server_exceptions=False)


@pytest.fixture(scope="module")
def clients(onnx_pair: tuple[Path, Path]) -> Iterator[dict[str, TestClient]]:
    kinds = {
        "default": {},
        "token": {"api_token": TOKEN},
        "small": {"max_body_bytes": 4096, "warmup": False},
    }
    opened: dict[str, TestClient] = {}
    try:
        for name, kw in kinds.items():
            c = _make(onnx_pair, **kw)
            c.__enter__()
            opened[name] = c
        for c in opened.values():  # every client: a token case reaching a model route would race it too
            wait_ready(c)
        yield opened
    finally:
        for c in opened.values():
            c.__exit__(None, None, None)


def test_corpus_is_big_enough() -> None:
    assert len(CASES) >= 40
    assert len({c[0] for c in CASES}) == len(CASES)


@pytest.mark.parametrize(
    "client_kind, method, path, kwargs, status, code", [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_bad_request(
    clients: dict[str, TestClient],
    client_kind: str,
    method: str,
    path: str,
    kwargs: dict[str, Any],
    status: int,
    code: str,
) -> None:
    c = clients[client_kind]
    r = c.request(method, path, **kwargs)
    assert r.status_code == status, r.text[:500]
    if status == 200:
        return
    body = r.json()
    assert set(body) == {"error"}, body
    err = body["error"]
    assert set(err) == {"code", "message", "details", "request_id"}, err
    assert err["code"] == code, err
    assert err["message"] and err["request_id"] == r.headers["x-request-id"]
    # Nothing of the request's bulk is echoed back.
    assert len(r.content) < 4096


@pytest.mark.parametrize(
    "path", [str(ROOT / "service" / "examples" / "walk.bvh"), "/etc/passwd", "service/examples/wave.bvh"]
)
def test_bvh_text_is_never_a_path(clients: dict[str, TestClient], path: str) -> None:
    """motion.bvh.read_bvh takes a one-line str for a file name; the service must not (it used
    to: a request could read any BVH on the server, and the first line of any other file)."""
    c = clients["default"]
    secret = Path(path if path.startswith("/") else ROOT / path)
    first = secret.read_text().splitlines()[0] if secret.is_file() else "HIERARCHY"
    for kw in (
        {"json": {**BODY, "before": {"bvh": path}}},
        {"json": {"before": {"bvh": path}, "after": BODY["after"]}},
        {"files": {"before": ("a.bvh", path), "after": ("b.bvh", WAVE)}},
    ):
        url = "/predict-length" if "frames" not in kw.get("json", {"frames": 1}) else "/interpolate"
        r = c.post(url, **kw)
        assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_bvh", r.text[:300]
        assert "HIERARCHY" in r.json()["error"]["message"]  # "expected 'HIERARCHY' at the start"
        if first != "HIERARCHY":
            assert first not in r.text


@pytest.mark.parametrize(
    "old, new",
    [
        ("Frame Time:\t0.0333333", "Frame Time:\t0.033_3333"),  # float() reads it
        ("Frame Time:\t0.0333333", "Frame Time:\t\uff10.0333333"),
        ("Frames:\t41", "Frames:\t\u0664\u0661"),  # int() reads it as 41
        ("Frames:\t41", "Frames:\t" + "9" * 5000),  # int() refuses it with a ValueError
    ],
)
def test_header_numbers_once_the_header_is_cached(clients: dict[str, TestClient], old: str, new: str) -> None:
    """The service reads the numbers after MOTION itself for a header it has seen: they follow
    the same grammar, refused with invalid_bvh naming the line."""
    c = clients["default"]
    assert c.post("/interpolate", json=BODY).status_code == 200  # the header is cached now
    line = WALK[: WALK.index(old)].count("\n") + 1
    r = c.post("/interpolate", json=bvh(lambda t: t.replace(old, new)))
    assert r.status_code == 422, r.text[:300]
    err = r.json()["error"]
    assert err["code"] == "invalid_bvh" and err["details"]["line"] == line, err
    assert f"line {line}" in err["message"] and len(r.content) < 1024


def test_strict_frames_in_a_batch(clients: dict[str, TestClient]) -> None:
    r = clients["default"].post("/interpolate/batch", json={"items": [{**BODY, "frames": v} for v in (True, "30", 20)]})
    assert r.status_code == 200, r.text[:300]
    res = r.json()["results"]
    assert [x.get("error", {}).get("code") for x in res] == ["validation_error", "validation_error", None], res
    assert res[0]["error"]["details"][0]["loc"] == ["body", "items", "0", "frames"]


def _renamed(clip: dict[str, Any], tag: str) -> dict[str, Any]:
    """A JSON clip whose joints but the root get ``tag`` appended to their names."""
    clip = copy.deepcopy(clip)
    ren = {j["name"]: j["name"] + tag if j["parent"] is not None else j["name"] for j in clip["skeleton"]["joints"]}
    for j in clip["skeleton"]["joints"]:
        j["name"] = ren[j["name"]]
        j["parent"] = ren.get(j["parent"]) if j["parent"] is not None else None
    for key in ("joint_positions", "end_sites"):
        clip[key] = {ren[k]: v for k, v in clip.get(key, {}).items()}
    return clip


_MB = "x" * 1_000_000
# fmt: off
BULKY: dict[str, dict[str, Any]] = {
    # ten 1 MB joint_map keys: a 20 MB error body before
    "joint-map-1mb-keys": {**BODY, "joint_map": {f"k{i}{_MB}": "Head" for i in range(10)}},
    # thirty 100 kB keys with values of the wrong type: thirty validation details
    "joint-map-bad-values": {**BODY, "joint_map": {f"k{i}{_MB[:100_000]}": 1 for i in range(30)}},
    # a 1 MB joint name in before only
    "name-1mb": {**BODY, "before": {"bvh": WALK.replace("JOINT Head\n", f"JOINT {_MB}\n")}},
    # every joint name 100 kB long and different in before and after: skeleton_mismatch of 21 names
    "names-100kb": {**BODY, "method": "slerp", "before": _renamed(WALK_CLIP, "a" * 100_000),
                    "after": _renamed(WAVE_CLIP, "b" * 100_000)},
}
# fmt: on


@pytest.mark.parametrize("route", ["/interpolate", "/interpolate/batch"])
@pytest.mark.parametrize("case", sorted(BULKY))
def test_error_bodies_are_bounded(clients: dict[str, TestClient], case: str, route: str) -> None:
    """Errors that name client input quote at most 64 characters of a name or key and at most
    20 items of a list (then how many more), whichever code raised them (service/errors.py)."""
    from dmin.service.errors import MAX_ITEMS, MAX_NAME

    body = BULKY[case] if route == "/interpolate" else {"items": [BULKY[case]]}
    r = clients["default"].post(route, json=body)
    assert len(r.content) < 8192, (r.status_code, r.text[:300])
    err = r.json()["error"] if route == "/interpolate" else r.json()["results"][0]["error"]
    assert r.status_code == (422 if route == "/interpolate" else 200), r.text[:300]

    def walk(obj: Any) -> None:
        if isinstance(obj, dict):
            for k, v in obj.items():
                assert len(k) <= MAX_NAME + 1, k[:100]
                walk(v)
        elif isinstance(obj, list):
            assert len(obj) <= MAX_ITEMS + 1
            if len(obj) == MAX_ITEMS + 1:
                assert "more" in obj[-1], obj[-1]
            for v in obj:
                assert not isinstance(v, str) or len(v) <= MAX_NAME + 1 or "more" in v, v[:100]
                walk(v)

    walk(err["details"])
    assert all(len(w) <= MAX_NAME + 1 for w in err["message"].split()), err["message"][:300]


@pytest.mark.parametrize("path", ["/model/", "/metrics/", "/docs/", "/openapi.json/", "/interpolate/batch/"])
def test_no_trailing_slash_redirect(clients: dict[str, TestClient], path: str) -> None:
    """A 404 in the error shape, with no Location: a redirect answered before the token check
    and pointed wherever the Host header said (``Host: evil.com`` -> http://evil.com/model)."""
    for method in ("GET", "POST"):
        r = clients["token"].request(method, path, headers={"Host": "evil.example"}, follow_redirects=False)
        assert r.status_code == 404 and "location" not in r.headers, (method, r.status_code, r.headers)
        assert r.json()["error"]["code"] == "not_found" and "evil" not in r.text
