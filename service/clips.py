"""Request clips -> :class:`motion.clip.Motion`, and the checks that pair them with the model.

Everything here raises :class:`service.errors.APIError` (422) naming the problem, so that the
route, the batch route and the CLI report client mistakes the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from dmin.motion.bvh import BVHError, BVHLimits, parse_bvh
from dmin.motion.clip import POSITION_CHANNELS, Motion
from dmin.motion.image import Layout
from dmin.motion.skeleton import leg_length
from dmin.service.errors import APIError
from dmin.service.schemas import BVHClip

Array = np.ndarray

# Coordinates beyond this (in any unit: 10,000 km in centimetres) are no motion capture, and
# their sums overflow in the interpolation.
MAX_COORDINATE = 1e9
# Tolerance for "the same skeleton".
_OFFSET_ATOL = 1e-3


@dataclass(frozen=True)
class WorkBudget:
    """What one request may cost, in joint-frames (one joint in one frame, read or written): the
    measure that parsing, the conversions, the IK's neighbours and the output all grow with.

    max_work: one transition's joints x (frames of both clips read + frames written, the
    transition and, with ``include_context`` in BVH, the clips echoed); max_batch_work: the same
    summed over one batch body (a clip text sent by many items is read once, so counted once);
    max_output: joints x generated frames in one response (summed over a batch), which bounds
    the response's arrays."""

    max_work: int = 4_000_000
    max_batch_work: int = 6_000_000
    max_output: int = 500_000


def too_much_work(what: str, cost: int, limit: int, setting: str) -> APIError:
    """The 422 of a request over one of its budgets, naming the budget."""
    return APIError(
        422,
        "too_much_work",
        f"{what} is {cost:,} joint-frames (joints x frames read and written), more than the "
        f"budget of {limit:,} ({setting})",
        {"work": cost, "limit": limit, "budget": setting},
    )


@dataclass
class BatchLedger:
    """Running totals of one batch body against its budget, charged item by item in order."""

    budget: WorkBudget
    work: int = 0
    output: int = 0
    read: set[tuple] = field(default_factory=set)  # clip keys already counted

    def charge(self, work: int, output: int) -> None:
        if self.work + work > self.budget.max_batch_work:
            raise too_much_work(
                "the batch with this item", self.work + work, self.budget.max_batch_work, "DMIN_MAX_BATCH_WORK"
            )
        if self.output + output > self.budget.max_output:
            raise too_much_work(
                "the batch's output with this item", self.output + output, self.budget.max_output, "DMIN_MAX_OUTPUT"
            )
        self.work += work
        self.output += output


@dataclass(frozen=True)
class ClipLimits:
    max_frames: int = 20_000
    max_joints: int = 512
    max_bytes: int = 16 * 1024 * 1024
    work: WorkBudget | None = None  # None: no budget (local tools)

    def bvh(self) -> BVHLimits:
        return BVHLimits(max_joints=self.max_joints, max_frames=self.max_frames, max_bytes=self.max_bytes)


def bvh_error(which: str, exc: BVHError) -> APIError:
    """The 422 for a BVH that does not parse, naming the clip and the line."""
    return APIError(422, "invalid_bvh", f"{which}: {exc}", {"clip": which, "line": exc.line, "reason": exc.message})


