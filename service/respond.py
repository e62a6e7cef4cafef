"""The answer as plain data: the transition's response arrays, the BVH text and the timings.

:class:`Answer` and :class:`Transition` hold numpy arrays and have the fields of
:class:`service.schemas.InterpolateResponse` and :class:`service.schemas.Transition`, in their
order (tested): ``service.jsonio.dumps`` writes an Answer as that model's JSON without
converting the arrays to lists, and the pydantic models stay the routes' OpenAPI schema.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from dmin.motion.bvh import write_bvh
from dmin.service.bvhcodec import BVHCodec
from dmin.service.intake import Intake
from dmin.service.prepare import Sized
from dmin.service.runner import Job
from dmin.service.schemas import Timing
from dmin.service.selfcheck import Verdict
from dmin.service.transition import DECIMALS, group_by, moving_joints, response_arrays

Array = np.ndarray

# The timings' own fields first, in the model's order, then the other stages as they ran: the
# order pydantic gives Timing(**stages).
_TIMING_FIELDS = tuple(Timing.model_fields)


@dataclass(slots=True)
class Transition:
    """``root_positions`` (n, 3), ``rotations`` (n, J, 4), ``joint_positions`` {joint: (n, 3)},
    ``trajectory`` (n, 3): C-contiguous, rounded to ``json_decimals``, as the JSON carries
    them."""

    json_decimals: ClassVar[int] = DECIMALS
    root_positions: Array
    rotations: Array
    joint_positions: dict[str, Array]
    trajectory: Array


@dataclass(slots=True)
class Answer:
    frames: int
    frames_source: str
    method: str
    fps: float
    joints: list[str]
    trajectory_joint: str
    ik_applied: bool
    self_check: Verdict | None
    transition: Transition
    bvh: str | None
    timing_ms: dict[str, float] = field(default_factory=dict)


def timing(stages: dict[str, float], total: float) -> dict[str, float]:
    """``timing_ms``: the stages (ms) and the total."""
    out = dict.fromkeys(_TIMING_FIELDS, 0.0)
    out.update(stages)
    out["total"] = total
    return out


@dataclass(eq=False)
class Made:
    """A transition in the clip's skeleton: lrot (n, J, 4), lpos (n, J, 3)."""

    sized: Sized
    lrot: Array
    lpos: Array
    ik_applied: bool = False
    check: Verdict | None = None  # the self-check's verdict, where it ran

    @property
    def job(self) -> Job:
        return self.sized.job


class Respond:
    """Answers for finished transitions: one Euler conversion and one formatting pass per
    skeleton, one rounding pass per group of equal shape (frames are independent: the same as
    item by item)."""

    def __init__(self, codec: BVHCodec, intake: Intake) -> None:
        self.codec = codec
        self.intake = intake

    def answers(self, items: list[Made], root_of: Callable[[Sized], int]) -> list[Answer | Exception]:
        """One answer per item; ``root_of``: an item's trajectory joint."""
        lines = self._frame_lines([m for m in items if m.sized.parsed.req.output == "bvh"])
        roots = {id(m): root_of(m.sized) for m in items}
        rounded: dict[int, tuple[Array, Array, Array]] = {}

        def key(m: Made) -> tuple:
            return m.lrot.shape, id(m.sized.parsed.before.motion.parents), roots[id(m)]

        for (_, _, root), group in group_by(items, key).items():
            parents = group[0].sized.parsed.before.motion.parents
            rot, pos, traj = response_arrays(
                np.stack([m.lrot for m in group]), np.stack([m.lpos for m in group]), parents, root
            )
            for k, m in enumerate(group):
                rounded[id(m)] = (rot[k], pos[k], traj[k])
        out: list[Answer | Exception] = []
        for m in items:
            try:
                out.append(self._answer(m, *rounded[id(m)], roots[id(m)], lines.get(id(m))))
            except Exception as exc:  # reported per item
                out.append(exc)
        return out

    def _frame_lines(self, items: list[Made]) -> dict[int, list[str]]:
        """BVH frame lines of the transitions of BVH clips, by id of the item."""
        out: dict[int, list[str]] = {}
        with_bvh = [m for m in items if m.sized.parsed.before.bvh is not None]
        for group in group_by(with_bvh, lambda m: id(m.sized.parsed.before.bvh.skeleton)).values():  # type: ignore[union-attr]
            skel = group[0].sized.parsed.before.bvh.skeleton  # type: ignore[union-attr]
            lines = self.codec.frame_lines(skel, np.concatenate([m.lrot for m in group]), np.concatenate([m.lpos for m in group]))
            k = 0
            for m in group:
                out[id(m)] = lines[k : k + len(m.lrot)]
                k += len(m.lrot)
        return out

    def _answer(self, m: Made, rot: Array, pos: Array, traj: Array, root: int, lines: list[str] | None) -> Answer:
        s, p = m.sized, m.sized.parsed
        b = p.before.motion
        names = b.names
        return Answer(
            frames=s.clip_n,
            frames_source=s.source,
            method="slerp" if m.check is not None and m.check.method == "slerp" else p.req.method,
            fps=round(b.fps, 6),
            joints=list(names),
            trajectory_joint=names[root],
            ik_applied=m.ik_applied,
            self_check=m.check,
            transition=Transition(
                root_positions=np.ascontiguousarray(pos[:, 0]),
                rotations=rot,
                joint_positions={names[j]: np.ascontiguousarray(pos[:, j]) for j in moving_joints(m.lpos, b)},
                trajectory=traj,
            ),
            bvh=self._bvh(m, lines) if p.req.output == "bvh" else None,
        )

    def _bvh(self, m: Made, lines: list[str] | None) -> str:
        """The transition (or before + transition + after) in the before clip's skeleton."""
        p = m.sized.parsed
        b, a = p.before, p.after
        ctx = p.req.include_context
        if b.bvh is not None and lines is not None:
            skel = b.bvh.skeleton
            if ctx:
                # The clips' own frame lines, verbatim: the seams reproduce the input exactly.
                if a.bvh is not None and a.own_frame_time is None and a.bvh.skeleton.header == skel.header:
                    after = a.bvh.frame_lines()
                else:
                    full = self.intake.whole(a, p.req.after)
                    after = self.codec.frame_lines(skel, full.lrot, full.lpos)
                lines = [*b.bvh.frame_lines(), *lines, *after]
            return self.codec.write(skel, b.motion.frame_time, lines)
        if ctx:
            bm, am = self.intake.whole(b, p.req.before), self.intake.whole(a, p.req.after)
            lrot = np.concatenate([bm.lrot, m.lrot, am.lrot])
            lpos = np.concatenate([bm.lpos, m.lpos, am.lpos])
        else:
            lrot, lpos = m.lrot, m.lpos
        return write_bvh(b.motion.with_frames(lrot, lpos))
