"""service.jsonio: the sliced encoder writes the same bytes as the one-call one; arrays of a
``json_decimals`` dataclass spelled by the compiled kernel are the same numbers as orjson's."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import orjson
import pytest
from dmin.service import jsonio
from dmin.service.pipeline import Pipeline
from dmin.service.schemas import InterpolateRequest


@dataclass
class _Inner:
    rotations: np.ndarray
    named: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class _Outer:
    n: int
    text: str | None
    inner: _Inner
    timing: dict[str, float]


def _sample(rng: np.random.Generator) -> _Outer:
    text = "".join(rng.choice(list('ab "\\\n\t\u00e9\u2028x0.5-'), 5000))
    inner = _Inner(
        rng.normal(size=(90, 37, 4)),
        {"a": rng.normal(size=(90, 3)).astype(np.float32), "b": np.zeros((0, 3)), "c": rng.normal(size=7)},
    )
    return _Outer(3, text, inner, {"parse": 1.25, "total": 2.5})


@pytest.mark.parametrize("slice_", [1, 7, 64, 1 << 18])
def test_sliced_equals_one_call(monkeypatch: pytest.MonkeyPatch, slice_: int) -> None:
    monkeypatch.setattr(jsonio, "_SLICE", slice_)
    rng = np.random.default_rng(0)
    for _ in range(3):
        obj = _sample(rng)
        assert jsonio.dumps_sliced(obj) == jsonio.dumps(obj)
    empty = _Outer(0, None, _Inner(np.zeros((0, 5, 4))), {})
    assert jsonio.dumps_sliced(empty) == jsonio.dumps(empty)


def test_sliced_really_slices(monkeypatch: pytest.MonkeyPatch) -> None:
    """Large strings and arrays go to orjson in several calls (the point of slicing)."""
    calls: list[int] = []
    real = jsonio.orjson.dumps

    def spy(obj, *a, **kw):  # type: ignore[no-untyped-def]
        calls.append(1)
        return real(obj, *a, **kw)

    monkeypatch.setattr(jsonio, "_SLICE", 64)
    monkeypatch.setattr(jsonio.orjson, "dumps", spy)
    obj = _sample(np.random.default_rng(1))
    jsonio.dumps_sliced(obj)
    assert len(calls) > 50


@dataclass
class _Rounded:
    json_decimals: ClassVar[int] = 6
    rotations: np.ndarray
    named: dict[str, np.ndarray]
    n: int


def _rounded(rng: np.random.Generator, scale: float, shape: tuple[int, ...]) -> _Rounded:
    a = np.round(rng.normal(size=shape) * scale, 6)
    a.reshape(-1)[:4] = [-0.0, 0.0, 1.0, -2.5][: a.size]
    return _Rounded(a, {"p": np.round(rng.normal(size=(9, 3)) * 100, 6), "e": np.zeros((0, 3))}, 4)


@pytest.mark.parametrize("scale", [1e-5, 1.0, 180.0, 1e5, 3e9])
@pytest.mark.parametrize("shape", [(1,), (7,), (5, 3), (60, 65, 4), (2, 3, 4, 5)])
def test_spelled_arrays_are_orjson_numbers(compiled: bool, scale: float, shape: tuple[int, ...]) -> None:
    """dumps_sliced of rounded arrays (the kernel where compiled) parses to exactly the numbers
    and nesting of orjson's text; the text itself is orjson's where no number needs an exponent."""
    obj = _rounded(np.random.default_rng(len(shape) + int(scale) % 97), scale, shape)
    ours, ref = jsonio.dumps_sliced(obj), jsonio.dumps(obj)
    a, b = orjson.loads(ours), orjson.loads(ref)
    assert a == b
    assert [np.signbit(x) for x in np.ravel(a["rotations"])] == [np.signbit(x) for x in np.ravel(b["rotations"])]
    if 1.0 <= scale < 1e9 or not compiled:
        assert ours == ref
    if compiled:  # beyond 2**52 / 10**6 the kernel leaves the array to orjson
        spelled = isinstance(jsonio.fixed(obj.rotations, 6), orjson.Fragment)
        assert spelled == bool(np.abs(obj.rotations).max() * 1e6 < 2.0**52)


def test_spelled_arrays_fall_back(kernels: None) -> None:
    """Non-finite and huge numbers, other dtypes and empty arrays stay orjson's (and the
    default's) arrays."""
    from dmin.motion import jit

    jit.ENABLED = True
    for a in (np.array([1.0, np.nan]), np.array([np.inf]), np.array([5e9]), np.zeros((0, 4)), np.ones(3, np.float32)):
        assert jsonio.fixed(a, 6) is a
    assert jsonio.fixed(np.array([1.0]), 12) is not None
    assert isinstance(jsonio.fixed(np.array([4.5e9]), 6), orjson.Fragment)


def test_sliced_answer_of_the_pipeline(pipeline: Pipeline, monkeypatch: pytest.MonkeyPatch, compiled: bool) -> None:
    """A real answer (arrays, joint positions, BVH text) in slices of a few bytes: the same bytes
    with orjson's numbers, the same JSON with the kernel's."""
    from pathlib import Path

    ex = Path(__file__).resolve().parent.parent / "service" / "examples"
    req = InterpolateRequest.model_validate(
        {"before": {"bvh": (ex / "walk.bvh").read_text()}, "after": {"bvh": (ex / "wave.bvh").read_text()},
         "frames": 20, "output": "bvh", "include_context": True}
    )  # fmt: skip
    answer = pipeline.interpolate_batch([req])[0]
    monkeypatch.setattr(jsonio, "_SLICE", 16)
    if compiled:
        assert orjson.loads(jsonio.dumps_sliced(answer)) == orjson.loads(jsonio.dumps(answer))
    else:
        assert jsonio.dumps_sliced(answer) == jsonio.dumps(answer)