def parse_clip(clip: BVHClip | dict[str, Any] | Motion, which: str, limits: ClipLimits) -> Motion:
    """A request clip (BVH text or the JSON clip form) -> Motion; ``which`` names it in errors."""
    if isinstance(clip, Motion):
        m = clip
    elif isinstance(clip, BVHClip):
        try:
            m = parse_bvh(clip.bvh, limits.bvh()) if clip.bvh.strip() else _empty(which)
        except BVHError as exc:
            raise bvh_error(which, exc) from None
    elif isinstance(clip, dict):
        m = _from_json_form(clip, which, limits.bvh())
    else:  # pragma: no cover - pydantic rules this out
        raise APIError(422, "invalid_clip", f"{which}: not a clip")
    if m.num_frames < 1:
        raise APIError(422, "empty_clip", f"{which}: the clip has no frames", {"clip": which})
    if m.num_frames > limits.max_frames:
        raise APIError(
            422,
            "too_many_frames",
            f"{which}: {m.num_frames} frames, more than the limit of {limits.max_frames}",
            {"clip": which, "frames": m.num_frames, "limit": limits.max_frames},
        )
    big = float(max(np.abs(m.lpos).max(initial=0.0), np.abs(m.offsets).max(initial=0.0)))
    if big > MAX_COORDINATE:
        raise APIError(
            422,
            "coordinates_out_of_range",
            f"{which}: a position or offset of {big:.3g}, more than the limit of {MAX_COORDINATE:.0e}",
            {"clip": which, "max": big, "limit": MAX_COORDINATE},
        )
    if m.num_joints > limits.max_joints:
        raise APIError(
            422,
            "too_many_joints",
            f"{which}: {m.num_joints} joints, more than the limit of {limits.max_joints}",
            {"clip": which, "joints": m.num_joints, "limit": limits.max_joints},
        )
    return m


def _empty(which: str) -> Motion:
    raise APIError(422, "invalid_bvh", f"{which}: the BVH text is empty", {"clip": which})


def _from_json_form(obj: dict[str, Any], which: str, limits: BVHLimits) -> Motion:
    from dmin.motion import clipjson

    try:
        return clipjson.clip_to_motion(obj, limits)
    except clipjson.ClipError as exc:
        raise APIError(422, "invalid_clip", f"{which}: {exc}", {"clip": which, "path": exc.path}) from None


def _fixed_offsets(m: Motion) -> Array:
    """Joints whose OFFSET matters: those without all three position channels (a position
    channel replaces its OFFSET axis, so Bandai's per-file Hips OFFSETs do not count)."""
    if not m.channels:
        return np.ones(m.num_joints, bool)
    return np.array([sum(c in POSITION_CHANNELS for c in ch) < 3 for ch in m.channels])


def check_pair(before: Motion, after: Motion) -> None:
    """``before`` and ``after`` must share one skeleton (their frame rates may differ: the
    after clip is resampled to the before clip's, service.intake)."""
    if before.names != after.names or not np.array_equal(before.parents, after.parents):
        b, a = set(before.names), set(after.names)
        details: dict[str, Any] = {
            "only_in_before": sorted(b - a),
            "only_in_after": sorted(a - b),
            "same_names_other_hierarchy": b == a,
        }
        message = "before and after use different skeletons"
        if b == a:
            # The same joints, in another order or under other parents: name the first one.
            k = next(
                (i for i in range(min(len(before.names), len(after.names)))
                 if before.names[i] != after.names[i] or before.parents[i] != after.parents[i]),
                0,
            )  # fmt: skip
            details["first_difference"] = {"index": k, "before": before.names[k], "after": after.names[k]}
            message = (
                f"before and after have the same joints in another order or hierarchy: joint {k} is "
                f"{before.names[k]!r} in before and {after.names[k]!r} in after"
            )
        raise APIError(422, "skeleton_mismatch", message, details)
    if not np.array_equal(before.offsets, after.offsets):
        fixed = _fixed_offsets(before) & _fixed_offsets(after)
        close = np.isclose(before.offsets, after.offsets, atol=_OFFSET_ATOL, rtol=1e-4).all(axis=1)
        bad = np.flatnonzero(fixed & ~close)
        if len(bad):
            raise APIError(
                422,
                "skeleton_mismatch",
                "before and after have the same joints but different bone offsets",
                {"joints": [before.names[j] for j in bad]},
            )


@dataclass(frozen=True)
class Match:
    """How a client clip maps onto the model's skeleton.

    order: (J,) for each model joint, the index of the clip joint that plays it; scale: the
    factor that takes the clip's lengths to the model's (by leg length).
    """

    order: Array
    scale: float

    @property
    def inverse(self) -> Array:
        inv = np.empty_like(self.order)
        inv[self.order] = np.arange(len(self.order))
        return inv


