"""The whole transition, from request clips to the response: the one code path that the HTTP
routes, the micro-batcher, ``dmin interpolate`` and ``GET /benchmark`` share.

Stages, each timed in milliseconds: ``parse`` (clips -> Motion, checks), ``prepare`` (skeleton
match and the canonical context images, batched), ``ain`` (gap length, when the request leaves
it open), ``generator`` (one forward pass for all items), ``decode`` (canvas -> clip frame), ``ik``
(CCD on the legs), ``output`` (JSON arrays and BVH text). The numpy stages run on the whole
batch at once, grouped by gap length where shapes must agree: the per-call overhead of numpy on
small arrays, not arithmetic, is what a single transition costs, so batching concurrent
requests is what buys throughput. Results are those of :func:`motion.image.make_window` and
:func:`motion.image.read_transition` per item (tested); an item that fails is reported on its
own and does not stop the others.
"""

from __future__ import annotations

import logging
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, cast

import numpy as np
from dmin.motion import quat
from dmin.motion.bvh import BVHError, write_bvh
from dmin.motion.canonical import Rigid, apply
from dmin.motion.clip import Motion
from dmin.motion.fk_levels import joint_positions
from dmin.motion.image import add_keys, add_root_path, decode, place
from dmin.motion.interp import interp
from dmin.motion.kinematics import ancestors
from dmin.service import conditions, inplace, rigs
from dmin.service.bvhcodec import BVHCodec, Keep, ParsedBVH
from dmin.service.clips import (
    BatchLedger,
    ClipLimits,
    Match,
    bvh_error,
    check_pair,
    parse_clip,
    too_much_work,
)
from dmin.service.engine import Engine
from dmin.service.errors import APIError
from dmin.service.schemas import (
    BVHClip,
    InterpolateRequest,
    InterpolateResponse,
    LengthResponse,
    Timing,
    Transition,
)
from dmin.service.window import context_images, encode_rows, to_canonical

log = logging.getLogger(__name__)

Array = np.ndarray

# JSON output precision: 1e-6 is far below what a joint angle or a millimetre needs, and shorter
# numbers make a smaller, faster response.
_DECIMALS = 6
_DEFAULT_CONTEXT = 10
# Explicit batches of PIPELINE_MIN items or more run as a pipeline of chunks (Pipeline._chunks):
# a small first chunk, so that the first forward pass starts early, then chunks of about
# PIPELINE_CHUNK. Every chunk pays the numpy calls' fixed cost, so a few chunks beat both one
# batch and many small ones (docs/benchmarks.md, "Measurements behind the current code").
PIPELINE_MIN = 16
PIPELINE_CHUNK = 13
# Position channels closer than this to their OFFSET are left out of transition.joint_positions
# (Bandai's non-root joints differ from theirs by ~1e-5 cm).
_POSITION_TOL = 1e-4
# The farthest the root may travel from key to key, in the model's units (centimetres on the
# Bandai skeleton): 50 m, more than a sprint covers in the longest gap (3 s).
MAX_TRAVEL = 5000.0


class NonFiniteOutput(RuntimeError):
    """A model returned NaN or infinity: a server fault (500), never a 200 with bad numbers."""


class InternalError(Exception):
    """An unexpected failure of one item, kept with its traceback for the route to re-raise."""

    def __init__(self, exc: BaseException) -> None:
        super().__init__(repr(exc))
        self.original = exc


@dataclass
class Clip:
    """A parsed request clip: ``motion`` holds frames [start, start + F) of ``total``."""

    motion: Motion
    total: int
    start: int = 0
    bvh: ParsedBVH | None = None


@dataclass
class _Item:
    req: InterpolateRequest
    t0: float
    index: int = 0  # in the request list
    timing: dict[str, float] = field(default_factory=dict)
    before: Clip | None = None
    after: Clip | None = None
    match: Match | None = None
    n: int | None = None
    source: str = "request"
    ctx: Array | None = None  # context image (2C, D)
    xf: Rigid | None = None  # clip -> canonical frame
    ref_lpos: Array | None = None  # canonical local positions of the last before-frame
    ctx_legs: Array | None = None  # world positions of the leg joints in the context (2C, 8, 3)
    out: Array | None = None  # generator output canvas (T, D)
    gap: tuple[int, int] = (0, 0)
    lrot: Array | None = None  # transition (n, J, 4/3), model joint order, then clip order
    lpos: Array | None = None
    legs: Array | None = None
    ik_applied: bool = False
    plan: rigs.RigPlan | None = None  # a clip that needs its rig or frame rate converted
    rig_ctx: rigs.Context | None = None
    clip_n: int | None = None  # with a plan: the transition length in the clip's frames
    keys: tuple[Array, Array, Array, Array] | None = None  # the key frames as decode gives frames
    cond: conditions.Conditions | None = None  # inner keys and a root path, in the clip's skeleton
    lines: list[str] | None = None  # the transition's BVH frame lines, when output is bvh
    rounded: tuple | None = None  # (rotations, positions, trajectory, its joint) for the response
    error: Exception | None = None


def _pad_context(lrot: Array, lpos: Array, c: int, at_start: bool) -> tuple[Array, Array]:
    """Clips shorter than the model's context repeat their edge frame (documented)."""
    k = c - len(lrot)
    if k <= 0:
        return lrot, lpos
    if at_start:
        return np.concatenate([np.repeat(lrot[:1], k, 0), lrot]), np.concatenate(
            [np.repeat(lpos[:1], k, 0), lpos]
        )
    return np.concatenate([lrot, np.repeat(lrot[-1:], k, 0)]), np.concatenate(
        [lpos, np.repeat(lpos[-1:], k, 0)]
    )


