"""The whole transition, from request clips to the answer: the one code path that the HTTP
routes, the micro-batcher, ``dmin interpolate`` and ``GET /benchmark`` share.

Stages, each timed in milliseconds (service.runner): ``parse`` (clips -> checked clips,
service.intake), ``prepare`` (skeleton match and the canonical context windows, batched,
service.prepare), ``ain`` (gap length, when the request leaves it open), ``generator`` (one
forward pass for all items), ``decode`` (canvas -> clip frame, service.transition), ``ik`` (CCD
on the legs), ``check`` (service.selfcheck: the stretches inside long clips, made beside the
items in the same stages, and the choice between the generator and the interpolation),
``output`` (the answer's arrays and BVH text, service.respond). The numpy stages
run on the whole batch at once, grouped where shapes must agree: the per-call overhead of numpy
on small arrays, not arithmetic, is what a single transition costs, so batching concurrent
requests is what buys throughput. Results are those of :func:`motion.image.make_window` and
:func:`motion.image.read_transition` per item (tested); an item that fails is reported on its
own and does not stop the others.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field, replace
from typing import Any, TypeAlias

import numpy as np
from dmin.motion.canonical import Rigid
from dmin.motion.fk_levels import joint_positions
from dmin.motion.image import CONTEXT, MAX_GAP, Layout
from dmin.motion.interp import hermite
from dmin.service import conditions, inplace, rigs, selfcheck
from dmin.service.bvhcodec import BVHCodec
from dmin.service.clips import BatchLedger, ClipLimits
from dmin.service.engine import Engine
from dmin.service.errors import APIError
from dmin.service.intake import Clip, ClipKey, Intake, Parsed, Submitted
from dmin.service.prepare import Fitted, Prepare, Sized
from dmin.service.respond import Answer, Made, Respond, timing
from dmin.service.runner import InternalError, Job, NonFiniteOutput, add_time, each, fail, stage
from dmin.service.schemas import InterpolateRequest, LengthResponse
from dmin.service.transition import (
    decode_batch,
    fix_legs,
    gate_weights,
    group_by,
    slerp,
    slerp_conditioned,
    trajectory_joint,
)

log = logging.getLogger(__name__)

Array = np.ndarray
Result: TypeAlias = Answer | APIError | InternalError

# Explicit batches of PIPELINE_MIN items or more run as a pipeline of chunks (Pipeline._chunks):
# a small first chunk, so that the first forward pass starts early, then chunks of about
# PIPELINE_CHUNK. Every chunk pays the numpy calls' fixed cost, so a few chunks beat both one
# batch and many small ones (docs/benchmarks.md, "Measurements behind the current code").
PIPELINE_MIN = 16
PIPELINE_CHUNK = 13


@dataclass(eq=False)
class Decoded(Made):
    """A generated transition, in the model's joint order until :meth:`Pipeline._to_clip`, with
    the generator's leg positions (n, 8, 3) (clip size), the IK's targets."""

    legs: Array = field(kw_only=True)
    # The share of the generator's own legs (service.inplace: below 1 for a still pair), which
    # is the share of the IK's change that the answer takes.
    leg_weight: float = field(default=1.0, kw_only=True)


Generated: TypeAlias = dict[int, tuple[Array, tuple[int, int]]]  # id(Sized) -> canvas output (T, D), gap rows
Checks: TypeAlias = dict[int, list[selfcheck.Check]]  # id(Sized) of a checked transition -> its stretches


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
        self_check: bool = True,
    ) -> None:
        self.engine = engine
        self.limits = limits or ClipLimits()
        model_max = engine.max_gap if engine is not None else MAX_GAP
        self.max_gap = min(max_gap or model_max, model_max)
        self.on_stage = on_stage  # callable(stage, seconds) for the metrics
        self.codec = codec or BVHCodec()
        self.context = engine.layout.context if engine is not None else CONTEXT
        self.model_fps = engine.fps if engine is not None else rigs.DEFAULT_FPS
        self.inplace = inplace  # service.inplace: standing pairs keep their legs still
        self.self_check = self_check  # service.selfcheck: requests may ask for it (the default)
        self.intake = Intake(self.codec, self.limits, self.context, self.model_fps, self.max_gap, self_check and engine is not None)
        self.prep = Prepare(engine, self.max_gap) if engine is not None else None
        self.respond = Respond(self.codec, self.intake)

    # ------------------------------------------------------------------ public
    def interpolate(self, req: InterpolateRequest) -> Answer:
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
        on_result: Callable[[int, Result], None] | None = None,
    ) -> list[Result]:
        """One result per request: the answer, an APIError (client mistake) or an
        InternalError (a fault, logged here). ``t0s``: when each request arrived (for its
        total; default now). ``batch_request``: the items of one /interpolate/batch body, not
        separate requests micro-batched together: items that send the same clip text parse it
        once (a tool that builds transitions between the clips of a library sends each clip many
        times), and the forward pass may use every core (:meth:`Engine.generate`).
        ``on_result(k, result)``: called in this thread as soon as item k is done (a long batch
        finishes in chunks: the caller's own work on a result, such as serialising it, then
        overlaps the next chunk's forward pass)."""
        now = time.perf_counter()
        items = [Submitted(Job(k, now if t0s is None else t0s[k]), r) for k, r in enumerate(reqs)]
        memo: dict[ClipKey, Clip | APIError] | None = {} if batch_request else None
        work = self.limits.work
        ledger = BatchLedger(work) if batch_request and work is not None else None
        results: list[Result] = [InternalError(RuntimeError("no result"))] * len(items)  # by index
        chunks = self._chunks(items) if batch_request else [items]
        if len(chunks) == 1:
            sized, checks = self._front(items, memo, ledger)
            generated = self._generate(sized + _checked(checks), batch_request)
            self._back(items, sized, checks, generated, results, on_result)
        else:
            # A long batch as a pipeline of chunks: while onnxruntime runs one chunk's forward
            # pass in the engine's background thread (it releases the GIL), this thread parses
            # and prepares the next chunk and finishes the previous one.
            running: tuple[list[Submitted], list[Sized], Checks, Any] | None = None  # chunk, its items, forward pass
            for chunk in chunks:
                sized, checks = self._front(chunk, memo, ledger)
                started = self._submit(sized + _checked(checks))
                if running is not None:
                    self._back(running[0], running[1], running[2], self._collect(running[3]), results, on_result)
                running = (chunk, sized, checks, started)
            if running is not None:
                self._back(running[0], running[1], running[2], self._collect(running[3]), results, on_result)
        return results

    def predict_length(
        self, before: Any, after: Any, joint_map: dict[str, str] | None = None, up: str = "auto"
    ) -> LengthResponse:
        if self.engine is None or self.prep is None:
            raise APIError(503, "model_unavailable", "no model is loaded")
        job = Job(0, time.perf_counter())
        req = InterpolateRequest(before=before, after=after, joint_map=joint_map, up=up)
        fitted = self.fit([Submitted(job, req)])
        if job.error is not None:
            raise job.error
        f = fitted[0]
        probs = self.engine.predict(f.window.image[None])[0]
        _, frames = self.prep.ain_length(f, probs)
        classes = self.engine.classes
        if f.rig is not None:  # the AIN counts the model's frames; the client counts its own
            fps = f.parsed.before.motion.fps
            classes = [rigs.clip_frames(n, fps, self.model_fps) for n in classes]
        return LengthResponse(frames=frames, classes=classes, probabilities=[float(p) for p in probs])

    def fit(self, items: list[Submitted]) -> list[Fitted]:
        """Parse and prepare ``items`` as the model reads them (an item that fails has its
        job's error)."""
        return stage("prepare", stage("parse", items, lambda todo: self.intake.parse(todo, None)), self._fit)

    # ------------------------------------------------------------------ stages
    def _chunks(self, items: list[Submitted]) -> list[list[Submitted]]:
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
        self, items: list[Submitted], memo: dict[ClipKey, Clip | APIError] | None, ledger: BatchLedger | None
    ) -> tuple[list[Sized], Checks]:
        """Everything before the generator: parse, the context windows, the gap lengths, the
        self-check's stretches."""
        parsed = stage("parse", items, lambda todo: self.intake.parse(todo, memo, ledger))
        fits = {id(f.parsed): f for f in stage("prepare", [p for p in parsed if p.needs_window], self._fit)}
        sized: list[Sized] = []
        for p in parsed:
            f = fits.get(id(p))
            if p.job.error is not None or p.req.frames is None:
                continue
            if f is None or self.prep is None:  # slerp with frames given: the model never reads it
                sized.append(Sized(p, None, p.req.frames, p.req.frames, "request"))
            else:
                sized.append(self.prep.requested(p, f, p.req.frames))
        if self.prep is not None:
            sized += stage("ain", [f for f in fits.values() if f.parsed.req.frames is None], self.prep.ain)
        sized.sort(key=lambda s: s.job.index)
        return sized, self._checks(sized)

    def _checks(self, sized: list[Sized]) -> Checks:
        """service.selfcheck: the stretches of the items that ask for it and whose clips are
        long enough, fitted and sized as their own requests (a stretch that fails leaves its item
        unchecked)."""
        todo = [
            s for s in sized
            if self.self_check and s.job.error is None and _generates(s) and s.parsed.req.self_check and s.parsed.cond is None
        ]  # fmt: skip
        if not todo or self.prep is None:
            return {}
        t = time.perf_counter()
        found: list[tuple[Sized, list[selfcheck.Stretch]]] = []
        for s in todo:
            p = s.parsed
            try:
                ctx = self.intake.context_frames(p.before.motion.fps)
                k = selfcheck.needed(ctx, s.clip_n)
                b = self.intake.extend(p.before, p.req.before, "before", k) if p.before.total >= k else p.before
                a = self.intake.extend(p.after, p.req.after, "after", k) if p.after.total >= k else p.after
                st = selfcheck.stretches(b, a, ctx, s.clip_n)
            except Exception:  # the item goes unchecked, not failed
                log.exception("self-check stretches of item %d", s.job.index)
                continue
            if st:
                found.append((s, st))
        # A stretch is its own request: the item's options, its length, a plain JSON answer.
        reqs = [s.parsed.req.model_copy(update={"frames": s.clip_n, "output": "json", "include_context": False}) for s, _ in found]
        parsed = [Parsed(Job(-1, t), r, x.before, x.after, None) for r, (_, st) in zip(reqs, found, strict=True) for x in st]
        fits = self._fit(parsed) if parsed else []
        out: Checks = {}
        k = 0
        for s, st in found:
            got = fits[k : k + len(st)]
            k += len(st)
            if all(isinstance(f, Fitted) for f in got):
                out[id(s)] = [
                    selfcheck.Check(x, self.prep.requested(f.parsed, f, s.clip_n))
                    for x, f in zip(st, got, strict=True) if isinstance(f, Fitted)
                ]  # fmt: skip
            else:
                log.debug("self-check of item %d not fitted: %r", s.job.index, got)
        ms = 1000.0 * (time.perf_counter() - t)
        for s in todo:
            add_time(s.job, "check", ms)
        return out

    def _fit(self, items: list[Parsed]) -> list[Fitted | Exception]:
        if self.prep is None:
            return [
                APIError(503, "model_unavailable", "no model is loaded; only method 'slerp' with frames works")
                for _ in items
            ]
        return self.prep.fit(items)

    def _generate(self, sized: list[Sized], split: bool) -> Generated:
        """One forward pass for the generated items, in this thread."""
        todo = [s for s in sized if _generates(s)]
        return {id(s): (o, gap) for s, o, gap in stage("generator", todo, lambda t: self._run_generator(t, split))}

    def _run_generator(self, todo: list[Sized], split: bool) -> list[tuple[Sized, Array, tuple[int, int]] | Exception]:
        assert self.engine is not None and self.prep is not None  # generated items are fitted
        canvas, mask, gaps = self.prep.canvases(todo)
        return _outputs(todo, self.engine.generate(canvas, mask, split=split), gaps)

    def _submit(self, sized: list[Sized]) -> tuple[list[Sized], list[tuple[int, int]], Future] | None:
        """Start the forward pass of the generated items in the engine's background thread."""
        todo = [s for s in sized if s.job.error is None and _generates(s)]
        if not todo:
            return None
        assert self.engine is not None and self.prep is not None  # _chunks pipelines only with an engine
        try:
            canvas, mask, gaps = self.prep.canvases(todo)
        except Exception as exc:  # fails these items only
            for s in todo:
                fail(s.job, exc)
            return None
        return todo, gaps, self.engine.submit(canvas, mask)

    def _collect(self, started: tuple[list[Sized], list[tuple[int, int]], Future] | None) -> Generated:
        """Wait for a forward pass started by :meth:`_submit` and take its output."""
        if started is None:
            return {}
        todo, gaps, future = started
        try:
            out, seconds = future.result()
            done = _outputs(todo, out, gaps)
        except Exception as exc:  # a failed forward pass fails its items only
            for s in todo:
                if s.job.error is None:
                    fail(s.job, exc)
            return {}
        generated: Generated = {}
        for s, d in zip(todo, done, strict=True):
            s.job.timing["generator"] = round(1000.0 * seconds, 3)
            if isinstance(d, Exception):
                fail(s.job, d)
            else:
                generated[id(s)] = (d[1], d[2])
        return generated

    def _back(
        self,
        items: list[Submitted],
        sized: list[Sized],
        checks: Checks,
        generated: Generated,
        results: list[Result],
        on_result: Callable[[int, Result], None] | None,
    ) -> None:
        """Everything after the generator, up to each item's answer (or error), into
        ``results`` at the item's index."""
        made: list[Made] = stage("decode", [s for s in sized if not _generates(s)], each(self._slerp))
        stretches = _checked(checks)
        decoded = stage("decode", [s for s in sized + stretches if _generates(s)], lambda todo: self._decode(todo, generated))
        stage("decode", [d for d in decoded if d.sized.parsed.cond is not None and d.sized.parsed.cond.has_path], each(self._follow_path))
        if self.inplace:
            stage("decode", decoded, self._gate)
        stage("ik", [d for d in decoded if d.sized.parsed.req.ik], self._ik)
        bases = self._bases(decoded, checks)
        stage("output", decoded + list(bases.values()), each(self._to_clip))
        of_stretch = {id(s) for s in stretches}
        kept = [d for d in decoded if id(d.sized) not in of_stretch]
        if checks:
            by_sized = {id(d.sized): d for d in decoded if id(d.sized) in of_stretch}
            kept = stage("check", kept, lambda todo: [self._choose(d, checks.get(id(d.sized)), by_sized, bases) for d in todo])
        done = sorted([*made, *kept], key=lambda m: m.job.index)
        answers = dict(stage("output", done, self._answers))
        for it in items:
            job = it.job
            out: Result
            if job.error is not None:
                out = job.error
            else:
                out = answers[job.index]
                out.timing_ms = timing(job.timing, round(1000.0 * (time.perf_counter() - job.t0), 3))
                if self.on_stage is not None:
                    for name, v in job.timing.items():
                        self.on_stage(name, v / 1000.0)
            results[job.index] = out
            if on_result is not None:
                try:
                    on_result(job.index, out)
                except Exception:  # the caller's hook; the result stands
                    log.exception("on_result failed for item %d", job.index)

    def _answers(self, items: list[Made]) -> list[tuple[int, Answer] | Exception]:
        """(job index, answer) of each item (service.respond)."""
        got = self.respond.answers(items, self._root)
        return [a if isinstance(a, Exception) else (m.job.index, a) for m, a in zip(items, got, strict=True)]

    # ------------------------------------------------------------------ decode, IK
    def _decode(self, items: list[Sized], generated: Generated) -> list[Decoded | Exception]:
        """The generator's outputs as transitions, one pass per gap length."""
        assert self.engine is not None  # generated items need an engine
        got: dict[int, Decoded | Exception] = {}
        for group in group_by(items, lambda s: s.n).values():
            try:
                fits = [s.model for s in group]
                imgs = np.stack([o[a:b] for o, (a, b) in (generated[id(s)] for s in group)])
                xf = Rigid(np.stack([f.window.xf.rot for f in fits]), np.stack([f.window.xf.pos for f in fits]))
                ref = np.stack([f.window.ref_lpos for f in fits])
                lrot, lpos, legs = decode_batch(imgs, self.engine.layout, ref, xf, np.array([f.match.scale for f in fits]))
            except Exception as exc:  # fails this group only
                got.update((id(s), exc) for s in group)
                continue
            got.update((id(s), Decoded(s, lrot[k], lpos[k], legs=legs[k])) for k, s in enumerate(group))
        return [got[id(s)] for s in items]

    def _bases(self, decoded: list[Decoded], checks: Checks) -> dict[int, Decoded]:
        """The generator's base between the keys (service.inplace's target, no IK), by id of
        the Sized, for the checked still pairs (``leg_weight`` below 1 after ``_gate``) and
        their stretches: the self-check's third candidate there."""
        if not checks or self.engine is None:
            return {}
        still = [d for d in decoded if d.leg_weight < 1.0 and id(d.sized) in checks]
        want = [d.sized for d in still] + [c.sized for d in still for c in checks[id(d.sized)]]
        of = {id(d.sized): d for d in decoded}
        out: dict[int, Decoded] = {}
        for s in want:
            d = of.get(id(s))
            if d is None:  # a stretch that failed
                continue
            lrot, lpos = hermite(s.model.window.edges, s.n, self.engine.tangent_frames)
            out[id(s)] = Decoded(s, lrot, lpos, legs=d.legs, leg_weight=0.0)
        return out

    def _choose(
        self, d: Decoded, checks: list[selfcheck.Check] | None, by_sized: dict[int, Decoded], bases: dict[int, Decoded]
    ) -> Made:
        """service.selfcheck: ``d`` as it is, the interpolation or (a still pair) the base,
        whichever did best on the item's stretches (``d`` unchecked where a stretch failed)."""
        if not checks or any(id(c.sized) not in by_sized for c in checks):
            return d
        joints = selfcheck.body_joints(d.sized.model)
        base = bases.get(id(d.sized))  # with it, every stretch's: _bases makes both for a still pair
        errs = []
        for c in checks:
            got, lerp = by_sized[id(c.sized)], self._slerp(_in_clip_frames(c.sized))
            cands = [(got.lrot, got.lpos), (lerp.lrot, lerp.lpos)]
            if base is not None:
                b = bases[id(c.sized)]
                cands.append((b.lrot, b.lpos))
            errs.append(selfcheck.errors(cands, c.stretch.truth, joints))
        v = selfcheck.verdict(
            [float(e[0]) for e in errs], [float(e[1]) for e in errs], [float(e[2]) for e in errs] if base is not None else None
        )
        out: Made = d
        if v.method == "slerp":
            out = self._slerp(_in_clip_frames(d.sized))
        elif v.method == "base" and base is not None:
            out = base
        out.check = v
        return out

    def _slerp(self, s: Sized) -> Made:
        b, a, cond = s.parsed.before.motion, s.parsed.after.motion, s.parsed.cond
        if cond is not None:
            lrot, lpos = slerp_conditioned(b, a, cond, s.n, self._root(s))
        else:
            lrot, lpos = slerp((b.lrot[-1], b.lpos[-1]), (a.lrot[0], a.lpos[0]), s.n)
        return Made(s, lrot, lpos)

    def _follow_path(self, d: Decoded) -> Decoded:
        """The generated root onto the item's root path (model skeleton, before the IK: the
        legs then follow the root)."""
        assert self.engine is not None and d.sized.parsed.cond is not None  # a generated item with a path
        s, cond, lay = d.sized, d.sized.parsed.cond, self.engine.layout
        path = s.path_to_model(cond.path)
        if s.model.rig is None:
            path = path / s.model.match.scale  # decode gives the clip's size
        d.lpos = conditions.follow_path(
            d.lrot, d.lpos, np.asarray(lay.parents), lay.root, lay.root, s.rows(cond.path_frames), path, cond.weight
        )
        return d

    def _gate(self, items: list[Decoded]) -> list[Decoded]:
        """service.inplace: transitions between two standing clips keep their legs still."""
        assert self.engine is not None  # generated items need an engine
        lay = self.engine.layout
        ctx = np.stack([d.sized.model.window.image for d in items])
        weights, turning = gate_weights(ctx, np.array([d.sized.n for d in items]), lay, self.model_fps)
        for d, a, a_body in zip(items, weights, turning, strict=True):
            if min(a, a_body) < 1.0 and d.sized.parsed.cond is None:  # keys and paths say how it moves
                d.lrot, d.lpos, d.legs = inplace.blend(
                    d.lrot, d.lpos, d.legs, d.sized.model.window.edges, float(a), lay, float(a_body), self.engine.tangent_frames
                )
                d.leg_weight = float(min(a, a_body))
        return items

    def _ik(self, items: list[Decoded]) -> list[Decoded]:
        """CCD on the legs, its change taken by each item's ``leg_weight``: the legs of a still
        pair follow the base between the key poses (``_gate``), which keeps planted feet where
        the keys have them, and the IK's pinning to the context's feet would move them
        (docs/benchmarks.md, "Foreign rigs")."""
        assert self.engine is not None  # IK runs on generated items, which need an engine
        lay = self.engine.layout
        for group in group_by([d for d in items if d.leg_weight > 0.0], lambda d: d.sized.n).values():
            legs = [_ik_view(d, lay) for d in group]
            fixed = fix_legs(
                np.stack([d.lrot for d in group]),
                np.stack([v[0] for v in legs]),
                np.stack([v[1] for v in legs]),
                np.stack([v[2] for v in legs]),
                lay,
            )
            for k, d in enumerate(group):
                d.lrot = inplace.partial(d.lrot, fixed[k], d.leg_weight)
                d.ik_applied = True
        return items

    def _to_clip(self, d: Decoded) -> Decoded:
        """A generated transition leaves the model's joint order (decode, IK) for the clip's
        (and, when converted, the model's skeleton and frame rate for the clip's)."""
        s = d.sized
        f, cond = s.model, s.parsed.cond
        if f.rig is not None:
            d.lrot, d.lpos = rigs.back(f.rig.plan, f.rig.ctx, d.lrot, d.lpos, s.clip_n, cond)
        else:
            inv = f.match.inverse
            d.lrot, d.lpos = d.lrot[:, inv], d.lpos[:, inv]
        if cond is not None:
            conditions.pin(d.lrot, d.lpos, cond)
        return d

    def _root(self, s: Sized) -> int:
        """The trajectory joint: the model's root as the clip plays it, else the first joint
        whose positions move."""
        if s.fit is not None and s.fit.rig is not None:
            return int(s.fit.rig.plan.rig.roles["hips"])
        if s.fit is not None and self.engine is not None:
            return int(s.fit.match.order[self.engine.layout.root])
        return trajectory_joint(s.parsed.before.motion)


