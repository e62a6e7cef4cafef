"""Fast JSON responses: the transition arrays go to JSON straight from numpy.

orjson (a dependency) serialises numpy arrays natively, ~10x faster than ``tolist()`` plus
pydantic; without it the standard library is used. The routes still declare their pydantic
``response_model`` (OpenAPI stays exact) and return these bytes directly.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import orjson
from fastapi.responses import Response


def _default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def dumps(obj: Any) -> bytes:
    return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY, default=_default)


class JSONBytes(Response):
    media_type = "application/json"

    def render(self, content: Any) -> bytes:
        return content if isinstance(content, bytes) else dumps(content)


def interpolate_payload(resp: Any) -> dict[str, Any]:
    """An InterpolateResponse built by the pipeline (arrays inside) -> plain JSON-ready dict."""
    t = resp.transition
    return {
        "frames": resp.frames,
        "frames_source": resp.frames_source,
        "method": resp.method,
        "fps": resp.fps,
        "joints": resp.joints,
        "trajectory_joint": resp.trajectory_joint,
        "ik_applied": resp.ik_applied,
        "transition": {
            "root_positions": np.ascontiguousarray(t.root_positions),
            "rotations": np.ascontiguousarray(t.rotations),
            "joint_positions": {k: np.ascontiguousarray(v) for k, v in t.joint_positions.items()},
            "trajectory": np.ascontiguousarray(t.trajectory),
        },
        "bvh": resp.bvh,
        "timing_ms": resp.timing_ms.model_dump(),
    }
