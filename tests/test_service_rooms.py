"""The pipeline's rooms on their own: the answer as plain data against the response models, the
runner's per-item failures and timings, the one group-by."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import pytest
from dmin.service.errors import APIError
from dmin.service.jsonio import dumps
from dmin.service.pipeline import Pipeline
from dmin.service.respond import Answer, Transition, timing
from dmin.service.runner import InternalError, Job, each, stage
from dmin.service.schemas import BVHClip, InterpolateRequest, InterpolateResponse, Timing
from dmin.service.schemas import Transition as TransitionModel
from dmin.service.transition import group_by

EXAMPLES = Path(__file__).resolve().parents[1] / "service" / "examples"
WALK, WAVE = (EXAMPLES / "walk.bvh").read_text(), (EXAMPLES / "wave.bvh").read_text()


def test_answer_has_the_response_models_fields_in_order() -> None:
    # jsonio writes the dataclasses as they are: their fields are the JSON's keys, in order.
    assert [f.name for f in dataclasses.fields(Answer)] == list(InterpolateResponse.model_fields)
    assert [f.name for f in dataclasses.fields(Transition)] == list(TransitionModel.model_fields)


def test_timing_orders_as_the_model() -> None:
    stages = {"parse": 1.0, "prepare": 2.0, "generator": 3.0, "decode": 4.0, "output": 5.0}
    assert list(timing(stages, 9.0).items()) == list(Timing(**stages, total=9.0).model_dump().items())


@pytest.mark.parametrize("output", ["json", "bvh"])
def test_answer_json_is_the_response_model(output: str) -> None:
    req = InterpolateRequest(before=BVHClip(bvh=WALK), after=BVHClip(bvh=WAVE), frames=7, method="slerp", output=output)
    ans = Pipeline(None).interpolate(req)
    raw = dumps(ans)
    model = InterpolateResponse.model_validate_json(raw)  # the route's schema holds
    # The plain reference: the arrays as lists through the pydantic model.
    ref = InterpolateResponse(
        **{
            **{f.name: getattr(ans, f.name) for f in dataclasses.fields(Answer) if f.name != "transition"},
            "transition": {k: np.asarray(v).tolist() for k, v in dataclasses.asdict(ans.transition).items() if k != "joint_positions"}
            | {"joint_positions": {k: v.tolist() for k, v in ans.transition.joint_positions.items()}},
        }
    )
    assert model == ref
    assert json.loads(raw) == json.loads(ref.model_dump_json())
    assert (ans.bvh is not None) == (output == "bvh")


def test_stage_fails_items_one_by_one_and_times_each() -> None:
    @dataclasses.dataclass(eq=False)
    class Rec:
        job: Job
        v: int

    jobs = [Job(k, time.perf_counter()) for k in range(4)]

    def half(r: Rec) -> Rec:
        if r.v == 1:
            raise APIError(422, "bad", "one", {})
        if r.v == 2:
            raise ValueError("fault")
        return Rec(r.job, 10 * r.v)

    out = stage("x", [Rec(j, k) for k, j in enumerate(jobs)], each(half))
    assert [r.v for r in out] == [0, 30]
    assert isinstance(jobs[1].error, APIError) and isinstance(jobs[2].error, InternalError)
    assert all("x" in j.timing for j in jobs)
    # Failed items take no part in later stages; a stage that raises fails all its live items.
    assert stage("y", [Rec(j, 0) for j in jobs], lambda todo: 1 / 0) == []  # type: ignore[arg-type, return-value]
    assert "y" not in jobs[1].timing and isinstance(jobs[0].error, InternalError)


def test_group_by_keeps_order() -> None:
    assert group_by([3, 1, 4, 1, 5, 9, 2, 6], lambda v: v % 2) == {1: [3, 1, 1, 5, 9], 0: [4, 2, 6]}
