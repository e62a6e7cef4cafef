"""JSON bytes for the responses: numpy arrays and dataclasses go to JSON straight from orjson.

orjson serialises C-contiguous numpy arrays and dataclasses natively, an order of magnitude faster
than ``tolist()`` plus pydantic. A :class:`service.respond.Answer` is written as it is, so its
fields are listed once, in the dataclass; the routes still declare the pydantic
``response_model`` (the OpenAPI schema) and return these bytes directly.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import orjson
from fastapi.responses import Response


def _default(o: Any) -> Any:
    # What orjson leaves to us: arrays that are not C-contiguous or of a dtype it does not know.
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