def trajectory_joint(m: Motion) -> int:
    """The first joint whose position channels move (design.md's ``root``), else joint 0."""
    if m.num_frames > 1:
        hits = np.flatnonzero(np.ptp(m.lpos, axis=0).max(axis=-1) > 1e-6)
        if len(hits):
            return int(hits[0])
    return 0


_ROLES = ("before", "after")


def _clips_of(req: InterpolateRequest) -> tuple[Any, Any]:
    return req.before, req.after


class Pipeline:
    """Runs transitions with one :class:`Engine` (None: only method 'slerp' with frames given)."""

    def __init__(
        self,
        engine: Engine | None,
        limits: ClipLimits | None = None,
        max_gap: int | None = None,
        on_stage: Any = None,
        codec: BVHCodec | None = None,
        inplace: bool = True,
    ) -> None:
        self.engine = engine
        self.limits = limits or ClipLimits()
        model_max = engine.max_gap if engine is not None else 90
        self.max_gap = min(max_gap or model_max, model_max)
        self.on_stage = on_stage  # callable(stage, seconds) for the metrics
        self.codec = codec or BVHCodec()
        self.context = engine.layout.context if engine is not None else _DEFAULT_CONTEXT
        self.model_fps = engine.fps if engine is not None else rigs.DEFAULT_FPS
        self.inplace = inplace  # service.inplace: standing pairs keep their legs still

    # ------------------------------------------------------------------ public
    def interpolate(self, req: InterpolateRequest) -> InterpolateResponse:
        out = self.interpolate_batch([req])[0]
        if isinstance(out, InternalError):
            raise out.original
        if isinstance(out, Exception):
            raise out
        return out

    def interpolate_batch(
        self,
        reqs: list[InterpolateRequest],
        t0s: list[float] | None = None,
        batch_request: bool = False,
        on_result: Callable[[int, InterpolateResponse | Exception], None] | None = None,
    ) -> list[InterpolateResponse | Exception]:
        """One result per request: the response, an APIError (client mistake) or an
        InternalError (a fault, logged here). ``t0s``: when each request arrived (for its
        total; default now). ``batch_request``: the items of one /interpolate/batch body, not
        separate requests micro-batched together: items that send the same clip text parse it
        once (a tool that builds transitions between the clips of a library sends each clip many
        times), and the forward pass may use every core (:meth:`Engine.generate`).
        ``on_result(k, result)``: called in this thread as soon as item k is done (a long batch
        finishes in chunks: the caller's own work on a result, such as serialising it, then
        overlaps the next chunk's forward pass)."""
        now = time.perf_counter()
        items = [_Item(r, now if t0s is None else t0s[k], index=k) for k, r in enumerate(reqs)]
        memo: dict[tuple, Clip | APIError] | None = {} if batch_request else None
        work = self.limits.work
        ledger = BatchLedger(work) if batch_request and work is not None else None
        results: list[InterpolateResponse | Exception | None] = [None] * len(items)  # by index
        chunks = self._chunks(items) if batch_request else [items]
        if len(chunks) == 1:
            self._front(items, memo, ledger)
            self._batched(
                items, lambda todo: self._run_generator(todo, batch_request), "generator", self._generates
            )
            self._back(items, results, on_result)
        else:
            # A long batch as a pipeline of chunks: while onnxruntime runs one chunk's forward
            # pass in the engine's background thread (it releases the GIL), this thread parses
            # and prepares the next chunk and finishes the previous one.
            running: tuple[list[_Item], Any] | None = None  # (chunk, its forward pass)
            for chunk in chunks:
                self._front(chunk, memo, ledger)
                started = self._submit_generator(chunk)
                if running is not None:
                    self._collect_generator(running[1])
                    self._back(running[0], results, on_result)
                running = (chunk, started)
            assert running is not None
            self._collect_generator(running[1])
            self._back(running[0], results, on_result)
        return cast(list[InterpolateResponse | Exception], results)  # _back fills every slot

    def _chunks(self, items: list[_Item]) -> list[list[_Item]]:
        """How an explicit batch is pipelined: [items] (whole) below PIPELINE_MIN or without a
        background thread for the forward pass, else a first chunk of 4-8 and then chunks of
        about PIPELINE_CHUNK."""
        n = len(items)
        if self.engine is None or not self.engine.can_overlap or n < PIPELINE_MIN:
            return [items]
        first = min(8, max(4, round(n / 5)))
        rest = n - first
        k = -(-rest // PIPELINE_CHUNK)
        return [items[:first]] + [items[first + i * rest // k : first + (i + 1) * rest // k] for i in range(k)]

    def _front(
        self, items: list[_Item], memo: dict[tuple, Clip | APIError] | None, ledger: BatchLedger | None = None
    ) -> None:
        """Everything before the generator: parse, the context windows, the AIN."""
        self._parse_all(items, memo, ledger)
        self._batched(items, self._prepare, "prepare", lambda it: self._needs_window(it))
        self._batched(items, self._run_ain, "ain", lambda it: it.n is None)

    def _back(
        self,
        items: list[_Item],
        results: list[InterpolateResponse | Exception | None],
        on_result: Callable[[int, InterpolateResponse | Exception], None] | None,
    ) -> None:
        """Everything after the generator, up to each item's response (or error), into
        ``results`` at the item's index."""
        self._batched(items, self._decode, "decode", lambda it: True)
        self._batched(items, self._gate, "decode", lambda it: self.inplace and it.req.method == "dmin")
        self._batched(items, self._ik, "ik", lambda it: it.req.method == "dmin" and it.req.ik)
        self._batched(items, self._to_clip_order, "output", lambda it: it.req.method == "dmin")
        self._batched(items, self._frame_lines, "output", lambda it: it.req.output == "bvh")
        self._batched(items, self._rounded, "output", lambda it: True)
        for it in items:
            out = self._finish(it)
            results[it.index] = out
            if on_result is not None:
                try:
                    on_result(it.index, out)
                except Exception:  # the caller's hook; the result stands
                    log.exception("on_result failed for item %d", it.index)

    def _finish(self, it: _Item) -> InterpolateResponse | Exception:
        """The item's response with its timings, or its error."""
        if it.error is None:
            t = time.perf_counter()
            try:
                resp = self._response(it)
                self._add(it, "output", t)
                resp.timing_ms = Timing(**it.timing, total=round(1000.0 * (time.perf_counter() - it.t0), 3))
                if self.on_stage is not None:
                    for stage, v in it.timing.items():
                        self.on_stage(stage, v / 1000.0)
                return resp
            except Exception as exc:  # reported per item
                self._fail(it, exc)
        return cast(Exception, it.error)

    def predict_length(
        self, before: Any, after: Any, joint_map: dict[str, str] | None = None, up: str = "auto"
    ) -> LengthResponse:
        if self.engine is None:
            raise APIError(503, "model_unavailable", "no model is loaded")
        it = _Item(
            InterpolateRequest(before=before, after=after, joint_map=joint_map, up=up), time.perf_counter()
        )
        self._parse_all([it], None)
        self._prepare([it])
        if it.error is not None:
            raise it.error
        assert it.ctx is not None  # set by _prepare
        probs = self.engine.predict(it.ctx[None])[0]
        if not np.isfinite(probs).all():
            raise NonFiniteOutput("the AIN returned non-finite probabilities")
        classes = self.engine.classes
        k = int(np.argmax(probs))
        frames = self._clamp(classes[k])
        if it.plan is not None:  # the AIN counts the model's frames; the client counts its own
            assert it.before is not None
            fps = it.before.motion.fps
            classes = [rigs.clip_frames(n, fps, self.model_fps) for n in classes]
            frames = min(rigs.clip_frames(frames, fps, self.model_fps), rigs.max_frames(self.max_gap, fps, self.model_fps))
        return LengthResponse(frames=frames, classes=classes, probabilities=[float(p) for p in probs])

    # ------------------------------------------------------------------ plumbing
    def _fail(self, it: _Item, exc: Exception) -> None:
        if isinstance(exc, APIError):
            it.error = exc
        else:
            log.error("transition failed: %r", exc, exc_info=exc)
            it.error = InternalError(exc)

    def _guard(self, it: _Item, fn: Any) -> None:
        if it.error is None:
            try:
                fn(it)
            except Exception as exc:  # one item's failure must not stop the rest
                self._fail(it, exc)

    def _batched(self, items: list[_Item], fn: Any, stage: str, want: Any) -> None:
        todo = [it for it in items if it.error is None and want(it)]
        if not todo:
            return
        t = time.perf_counter()
        try:
            fn(todo)
        except Exception as exc:  # a failed batched step fails its items only
            for it in todo:
                if it.error is None:
                    self._fail(it, exc)
        ms = 1000.0 * (time.perf_counter() - t)
        for it in todo:
            it.timing[stage] = round(it.timing.get(stage, 0.0) + ms, 3)

    @staticmethod
    def _add(it: _Item, stage: str, t: float) -> None:
        it.timing[stage] = round(it.timing.get(stage, 0.0) + 1000.0 * (time.perf_counter() - t), 3)

    def _clamp(self, n: int) -> int:
        return int(min(max(n, 1), self.max_gap))

    # ------------------------------------------------------------------ parse
    def _keeps(self, req: InterpolateRequest) -> tuple[Keep | None, Keep | None]:
        # Only the frames the model reads are converted, whatever the output: the clips that
        # include_context repeats are the client's own frame lines (Pipeline._bvh), and
        # converting every frame of two long clips cost several times the whole request.
        # The context's span in seconds, at any frame rate.
        return ("last", self.context, self.model_fps), ("first", self.context, self.model_fps)

    def _parse_all(
        self, items: list[_Item], memo: dict[tuple, Clip | APIError] | None, ledger: BatchLedger | None = None
    ) -> None:
        """Parse every item's clips. The BVH texts of all items go through one
        :meth:`BVHCodec.read_many` (clips of one skeleton become quaternions together). With a
        ``memo`` (the items of one batch body), items that send the same clip text in the same
        role parse it once. With a ``ledger`` (the batch body's budget), each item is charged
        in order, its clip texts only the first time the batch reads them."""
        t = time.perf_counter()
        store: dict[tuple, Clip | APIError] = memo if memo is not None else {}
        jobs: list[tuple[str, Keep | None]] = []  # (BVH text, keep) to read
        todo: dict[tuple, tuple[int, str]] = {}  # clip key -> (index in jobs, role)
        wanted: list[tuple[_Item, list[tuple | None]]] = []  # per item: keys of before, after
        for it in items:
            if it.error is not None:
                continue
            keys: list[tuple | None] = []
            for clip, which, keep in zip(_clips_of(it.req), _ROLES, self._keeps(it.req), strict=True):
                if not isinstance(clip, BVHClip) or not clip.bvh or clip.bvh.isspace():
                    keys.append(None)  # the JSON clip form, or an empty text (reported by _parse)
                    continue
                key = (which, keep, clip.bvh) if memo is not None else (id(it), which)
                if key not in store and key not in todo:
                    todo[key] = (len(jobs), which)
                    jobs.append((clip.bvh, keep))
                keys.append(key)
            wanted.append((it, keys))
        read = self.codec.read_many(jobs, self.limits.bvh()) if jobs else []
        # One Clip (or error) per text, shared by the items that sent it: read-only from here on
        # (items copy what they change).
        for key, (j, which) in todo.items():
            store[key] = self._clip(read[j], which)
        for it, keys in wanted:
            got = [None if k is None else store[k] for k in keys]
            self._guard(it, lambda it, got=got: self._parse(it, got))
            if ledger is not None:
                self._guard(it, lambda it, keys=keys: self._charge(it, keys, ledger))
        ms = 1000.0 * (time.perf_counter() - t)
        for it, _ in wanted:
            it.timing["parse"] = round(ms, 3)

    def _clip(self, r: ParsedBVH | BVHError, which: str) -> Clip | APIError:
        try:
            if isinstance(r, BVHError):
                raise bvh_error(which, r)
            parse_clip(r.motion, which, self.limits)  # the shared size checks
            return Clip(r.motion, r.total, r.start, r)
        except APIError as exc:
            return exc

    def _parse(self, it: _Item, parsed: list[Clip | APIError | None]) -> None:
        req = it.req
        clips: list[Clip] = []
        for clip, which, got in zip(_clips_of(req), _ROLES, parsed, strict=True):
            if isinstance(got, APIError):
                raise got
            if got is not None:
                clips.append(got)
            elif isinstance(clip, BVHClip):
                raise APIError(422, "invalid_bvh", f"{which}: the BVH text is empty", {"clip": which})
            else:
                m = parse_clip(clip, which, self.limits)
                clips.append(Clip(m, m.num_frames))
        it.before, it.after = clips
        check_pair(it.before.motion, it.after.motion)
        fps = it.before.motion.fps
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
            it.n, it.source = req.frames, "request"
        self._check_work(it)
        bvh = it.before.bvh
        it.cond = conditions.read(req, it.before.motion, bvh.skeleton if bvh is not None else None, it.n)

    # ------------------------------------------------------------------ work budget
    def _cost(self, it: _Item) -> tuple[int, int, int]:
        """(joint-frames read, written, generated) of a parsed item: every frame of both clips
        is read; the transition is written (at most the longest gap when the AIN chooses), and
        the clips again with include_context in BVH."""
        assert it.before is not None and it.after is not None
        b, a, req = it.before, it.after, it.req
        joints = b.motion.num_joints
        n = req.frames if req.frames is not None else rigs.max_frames(self.max_gap, b.motion.fps, self.model_fps)
        read = joints * (b.total + a.total)
        generated = joints * n
        echoed = read if req.output == "bvh" and req.include_context else 0
        return read, generated + echoed, generated

    def _check_work(self, it: _Item) -> None:
        budget = self.limits.work
        if budget is None:
            return
        read, written, generated = self._cost(it)
        if read + written > budget.max_work:
            raise too_much_work("this transition", read + written, budget.max_work, "DMIN_MAX_WORK")
        if generated > budget.max_output:
            raise too_much_work("this transition's output", generated, budget.max_output, "DMIN_MAX_OUTPUT")

    def _charge(self, it: _Item, keys: list[tuple | None], ledger: BatchLedger) -> None:
        """Charge an item to its batch: a clip text the batch has read already costs nothing
        more to read (the memo parsed it once)."""
        assert it.before is not None and it.after is not None
        read, written, generated = self._cost(it)
        joints = it.before.motion.num_joints
        for key, clip in zip(keys, (it.before, it.after), strict=True):
            if key is not None and key in ledger.read:
                read -= joints * clip.total
        ledger.charge(read + written, generated)
        ledger.read.update(k for k in keys if k is not None)

    # ------------------------------------------------------------------ prepare
    def _needs_window(self, it: _Item) -> bool:
        return it.req.method == "dmin" or it.n is None

    def _match(self, it: _Item) -> None:
        """Skeleton and frame rate against the model; slerp without frames needs them for the AIN."""
        if self.engine is None:
            raise APIError(
                503, "model_unavailable", "no model is loaded; only method 'slerp' with frames works"
            )
        assert it.before is not None  # set by _parse
        b = it.before.motion
        lay = self.engine.layout
        try:
            p = rigs.plan_clip(b, lay, it.req.joint_map, None if it.req.up == "auto" else it.req.up)
            native_rate = rigs.same_rate(b.fps, self.model_fps)
            if not native_rate:
                rigs.check_fps(b.fps)
            if p.kind != "native" or not native_rate:
                # The rig or the rate is converted on the way in and out (service.rigs): the
                # model-order stages then see the model's skeleton as it is.
                it.plan = p
                if it.n is not None:  # requested in the clip's frames
                    it.clip_n = it.n
                    it.n = self._clamp(rigs.model_frames(it.n, b.fps, self.model_fps))
            # A converted clip reaches the model's order as it is (identity, model units).
            match = rigs.match_of(p) if it.plan is None else Match(order=np.arange(lay.num_joints), scale=1.0)
        except APIError as err:
            if it.req.method == "dmin":
                raise
            raise APIError(
                422,
                "frames_required",
                "frames is required for method 'slerp' on a clip the AIN cannot read: " + err.message,
                {"reason": err.code, **(err.details or {})},
            ) from None
        it.match = match
        if it.cond is not None and it.req.method == "dmin" and self.engine.mask_channels < 3:
            raise APIError(
                422, "keys_unsupported", "the served model was not trained for keys or a root path; use method 'slerp'", {}
            )

    def _prepare(self, items: list[_Item]) -> None:
        for it in items:
            self._guard(it, self._match)
        todo = [it for it in items if it.error is None]
        if not todo:
            return
        assert self.engine is not None  # _match fails every item without an engine
        lay = self.engine.layout
        c = lay.context
        for it in todo:
            if it.plan is not None:
                self._guard(it, self._rig_context)
        todo = [it for it in todo if it.error is None]
        if not todo:
            return
        rs, ps = [], []
        for it in todo:
            assert it.match is not None and it.before is not None and it.after is not None
            o, s = it.match.order, it.match.scale
            b, a = it.before.motion, it.after.motion
            if it.plan is not None:
                assert it.rig_ctx is not None  # set by _rig_context
                rs.append(it.rig_ctx.lrot)
                ps.append(it.rig_ctx.lpos)
                r, p = it.rig_ctx.lrot, it.rig_ctx.lpos
                it.keys = (r[c - 1], p[c - 1], r[c], p[c])
                continue
            # decode gives the clip's size: the key frames unscaled, in the model's joint order
            it.keys = (b.lrot[-1, o], b.lpos[-1, o], a.lrot[0, o], a.lpos[0, o])
            b_r, b_p = _pad_context(b.lrot[-c:, o], b.lpos[-c:, o] * s, c, at_start=True)
            a_r, a_p = _pad_context(a.lrot[:c, o], a.lpos[:c, o] * s, c, at_start=False)
            rs.append(np.concatenate([b_r, a_r]))
            ps.append(np.concatenate([b_p, a_p]))
        # make_window, on the whole batch: canonical frame of the last before-frame.
        img, xf, ref_lpos, legs = context_images(np.stack(rs), np.stack(ps), lay, c - 1)
        lo, hi = lay.columns["root"]
        for k, it in enumerate(todo):
            if it.req.method == "dmin":
                self._guard(it, lambda it, k=k: self._check_travel(it, img[k, :, lo:hi]))
            if it.error is not None:
                continue
            it.ctx = img[k]
            it.xf = Rigid(xf.rot[k], xf.pos[k])
            it.ref_lpos = ref_lpos[k]
            assert it.match is not None
            it.ctx_legs = legs[k] / it.match.scale  # clip size, for the IK

    def _check_travel(self, it: _Item, root: Array) -> None:
        """The root's distance from key to key (model units, root (2C, 3) of the context image)
        within MAX_TRAVEL: farther is no transition a body makes in the longest gap."""
        c = self.context
        d = float(np.linalg.norm(root[c, [0, 2]] - root[c - 1, [0, 2]]))
        if d > MAX_TRAVEL:
            assert it.match is not None
            rc = it.rig_ctx
            scale = it.match.scale if rc is None else (rc.retarget.scale if rc.retarget is not None else rc.scale)
            raise APIError(
                422,
                "gap_too_far",
                f"the after clip starts {d / scale:.4g} units from where the before clip ends; the limit "
                f"is {MAX_TRAVEL / scale:.4g} (50 m for a human-sized rig)",
                {"distance": d / scale, "limit": MAX_TRAVEL / scale},
            )

    def _rig_context(self, it: _Item) -> None:
        """The model-skeleton, model-rate context of an item with a plan."""
        assert it.plan is not None and it.before is not None and it.after is not None
        it.rig_ctx = rigs.context(it.plan, it.before.motion, it.after.motion, self.context, self.model_fps)

    # ------------------------------------------------------------------ models
    def _run_ain(self, items: list[_Item]) -> None:
        assert self.engine is not None  # items reach here only after _prepare
        probs = self.engine.predict(np.stack([cast(Array, it.ctx) for it in items]))
        for it, p, k in zip(items, probs, np.argmax(probs, axis=1), strict=True):
            if not np.isfinite(p).all():  # argmax of NaN is 0: a silent wrong answer
                self._fail(it, NonFiniteOutput("the AIN returned non-finite probabilities"))
                continue
            it.n, it.source = self._clamp(self.engine.classes[int(k)]), "ain"
            if it.plan is not None:
                assert it.before is not None
                fps = it.before.motion.fps
                it.clip_n = min(
                    rigs.clip_frames(it.n, fps, self.model_fps), rigs.max_frames(self.max_gap, fps, self.model_fps)
                )
                if it.req.method == "slerp":  # interpolated in the clip's own frames
                    it.n = it.clip_n

    @staticmethod
    def _generates(it: _Item) -> bool:
        return it.req.method == "dmin"

    def _canvases(self, items: list[_Item]) -> tuple[Array, Array]:
        assert self.engine is not None  # items reach here only after _prepare
        lay = self.engine.layout
        c = lay.context
        canvases, masks = [], []
        for it in items:
            assert it.ctx is not None and it.n is not None  # set by _prepare and _parse/_run_ain
            canvas, mask, it.gap = place(it.ctx[:c], it.ctx[c:], it.n, lay.canvas)
            if it.cond is not None:
                self._condition(it, canvas, mask)
            canvases.append(canvas)
            masks.append(mask)
        return np.stack(canvases), np.stack(masks)

    def _to_model(self, it: _Item, lrot: Array, lpos: Array) -> tuple[Array, Array]:
        """Poses of the clip's skeleton (K, Jc, 4), (K, Jc, 3) -> the model's skeleton, in the
        model's units and world (the frame its context was made in)."""
        rc = it.rig_ctx
        if rc is not None and rc.retarget is not None:
            rt = rc.retarget
            r, p = rt.kept_to_model(lrot[:, rt.keep], lpos[:, rt.keep])
            return quat.normalize(r), p
        o = it.plan.order if it.plan is not None else cast(Match, it.match).order
        s = rc.scale if rc is not None else cast(Match, it.match).scale
        assert o is not None  # a native plan has its order
        return lrot[:, o], lpos[:, o] * s

    def _path_to_model(self, it: _Item, path: Array) -> Array:
        """Trajectory-joint world positions (P, 3) of the clip -> the model root's, model units."""
        rc = it.rig_ctx
        if rc is not None and rc.retarget is not None:
            return rc.retarget.point_to_model(path)
        return path * (rc.scale if rc is not None else cast(Match, it.match).scale)

    def _model_frames(self, it: _Item, frames: Array) -> Array:
        n_clip = it.clip_n if it.plan is not None else it.n
        return conditions.model_rows(frames, cast(int, n_clip), cast(int, it.n))

    def _condition(self, it: _Item, canvas: Array, mask: Array) -> None:
        """The item's inner keys and root path into its canvas (T, D) and mask (T, 3)."""
        cond, xf, lay = cast(conditions.Conditions, it.cond), cast(Rigid, it.xf), cast(Engine, self.engine).layout
        s = it.gap[0]
        c = lay.context
        if cond.has_keys:
            r, p = self._to_model(it, cond.lrot, cond.lpos)
            ref = cast(Array, it.ctx)[c - 1, slice(*lay.columns["quat"])].reshape(lay.num_joints, 4)
            rows = s - 1 + self._model_frames(it, cond.frames)
            add_keys(canvas, mask, rows, encode_rows(r, p, lay, xf, ref.astype(np.float64)))
        if cond.has_path and cond.weight >= 1.0:
            # A hard path is the model's to follow; a soft one moves its free answer afterwards
            # (conditioned on the path, the answer would be on it whatever the weight).
            rows = s - 1 + self._model_frames(it, cond.path_frames)
            free = mask[rows, 0] > 0.5  # a key's row has its root already
            pts = to_canonical(self._path_to_model(it, cond.path), xf)
            add_root_path(canvas, mask, rows[free], pts[free], lay)

    def _take_outputs(self, items: list[_Item], out: Array) -> None:
        for it, o in zip(items, out, strict=True):
            if not np.isfinite(o).all():  # one item's NaN fails that item, not its batch
                self._fail(it, NonFiniteOutput("the generator returned non-finite values"))
                continue
            it.out = o

    def _run_generator(self, items: list[_Item], split: bool = False) -> None:
        assert self.engine is not None  # items reach here only after _prepare
        canvas, mask = self._canvases(items)
        self._take_outputs(items, self.engine.generate(canvas, mask, split=split))

    def _submit_generator(self, items: list[_Item]) -> tuple[list[_Item], Any] | None:
        """Start the forward pass of ``items`` in the engine's background thread."""
        todo = [it for it in items if it.error is None and self._generates(it)]
        if not todo:
            return None
        assert self.engine is not None  # _chunks pipelines only with an engine
        try:
            canvas, mask = self._canvases(todo)
        except Exception as exc:  # fails these items only
            for it in todo:
                self._fail(it, exc)
            return None
        return todo, self.engine.submit(canvas, mask)

    def _collect_generator(self, started: tuple[list[_Item], Any] | None) -> None:
        """Wait for a forward pass started by :meth:`_submit_generator` and take its output."""
        if started is None:
            return
        todo, future = started
        try:
            out, seconds = future.result()
            self._take_outputs(todo, out)
        except Exception as exc:  # a failed forward pass fails its items only
            for it in todo:
                if it.error is None:
                    self._fail(it, exc)
            return
        for it in todo:
            it.timing["generator"] = round(1000.0 * seconds, 3)

    # ------------------------------------------------------------------ decode, IK
    def _decode(self, items: list[_Item]) -> None:
        groups: dict[int, list[_Item]] = defaultdict(list)
        for it in items:
            if it.req.method == "slerp":
                self._guard(it, self._slerp)
            else:
                assert it.n is not None  # set by _parse or _run_ain
                groups[it.n].append(it)
        lay = self.engine.layout if self.engine is not None else None
        for _, group in groups.items():
            # read_transition on a group of equal gap length.
            assert lay is not None  # dmin items exist only with an engine
            imgs = np.stack([cast(Array, it.out)[it.gap[0] : it.gap[1]] for it in group])
            lrot, lpos, legs = decode(imgs, lay, np.stack([cast(Array, it.ref_lpos) for it in group]))
            xfs = [cast(Rigid, it.xf) for it in group]
            inv = Rigid(np.stack([xf.rot for xf in xfs]), np.stack([xf.pos for xf in xfs])).inverse()
            lrot, lpos = apply(lrot, lpos, inv)
            legs = quat.mul_vec(inv.rot[:, None, None, :], legs) + inv.pos[:, None, None, :]
            lrot = quat.unroll(lrot, axis=1)
            scale = np.array([cast(Match, it.match).scale for it in group])[:, None, None, None]
            lpos, legs = lpos / scale, legs / scale  # back to the clip's size
            for k, it in enumerate(group):
                it.lrot, it.lpos, it.legs = lrot[k], lpos[k], legs[k]
                if it.cond is not None and it.cond.has_path:
                    self._guard(it, self._follow_path)

    def _follow_path(self, it: _Item) -> None:
        """The generated root onto the item's root path (model skeleton, before the IK: the
        legs then follow the root)."""
        cond, lay = cast(conditions.Conditions, it.cond), cast(Engine, self.engine).layout
        path = self._path_to_model(it, cond.path)
        if it.plan is None:
            path = path / cast(Match, it.match).scale  # decode gives the clip's size
        frames = self._model_frames(it, cond.path_frames)
        root = lay.root
        it.lpos = conditions.follow_path(cast(Array, it.lrot), cast(Array, it.lpos), np.asarray(lay.parents), root, root, frames, path, cond.weight)

    def _gate(self, items: list[_Item]) -> None:
        """service.inplace: transitions between two standing clips keep their legs still."""
        assert self.engine is not None  # dmin items need an engine
        lay = self.engine.layout
        lo, hi = lay.columns["root"]
        ctx = np.stack([cast(Array, it.ctx) for it in items]).astype(np.float64)
        b, f = ctx.shape[:2]
        weights = inplace.alpha(ctx[..., lo:hi], np.array([cast(int, it.n) for it in items]), self.model_fps)
        quats = ctx[..., slice(*lay.columns["quat"])].reshape(b, f, lay.num_joints, 4)
        low = set(inplace.lower_body(lay))
        turning = inplace.body_alpha(quats, [j for j in range(lay.num_joints) if j not in low], self.model_fps)
        for it, a, a_body in zip(items, weights, turning, strict=True):
            if min(a, a_body) < 1.0 and it.cond is None:  # keys and paths say how it moves
                assert it.keys is not None and it.lrot is not None and it.lpos is not None and it.legs is not None
                k = it.keys
                it.lrot, it.lpos, it.legs = inplace.blend(
                    it.lrot, it.lpos, it.legs, (k[0], k[1]), (k[2], k[3]), float(a), lay, float(a_body)
                )

    def _slerp(self, it: _Item) -> None:
        assert it.before is not None and it.after is not None and it.n is not None
        b, a, n = it.before.motion, it.after.motion, it.n
        if it.cond is not None:
            # Piecewise through the keys, then along the path: the Interp baseline of both.
            it.lrot, it.lpos = conditions.through_keys((b.lrot[-1], b.lpos[-1]), (a.lrot[0], a.lpos[0]), it.cond, n)
            if it.cond.has_path:
                j = self._root(it)
                carrier = next((k for k in ancestors(b.parents, j) if b.has_positions(k)), 0)
                it.lpos = conditions.follow_path(it.lrot, it.lpos, b.parents, j, carrier, it.cond.path_frames, it.cond.path, it.cond.weight)
            conditions.pin(it.lrot, it.lpos, it.cond)
            return
        lrot = np.concatenate([b.lrot[-1:], np.repeat(b.lrot[-1:], n, 0), a.lrot[:1]])[None]
        lpos = np.concatenate([b.lpos[-1:], np.repeat(b.lpos[-1:], n, 0), a.lpos[:1]])[None]
        r, p = interp(lrot, lpos, slice(1, 1 + n))
        it.lrot, it.lpos = r[0], p[0]

    def _ik(self, items: list[_Item]) -> None:
        from dmin.ik.fix import fix_legs

        assert self.engine is not None  # IK runs on dmin items, which need an engine
        lay = self.engine.layout
        c = lay.context
        parents = np.asarray(lay.parents)
        groups: dict[int, list[_Item]] = defaultdict(list)
        for it in items:
            assert it.n is not None
            groups[it.n].append(it)
        for _, group in groups.items():
            lrot = np.stack([cast(Array, it.lrot) for it in group])
            lpos = np.stack([cast(Array, it.lpos) for it in group])
            legs = np.stack([cast(Array, it.legs) for it in group])
            # The context's own leg positions let the IK keep the feet that are planted at a seam.
            gpos = np.stack([cast(Array, it.ctx_legs) for it in group])
            fixed, _ = fix_legs(lrot, lpos, parents, lay.legs, legs, gpos[:, :c], gpos[:, c:])
            for k, it in enumerate(group):
                it.lrot = fixed[k]
                it.ik_applied = True

    # ------------------------------------------------------------------ output
    def _to_clip_order(self, items: list[_Item]) -> None:
        """Generated transitions leave the model's joint order (decode, IK) for the clip's (and,
        with a plan, the model's skeleton and frame rate for the clip's); a slerp transition is
        made in the clip's order to begin with."""
        for it in items:
            assert it.match is not None and it.lrot is not None and it.lpos is not None  # dmin items
            if it.plan is not None:
                assert it.rig_ctx is not None and it.clip_n is not None  # set by _match/_run_ain
                self._guard(it, lambda it: self._rig_back(it))
            else:
                inv = it.match.inverse
                it.lrot, it.lpos = it.lrot[:, inv], it.lpos[:, inv]
            if it.error is None and it.cond is not None:
                conditions.pin(it.lrot, it.lpos, it.cond)

    @staticmethod
    def _rig_back(it: _Item) -> None:
        assert it.plan is not None and it.rig_ctx is not None and it.clip_n is not None
        assert it.lrot is not None and it.lpos is not None
        it.lrot, it.lpos = rigs.back(it.plan, it.rig_ctx, it.lrot, it.lpos, it.clip_n, it.cond)

    def _frame_lines(self, items: list[_Item]) -> None:
        """BVH frame lines of the transitions, one Euler conversion and one formatting pass per
        skeleton for the whole batch (frames are independent: the same lines as item by item)."""
        groups: dict[int, list[_Item]] = defaultdict(list)
        for it in items:
            assert it.before is not None
            if it.before.bvh is not None:
                groups[id(it.before.bvh.skeleton)].append(it)
        for group in groups.values():
            skel = cast(ParsedBVH, cast(Clip, group[0].before).bvh).skeleton
            rots = [cast(Array, it.lrot) for it in group]
            poss = [cast(Array, it.lpos) for it in group]
            lines = self.codec.frame_lines(skel, np.concatenate(rots), np.concatenate(poss))
            k = 0
            for it, r in zip(group, rots, strict=True):
                it.lines = lines[k : k + len(r)]
                k += len(r)

    def _root(self, it: _Item) -> int:
        assert it.before is not None
        if it.plan is not None:
            return int(it.plan.rig.roles["hips"])
        if it.match is not None:
            assert self.engine is not None  # a match is made only against an engine
            return int(it.match.order[self.engine.layout.root])
        return trajectory_joint(it.before.motion)

    def _rounded(self, items: list[_Item]) -> None:
        """The response arrays (rounded rotations, positions and the trajectory), one numpy
        pass per group of equal shape and skeleton (elementwise: the same as item by item)."""
        groups: dict[tuple, list[_Item]] = defaultdict(list)
        for it in items:
            assert it.before is not None and it.lrot is not None
            groups[(it.lrot.shape, id(it.before.motion.parents), self._root(it))].append(it)
        for (_, _, root), group in groups.items():
            parents = cast(Clip, group[0].before).motion.parents
            lrot = np.stack([cast(Array, it.lrot) for it in group])
            lpos = np.stack([cast(Array, it.lpos) for it in group])
            traj = np.round(joint_positions(lrot, lpos, parents, [root])[..., 0, :], _DECIMALS)
            rot, pos = np.round(lrot, _DECIMALS), np.round(lpos, _DECIMALS)
            for k, it in enumerate(group):
                it.rounded = (rot[k], pos[k], traj[k], root)

    def _response(self, it: _Item) -> InterpolateResponse:
        assert it.before is not None and it.lrot is not None and it.lpos is not None
        assert it.n is not None
        b = it.before.motion
        rot, pos, traj, root = cast(tuple[Array, Array, Array, int], it.rounded)  # set by _rounded
        bvh = self._bvh(it) if it.req.output == "bvh" else None
        # The clip form's "moving" rule: joints whose positions differ from their OFFSET.
        off = np.abs(it.lpos[:, 1:] - b.offsets[None, 1:]).max(axis=(0, 2))
        moving = [
            j + 1 for j in np.flatnonzero(off > _POSITION_TOL) if b.has_positions(cast(int, j + 1))
        ]
        # model_construct: the arrays are ours and already the right shape; validating thousands
        # of floats again (and converting them to lists) is a noticeable share of a request.
        return InterpolateResponse.model_construct(
            frames=it.clip_n if it.plan is not None and it.clip_n is not None else it.n,
            frames_source=cast(Literal["request", "ain"], it.source),
            method=it.req.method,
            fps=round(b.fps, 6),
            joints=list(b.names),
            trajectory_joint=b.names[root],
            ik_applied=it.ik_applied,
            # numpy arrays, not lists: service.jsonio writes them to JSON directly.
            transition=Transition.model_construct(
                root_positions=cast(Any, pos[:, 0]),
                rotations=cast(Any, rot),
                joint_positions={b.names[j]: cast(Any, pos[:, j]) for j in moving},
                trajectory=cast(Any, traj),
            ),
            bvh=bvh,
            timing_ms=Timing(),
        )

    def _bvh(self, it: _Item) -> str:
        """The transition (or before + transition + after) in the before clip's skeleton."""
        b, a = it.before, it.after
        assert b is not None and a is not None and it.lrot is not None and it.lpos is not None
        ctx = it.req.include_context
        if b.bvh is not None:
            skel = b.bvh.skeleton
            lines = cast(list[str], it.lines)  # set by _frame_lines
            if ctx:
                # The clips' own frame lines, verbatim: the seams reproduce the input exactly.
                if a.bvh is not None and a.bvh.skeleton.header == skel.header:
                    after = a.bvh.frame_lines()
                else:
                    full = self._whole(a, it.req.after)
                    after = self.codec.frame_lines(skel, full.lrot, full.lpos)
                lines = [*b.bvh.frame_lines(), *lines, *after]
            return self.codec.write(skel, b.motion.frame_time, lines)
        if ctx:
            bm, am = self._whole(b, it.req.before), self._whole(a, it.req.after)
            lrot = np.concatenate([bm.lrot, it.lrot, am.lrot])
            lpos = np.concatenate([bm.lpos, it.lpos, am.lpos])
        else:
            lrot, lpos = it.lrot, it.lpos
        return write_bvh(b.motion.with_frames(lrot, lpos))

    def _whole(self, clip: Clip, sent: Any) -> Motion:
        """Every frame of a clip that was parsed for its context window only (_keeps): read
        again in full, for the rare output that repeats a clip in another skeleton's layout."""
        if clip.start == 0 and clip.motion.num_frames == clip.total:
            return clip.motion
        assert isinstance(sent, BVHClip)  # the JSON clip form is always read whole
        return self.codec.read(sent.bvh, self.limits.bvh(), None).motion
