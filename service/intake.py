"""Request clips -> checked clips: parsing (with a memo for batch bodies), the pair and frame-rate
checks, the after clip at the before clip's rate, the gap limit, the work budget and the inner
keys or root path."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from dmin.motion.bvh import BVHError
from dmin.motion.clip import FPS_RTOL, Motion
from dmin.motion.resample import resample
from dmin.service import conditions, rigs
from dmin.service.bvhcodec import BVHCodec, Keep, ParsedBVH, keep_frames
from dmin.service.clips import BatchLedger, ClipLimits, bvh_error, check_pair, parse_clip, too_much_work
from dmin.service.errors import APIError
from dmin.service.runner import Job
from dmin.service.schemas import BVHClip, InterpolateRequest

_ROLES = ("before", "after")

ClipKey = tuple  # (role, keep, text) in a batch body, else (item, role)


def stretch_span(context: int, max_gap: int) -> int:
    """The model frames (at its rate) of each clip that a self-checked request reads
    (service.selfcheck): both contexts and the longest gap, and a little for the rounding
    between rates."""
    return 2 * context + max_gap + 2


@dataclass
class Clip:
    """A parsed request clip: ``motion`` holds frames [start, start + F) of ``total``.
    ``own_frame_time``: set where the frames were resampled to another clip's rate (an after
    clip at the before clip's: :func:`at_rate`); ``total`` and ``motion`` then count frames
    at that rate, ``bvh`` is the text as sent."""

    motion: Motion
    total: int
    start: int = 0
    bvh: ParsedBVH | None = None
    own_frame_time: float | None = None


def retimed_frames(frames: int, frame_time: float, to: float) -> int:
    """How many frames ``to`` seconds apart the span of ``frames`` frames ``frame_time`` apart
    holds, from its first frame. Frame times are written with few digits (1/120 s as 0.0083333),
    so a frame within FPS_RTOL of the span's end counts (it is the clip's last frame)."""
    return int(np.floor((frames - 1) * frame_time / to * (1.0 + FPS_RTOL))) + 1 if frames > 0 else 0


def at_rate(m: Motion, frame_time: float) -> Motion:
    """``m`` resampled (motion.resample: SLERP, LERP) to frames ``frame_time`` apart from its
    first frame, which stays exact, over as much of its span as they fit."""
    n = retimed_frames(m.num_frames, m.frame_time, frame_time)
    lrot, lpos = resample(m.lrot, m.lpos, np.arange(n) * (frame_time / m.frame_time))
    return replace(m, lrot=lrot, lpos=lpos, frame_time=frame_time)


def _retimed(clip: Clip, frame_time: float) -> Clip:
    """An after clip (its first frames: ``start`` 0) at the before clip's frame time."""
    own = clip.motion.frame_time
    return Clip(at_rate(clip.motion, frame_time), retimed_frames(clip.total, own, frame_time), 0, clip.bvh, own)


@dataclass(eq=False)
class Submitted:
    job: Job
    req: InterpolateRequest


@dataclass(eq=False)
class Parsed:
    """A request whose clips are read and checked; ``cond`` its inner keys and root path (in
    the before clip's skeleton), None without."""

    job: Job
    req: InterpolateRequest
    before: Clip
    after: Clip
    cond: conditions.Conditions | None

    @property
    def needs_window(self) -> bool:
        """Whether the model reads this transition's context (to generate it, or to choose its
        length)."""
        return self.req.method == "dmin" or self.req.frames is None