def _ik_view(d: Decoded, layout: Layout) -> tuple[Array, Array, Array]:
    """What the leg solve of ``d`` sees: its local positions (n, J, 3), the targets (n, 8, 3)
    and the context's leg positions (2C, 8, 3). A converted clip's legs have the client's
    proportions (``Retarget.proportions`` at the key frame, only for items the IK runs on), not
    the model's: a foot held still on the model's skeleton would slide on the client's, whose
    rotations are the same. The generator's targets move with them (by the difference the
    proportions make to the generated pose)."""
    rig = d.sized.model.rig
    if rig is None or rig.ctx.retarget is None:
        return d.lpos, d.legs, d.sized.model.window.legs
    parents, joints = list(layout.parents), list(layout.leg_joints)
    off = rig.ctx.retarget.proportions(*rig.ctx.key0)

    def with_bones(lpos: Array) -> Array:  # the frames' root positions, the client's bones
        out = np.broadcast_to(off, lpos.shape).copy()
        out[:, layout.root] = lpos[:, layout.root]
        return out

    lpos = with_bones(d.lpos)
    two = (2, *d.lrot.shape)
    both = joint_positions(np.broadcast_to(d.lrot, two), np.stack([lpos, d.lpos]), parents, joints)  # (2, n, 8, 3)
    return lpos, d.legs + (both[0] - both[1]), joint_positions(rig.ctx.lrot, with_bones(rig.ctx.lpos), parents, joints)


def _generates(s: Sized) -> bool:
    return s.parsed.req.method == "dmin"


def _checked(checks: Checks) -> list[Sized]:
    """The self-check's stretches, as transitions to make."""
    return [c.sized for cs in checks.values() for c in cs]


def _in_clip_frames(s: Sized) -> Sized:
    """A generated transition's item as the interpolation makes it: in the clip's frames."""
    return replace(s, n=s.clip_n)


def _outputs(
    items: list[Sized], out: Array, gaps: list[tuple[int, int]]
) -> list[tuple[Sized, Array, tuple[int, int]] | Exception]:
    """The generator's canvases (B, T, D), one per item: one item's NaN fails that item, not its
    batch."""
    return [
        (s, o, gap) if np.isfinite(o).all() else NonFiniteOutput("the generator returned non-finite values")
        for s, o, gap in zip(items, out, gaps, strict=True)
    ]