_MATCHES: dict[tuple, Array | APIError] = {}
_MAX_MATCHES = 256


def match_skeleton(m: Motion, layout: Layout, joint_map: dict[str, str] | None) -> Match:
    """Match a clip to the model's joints by name (after ``joint_map``) and hierarchy.

    Clients send the same skeleton again and again: matches are memoised by skeleton, joint
    map and model, and so are refusals (every request of a foreign rig asks here first, see
    :func:`dmin.service.rigs.plan_clip`), each raised again as a new error."""
    key = (
        tuple(m.names),
        m.parents.tobytes(),
        tuple(sorted(joint_map.items())) if joint_map else (),
        id(layout),
    )
    order = _MATCHES.get(key)
    if order is None:
        try:
            order = _match_order(m, layout, joint_map)
        except APIError as exc:
            order = exc
        if len(_MATCHES) >= _MAX_MATCHES:
            _MATCHES.clear()
        _MATCHES[key] = order
    if isinstance(order, APIError):
        raise APIError(order.status, order.code, order.message, order.details)
    return Match(order=order, scale=leg_scale(m, order, layout))


def _match_order(m: Motion, layout: Layout, joint_map: dict[str, str] | None) -> Array:
    names = [joint_map.get(n, n) for n in m.names] if joint_map else list(m.names)
    if joint_map:
        unknown = sorted(set(joint_map) - set(m.names))
        if unknown:
            raise APIError(
                422,
                "invalid_joint_map",
                f"joint_map renames joints the clip does not have: {unknown[:10]}",
                {"unknown": unknown},
            )
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise APIError(
                422,
                "invalid_joint_map",
                f"joint_map maps several joints onto {dup[:10]}",
                {"duplicates": dup},
            )
    model = list(layout.names)
    have, want = set(names), set(model)
    missing = [n for n in model if n not in have]
    extra = [n for n in names if n not in want]
    if missing or extra:
        raise APIError(
            422,
            "skeleton_mismatch",
            f"the clip's skeleton does not match the model's: {len(missing)} missing joint(s), {len(extra)} extra "
            "(rename with joint_map, or use method 'slerp', which works on any skeleton)",
            {"missing": missing, "extra": extra},
        )
    index = {n: i for i, n in enumerate(names)}
    order = np.array([index[n] for n in model], dtype=np.int64)
    # The hierarchy must agree too: the parent of each model joint must be the same joint.
    inv = np.empty_like(order)
    inv[order] = np.arange(len(order))
    bad = []
    for k, j in enumerate(order):
        p = int(m.parents[j])
        mapped = -1 if p < 0 else int(inv[p])
        if mapped != layout.parents[k]:
            bad.append(model[k])
    if bad:
        raise APIError(
            422,
            "hierarchy_mismatch",
            f"joints with another parent than in the model: {bad[:10]}",
            {"joints": bad},
        )
    return order


def leg_scale(m: Motion, order: Array, layout: Layout) -> float:
    # Bone vectors as the clip animates them: position channels (Bandai has them on every
    # joint) replace the OFFSETs, so the last frame's local positions are the real lengths.
    knees_feet = np.asarray(layout.legs)[:, 1:3]  # (L, 2): each leg's thigh and shin end
    clip_len = float(leg_length(np.asarray(m.lpos[-1])[order][knees_feet]))
    model_len = float(leg_length(np.asarray(layout.offsets)[knees_feet]))
    if clip_len < 1e-6 or model_len < 1e-6:
        raise APIError(
            422, "degenerate_skeleton", "the legs have zero length; cannot scale the clip to the model"
        )
    s = model_len / clip_len
    # Exactly 1 for the model's own skeleton, so that its clips go through untouched.
    return 1.0 if abs(s - 1.0) < 1e-4 else s