class Intake:
    """Parses the clips of many requests at once (see :meth:`parse`)."""

    def __init__(
        self, codec: BVHCodec, limits: ClipLimits, context: int, model_fps: float, max_gap: int, self_check: bool = False
    ) -> None:
        self.codec = codec
        self.limits = limits
        self.context = context
        self.model_fps = model_fps
        self.max_gap = max_gap
        self.self_check = self_check  # checked requests read the stretches of service.selfcheck too

    def keeps(self, req: InterpolateRequest | None = None) -> tuple[Keep, Keep]:
        # Only the frames the model reads are converted, whatever the output: the clips that
        # include_context repeats are the client's own frame lines (service.respond), and
        # converting every frame of two long clips would cost several times the whole request.
        # The context's span in seconds, at any frame rate; for a checked request the
        # self-check's stretches too where the clip holds the longest (reading a text again,
        # :meth:`extend`, costs more than converting them; a clip too short for any is not).
        c, fps = self.context, self.model_fps
        if req is not None and self.self_check and req.method == "dmin" and req.self_check and req.keys is None and req.root_path is None:
            span = stretch_span(c, self.max_gap)
            return ("last", c, fps, span), ("first", c, fps, span)
        return ("last", c, fps), ("first", c, fps)

    def parse(
        self,
        items: list[Submitted],
        memo: dict[ClipKey, Clip | APIError] | None,
        ledger: BatchLedger | None = None,
    ) -> list[Parsed | Exception]:
        """Every item's clips. The BVH texts of all items go through one
        :meth:`BVHCodec.read_many` (clips of one skeleton become quaternions together). With a
        ``memo`` (the items of one batch body), items that send the same clip text in the same
        role parse it once. With a ``ledger`` (the batch body's budget), each item is charged
        in order, its clip texts only the first time the batch reads them."""
        store: dict[ClipKey, Clip | APIError] = memo if memo is not None else {}
        jobs: list[tuple[str, Keep | None]] = []  # (BVH text, keep) to read
        todo: dict[ClipKey, tuple[int, str]] = {}  # clip key -> (index in jobs, role)
        wanted: list[list[ClipKey | None]] = []  # per item: keys of before, after
        for it in items:
            keys: list[ClipKey | None] = []
            for clip, which, keep in zip((it.req.before, it.req.after), _ROLES, self.keeps(it.req), strict=True):
                if not isinstance(clip, BVHClip) or not clip.bvh or clip.bvh.isspace():
                    keys.append(None)  # the JSON clip form, or an empty text (reported by _one)
                    continue
                key = (which, keep, clip.bvh) if memo is not None else (id(it), which)
                if key not in store and key not in todo:
                    todo[key] = (len(jobs), which)
                    jobs.append((clip.bvh, keep))
                keys.append(key)
            wanted.append(keys)
        read = self.codec.read_many(jobs, self.limits.bvh()) if jobs else []
        # One Clip (or error) per text, shared by the items that sent it: read-only from here on
        # (items copy what they change).
        for key, (j, which) in todo.items():
            store[key] = self._clip(read[j], which)
        out: list[Parsed | Exception] = []
        for it, keys in zip(items, wanted, strict=True):
            try:
                p = self._one(it, [None if k is None else store[k] for k in keys])
                if ledger is not None:
                    self._charge(p, keys, ledger)
                out.append(p)
            except Exception as exc:  # reported per item
                out.append(exc)
        return out

    def context_frames(self, fps: float) -> int:
        """How many frames of a clip at ``fps`` the context reads (:meth:`keeps`)."""
        return keep_frames(self.keeps()[0], 1.0 / fps)

    def extend(self, clip: Clip, sent: Any, which: str, frames: int) -> Clip:
        """``clip`` with at least its last (before) or first (after) ``frames`` frames, or all
        it has: read again where the context's keep left them out."""
        if clip.motion.num_frames >= min(frames, clip.total):
            return clip
        assert isinstance(sent, BVHClip)  # the JSON clip form is always read whole
        own = clip.own_frame_time
        if own is not None:  # a resampled after clip: its own frames that span as long
            frames = int(np.ceil((frames - 1) * clip.motion.frame_time / own - 1e-9)) + 1
        r = self.codec.read(sent.bvh, self.limits.bvh(), ("last" if which == "before" else "first", frames))
        read = Clip(r.motion, r.total, r.start, r)
        return read if own is None else _retimed(read, clip.motion.frame_time)

    def whole(self, clip: Clip, sent: Any) -> Motion:
        """Every frame of a clip that was parsed for its context window only (:meth:`keeps`):
        read again in full, for the rare output that repeats a clip in another skeleton's
        layout."""
        if clip.start == 0 and clip.motion.num_frames == clip.total:
            return clip.motion
        assert isinstance(sent, BVHClip)  # the JSON clip form is always read whole
        m = self.codec.read(sent.bvh, self.limits.bvh(), None).motion
        return m if clip.own_frame_time is None else at_rate(m, clip.motion.frame_time)

    def _clip(self, r: ParsedBVH | BVHError, which: str) -> Clip | APIError:
        try:
            if isinstance(r, BVHError):
                raise bvh_error(which, r)
            parse_clip(r.motion, which, self.limits)  # the shared size checks
            return Clip(r.motion, r.total, r.start, r)
        except APIError as exc:
            return exc

    def _one(self, it: Submitted, parsed: Sequence[Clip | APIError | None]) -> Parsed:
        req = it.req
        clips: list[Clip] = []
        for clip, which, got in zip((req.before, req.after), _ROLES, parsed, strict=True):
            if isinstance(got, APIError):
                raise got
            if got is not None:
                clips.append(got)
            elif isinstance(clip, BVHClip):
                raise APIError(422, "invalid_bvh", f"{which}: the BVH text is empty", {"clip": which})
            else:
                m = parse_clip(clip, which, self.limits)
                clips.append(Clip(m, m.num_frames))
        before, after = clips
        check_pair(before.motion, after.motion)
        fps = before.motion.fps
        retime = not rigs.same_rate(after.motion.fps, fps)
        if retime:
            # The after clip at the before clip's rate: one clip's frames from here on, and the
            # answer in the before clip's rate. Its frames are resampled after the work budget
            # is charged for them (its total, counted at that rate).
            rigs.check_fps(fps, "before")
            rigs.check_fps(after.motion.fps, "after")
            own = after.motion.frame_time
            after = replace(after, total=retimed_frames(after.total, own, before.motion.frame_time), own_frame_time=own)
        if (req.method == "dmin" or req.frames is None) and not rigs.same_rate(fps, self.model_fps):
            rigs.check_fps(fps)  # the model's resampling covers this range
        if req.frames is not None:
            limit = rigs.max_frames(self.max_gap, fps, self.model_fps)
            if req.frames > limit:
                raise APIError(
                    422,
                    "gap_too_long",
                    f"frames={req.frames} at {fps:.4g} fps is more than the maximum gap of "
                    f"{limit} frames ({self.max_gap / self.model_fps:.4g} s)",
                    {"frames": req.frames, "max": limit, "max_seconds": self.max_gap / self.model_fps},
                )
        self._check_work(req, before, after)
        if retime:
            after = replace(after, motion=at_rate(after.motion, before.motion.frame_time))
        bvh = before.bvh
        cond = conditions.read(req, before.motion, bvh.skeleton if bvh is not None else None, req.frames)
        return Parsed(it.job, req, before, after, cond)

    # ------------------------------------------------------------------ work budget
    def _cost(self, req: InterpolateRequest, b: Clip, a: Clip) -> tuple[int, int, int]:
        """(joint-frames read, written, generated) of a parsed item: every frame of both clips
        is read; the transition is written (at most the longest gap when the AIN chooses), and
        the clips again with include_context in BVH."""
        joints = b.motion.num_joints
        n = req.frames if req.frames is not None else rigs.max_frames(self.max_gap, b.motion.fps, self.model_fps)
        read = joints * (b.total + a.total)
        generated = joints * n
        echoed = read if req.output == "bvh" and req.include_context else 0
        return read, generated + echoed, generated

    def _check_work(self, req: InterpolateRequest, b: Clip, a: Clip) -> None:
        budget = self.limits.work
        if budget is None:
            return
        read, written, generated = self._cost(req, b, a)
        if read + written > budget.max_work:
            raise too_much_work("this transition", read + written, budget.max_work, "DMIN_MAX_WORK")
        if generated > budget.max_output:
            raise too_much_work("this transition's output", generated, budget.max_output, "DMIN_MAX_OUTPUT")

    def _charge(self, p: Parsed, keys: list[ClipKey | None], ledger: BatchLedger) -> None:
        """Charge an item to its batch: a clip text the batch has read already costs nothing
        more to read (the memo parsed it once)."""
        read, written, generated = self._cost(p.req, p.before, p.after)
        joints = p.before.motion.num_joints
        for key, clip in zip(keys, (p.before, p.after), strict=True):
            if key is not None and key in ledger.read:
                read -= joints * clip.total
        ledger.charge(read + written, generated)
        ledger.read.update(k for k in keys if k is not None)
