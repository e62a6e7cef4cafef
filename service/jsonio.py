"""JSON bytes for the responses: numpy arrays and dataclasses go to JSON straight from orjson.

orjson serialises C-contiguous numpy arrays and dataclasses natively, an order of magnitude faster
than ``tolist()`` plus pydantic. A :class:`service.respond.Answer` is written as it is, so its
fields are listed once, in the dataclass; the routes still declare the pydantic
``response_model`` (the OpenAPI schema) and return these bytes directly.

A dataclass that declares ``json_decimals`` holds arrays already rounded to that many decimals
(the answers' transitions): with the compiled kernels on, :func:`dumps_sliced` spells them with
:func:`dmin.motion.fast_digits.spell_json`, which runs with the GIL released, where orjson's
float formatting holds it. The text can differ from orjson's (``0.000001`` where orjson writes
``1e-6``), the numbers cannot: a decimal of that many places parses back to the double nearest
it, which the rounding made the array's.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import orjson
from dmin.motion import fast_digits, jit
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


# Strings and arrays from this size are encoded in slices by dumps_sliced.
_SLICE = 1 << 18


def fixed(a: np.ndarray, decimals: int) -> Any:
    """A float array (any shape) rounded to ``decimals`` places, as orjson is to write it: the
    compiled speller's JSON text (an orjson.Fragment) where the kernels are on, else ``a``."""
    if not jit.ENABLED or a.size == 0 or a.dtype != np.float64 or not 0 <= decimals <= 9:
        return a
    groups = np.cumprod(np.array(a.shape[::-1], dtype=np.int64))
    out = np.empty(a.size * (decimals + 20 + 2 * len(groups)) + 2, dtype=np.uint8)
    n = fast_digits.spell_json(jit.arg(a.reshape(-1)), decimals, groups, out)
    if n < 0:  # a non-finite or huge number: orjson's (and the default's) way
        return a
    return orjson.Fragment(out[:n].tobytes())


def _sliced(v: Any) -> Any:
    """``v`` with each large str or ndarray in it replaced by an orjson.Fragment encoded slice by
    slice (dataclasses and dicts are walked; everything else is left to orjson)."""
    if isinstance(v, str) and len(v) > _SLICE:
        parts = (orjson.dumps(v[i : i + _SLICE])[1:-1] for i in range(0, len(v), _SLICE))
        return orjson.Fragment(b'"' + b"".join(parts) + b'"')
    if isinstance(v, np.ndarray) and v.ndim >= 2 and v.size > _SLICE // 8 and v.flags.c_contiguous:
        step = max(1, (_SLICE // 8) // max(1, v[0].size))
        parts = (dumps(v[i : i + step])[1:-1] for i in range(0, len(v), step))
        return orjson.Fragment(b"[" + b",".join(parts) + b"]")
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        decimals = getattr(v, "json_decimals", None)
        if decimals is not None:
            return {f.name: _rounded(getattr(v, f.name), decimals) for f in dataclasses.fields(v)}
        return {f.name: _sliced(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, dict):
        return {k: _sliced(x) for k, x in v.items()}
    return v


def _rounded(v: Any, decimals: int) -> Any:
    """A field of a ``json_decimals`` dataclass: its float arrays (also in a dict) spelled."""
    if isinstance(v, np.ndarray):
        return fixed(v, decimals)
    if isinstance(v, dict):
        return {k: _rounded(x, decimals) for k, x in v.items()}
    return _sliced(v)


def dumps_sliced(obj: Any) -> bytes:
    """:func:`dumps`, the same bytes, for large responses: one orjson call holds the GIL for as
    long as its input is large, and the event loop (``/health``) would wait behind it; slices
    let it in between."""
    return dumps(_sliced(obj))


class JSONBytes(Response):
    media_type = "application/json"

    def render(self, content: Any) -> bytes:
        return content if isinstance(content, bytes) else dumps(content)
