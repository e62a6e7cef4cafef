"""service.jsonio: the sliced encoder writes the same bytes as the one-call one."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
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


def test_sliced_answer_of_the_pipeline(pipeline: Pipeline, monkeypatch: pytest.MonkeyPatch) -> None:
    """A real answer (arrays, joint positions, BVH text) in slices of a few bytes: the same bytes."""
    from pathlib import Path

    ex = Path(__file__).resolve().parent.parent / "service" / "examples"
    req = InterpolateRequest.model_validate(
        {"before": {"bvh": (ex / "walk.bvh").read_text()}, "after": {"bvh": (ex / "wave.bvh").read_text()},
         "frames": 20, "output": "bvh", "include_context": True}
    )  # fmt: skip
    answer = pipeline.interpolate_batch([req])[0]
    monkeypatch.setattr(jsonio, "_SLICE", 16)
    assert jsonio.dumps_sliced(answer) == jsonio.dumps(answer)
