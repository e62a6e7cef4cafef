"""The whole transition, from request clips to the response: the one code path that the HTTP
routes, the batch route, ``dmin interpolate`` and ``GET /benchmark`` share.

Stages (each timed, in milliseconds): ``parse`` (clips -> Motion, checks), ``prepare`` (skeleton
match, canonical canvas), ``ain`` (gap length, when the request leaves it open), ``generator``
(one batched forward pass for all items), ``decode`` (canvas -> clip frame), ``ik`` (CCD on the
legs), ``output`` (JSON arrays and BVH text). A batch runs the models once for all its items;
an item that fails is reported on its own and does not stop the others.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from evaluation.baselines import interp
from motion import quat
from motion.bvh import write_bvh
from motion.clip import Motion
from motion.image import Window, context_image, make_window, place, read_transition
from service.clips import ClipLimits, Match, check_pair, match_skeleton, parse_clip
from service.engine import Engine
from service.errors import APIError
from service.schemas import InterpolateRequest, InterpolateResponse, LengthResponse, Timing, Transition

log = logging.getLogger(__name__)

Array = np.ndarray

# JSON output precision: 1e-6 is far below what a joint angle or a centimetre needs, and
# shorter numbers make a smaller, faster response.
_DECIMALS = 6


@dataclass
class _Item:
    req: InterpolateRequest
    t0: float
    timing: dict[str, float] = field(default_factory=dict)
    before: Motion | None = None
    after: Motion | None = None
    match: Match | None = None
    n: int | None = None
    source: str = "request"
    window: Window | None = None
    ctx: Array | None = None  # AIN input (2C, D)
    n_before_ctx: int = 0
    lrot: Array | None = None  # transition, clip joint order
    lpos: Array | None = None
    ik_applied: bool = False
    error: APIError | None = None


def _ms(t: float) -> float:
    return round(1000.0 * (time.perf_counter() - t), 3)


def _pad_context(lrot: Array, lpos: Array, c: int, at_start: bool) -> tuple[Array, Array]:
    """Repeat the edge frame of a clip shorter than the model's context (documented)."""
    k = c - len(lrot)
    if k <= 0:
        return lrot, lpos
    if at_start:
        return (np.concatenate([np.repeat(lrot[:1], k, 0), lrot]), np.concatenate([np.repeat(lpos[:1], k, 0), lpos]))
    return (np.concatenate([lrot, np.repeat(lrot[-1:], k, 0)]), np.concatenate([lpos, np.repeat(lpos[-1:], k, 0)]))


def trajectory_joint(m: Motion) -> int:
    """The first joint whose position channels move (design.md's ``root``), else joint 0."""
    if m.num_frames > 1:
        moving = np.ptp(m.lpos, axis=0).max(axis=-1) > 1e-6
        hits = np.flatnonzero(moving)
        if len(hits):
            return int(hits[0])
    return 0


def _world_positions(lrot: Array, lpos: Array, parents: Array, j: int) -> Array:
    """World position of joint j over frames, through its ancestor chain only."""
    chain = []
    k = j
    while k >= 0:
        chain.append(k)
        k = int(parents[k])
    chain.reverse()
    pos = lpos[:, chain[0]]
    rot = lrot[:, chain[0]]
    for k in chain[1:]:
        pos = pos + quat.mul_vec(rot, lpos[:, k])
        rot = quat.mul(rot, lrot[:, k])
    return pos


class Pipeline:
    """Runs transitions with one :class:`Engine` (None: only method 'slerp' with frames given)."""

    def __init__(self, engine: Engine | None, limits: ClipLimits | None = None, max_gap: int | None = None,
                 on_stage: Any = None) -> None:
        self.engine = engine
        self.limits = limits or ClipLimits()
        model_max = engine.max_gap if engine is not None else 90
        self.max_gap = min(max_gap or model_max, model_max)
        self.on_stage = on_stage  # callable(stage, seconds) for the metrics

    # ------------------------------------------------------------------ public
    def interpolate(self, req: InterpolateRequest) -> InterpolateResponse:
        out = self.interpolate_batch([req])[0]
        if isinstance(out, APIError):
            raise out
        return out

    def interpolate_batch(self, reqs: list[InterpolateRequest]) -> list[InterpolateResponse | APIError]:
        t_batch = time.perf_counter()
        items = [_Item(r, t_batch) for r in reqs]
        for it in items:
            self._guard(it, self._parse)
        for it in items:
            self._guard(it, self._prepare)
        self._run_ain(items)
        self._run_generator(items)
        for it in items:
            self._guard(it, self._finish)
        out: list[InterpolateResponse | APIError] = []
        for it in items:
            if it.error is not None:
                out.append(it.error)
                continue
            t = time.perf_counter()
            try:
                resp = self._response(it)
            except APIError as exc:
                out.append(exc)
                continue
            it.timing["output"] = it.timing.get("output", 0.0) + _ms(t)
            resp.timing_ms.total = _ms(it.t0)
            resp.timing_ms.output = it.timing["output"]  # type: ignore[attr-defined]
            out.append(resp)
            if self.on_stage is not None:
                for stage, v in it.timing.items():
                    self.on_stage(stage, v / 1000.0)
        return out

    def predict_length(self, before: Any, after: Any, joint_map: dict[str, str] | None = None) -> LengthResponse:
        if self.engine is None:
            raise APIError(503, "model_unavailable", "no model is loaded")
        req = InterpolateRequest(before=before, after=after, joint_map=joint_map)
        it = _Item(req, time.perf_counter())
        self._parse(it)
        self._prepare(it, need_window=True)
        probs = self.engine.predict(it.ctx[None])[0]
        classes = self.engine.classes
        k = int(np.argmax(probs))
        return LengthResponse(frames=self._clamp(classes[k]), classes=classes, probabilities=[float(p) for p in probs])

    # ------------------------------------------------------------------ stages
    def _guard(self, it: _Item, fn: Any) -> None:
        if it.error is not None:
            return
        try:
            fn(it)
        except APIError as exc:
            it.error = exc

    def _stage(self, it: _Item, name: str, t: float) -> None:
        it.timing[name] = it.timing.get(name, 0.0) + _ms(t)

    def _parse(self, it: _Item) -> None:
        t = time.perf_counter()
        req = it.req
        it.before = parse_clip(req.before, "before", self.limits)
        it.after = parse_clip(req.after, "after", self.limits)
        check_pair(it.before, it.after)
        if req.frames is not None and req.frames > self.max_gap:
            raise APIError(422, "gap_too_long", f"frames={req.frames} is more than the maximum gap of {self.max_gap}",
                           {"frames": req.frames, "max": self.max_gap})
        self._stage(it, "parse", t)

    def _model_compatible(self, it: _Item) -> tuple[Match | None, APIError | None]:
        assert self.engine is not None
        try:
            match = match_skeleton(it.before, self.engine.layout, it.req.joint_map)
        except APIError as exc:
            return None, exc
        if not np.isclose(it.before.fps, self.engine.fps, rtol=1e-3):
            return None, APIError(
                422, "unsupported_frame_rate",
                f"the clips are {it.before.fps:.4g} fps but the model was trained at {self.engine.fps:.4g} fps; "
                "resample them first (or use method 'slerp')",
                {"fps": it.before.fps, "model_fps": self.engine.fps})
        return match, None

    def _prepare(self, it: _Item, need_window: bool = False) -> None:
        t = time.perf_counter()
        req = it.req
        dmin = req.method == "dmin"
        if dmin or req.frames is None or need_window:
            if self.engine is None:
                raise APIError(503, "model_unavailable", "no model is loaded; only method 'slerp' with frames works")
            match, err = self._model_compatible(it)
            if err is not None:
                if dmin or need_window:
                    raise err
                raise APIError(422, "frames_required",
                               "frames is required for method 'slerp' on a clip the AIN cannot read: " + err.message,
                               {"reason": err.code, **(err.details or {})})
            it.match = match
            self._window(it)
        if req.frames is not None:
            it.n, it.source = req.frames, "request"
        self._stage(it, "prepare", t)

    def _window(self, it: _Item) -> None:
        assert self.engine is not None and it.match is not None
        lay = self.engine.layout
        c = lay.context
        o, s = it.match.order, it.match.scale
        b, a = it.before, it.after
        b_r, b_p = _pad_context(b.lrot[-c:, o], b.lpos[-c:, o] * s, c, at_start=True)
        a_r, a_p = _pad_context(a.lrot[:c, o], a.lpos[:c, o] * s, c, at_start=False)
        # n only places the gap; the context rows (and so the AIN input) do not depend on it.
        n = it.req.frames or 1
        it.window = make_window(b_r, b_p, a_r, a_p, n, lay)
        it.ctx = context_image(it.window, lay)
        it.n_before_ctx = len(b_r)

    def _clamp(self, n: int) -> int:
        return int(min(max(n, 1), self.max_gap))

    def _run_ain(self, items: list[_Item]) -> None:
        todo = [it for it in items if it.error is None and it.n is None]
        if not todo:
            return
        assert self.engine is not None
        t = time.perf_counter()
        probs = self.engine.predict(np.stack([it.ctx for it in todo]))
        k = np.argmax(probs, axis=1)
        ms = _ms(t)
        for it, kk in zip(todo, k, strict=True):
            it.n, it.source = self._clamp(self.engine.classes[int(kk)]), "ain"
            it.timing["ain"] = ms

    def _run_generator(self, items: list[_Item]) -> None:
        todo = [it for it in items if it.error is None and it.req.method == "dmin"]
        if not todo:
            return
        assert self.engine is not None
        lay = self.engine.layout
        for it in todo:
            w = it.window
            if w.gap[1] - w.gap[0] != it.n:
                ctx = it.ctx
                canvas, mask, gap = place(ctx[: it.n_before_ctx], ctx[it.n_before_ctx :], it.n, lay.canvas)
                it.window = Window(canvas, mask, gap, w.xf, w.ref_lpos)
        t = time.perf_counter()
        out = self.engine.generate(np.stack([it.window.canvas for it in todo]), np.stack([it.window.mask for it in todo]))
        ms = _ms(t)
        for it, o in zip(todo, out, strict=True):
            it.timing["generator"] = ms
            it.ctx = o  # reuse the slot: the output canvas, read in _finish

    def _finish(self, it: _Item) -> None:
        if it.req.method == "slerp":
            self._slerp(it)
            return
        t = time.perf_counter()
        lay = self.engine.layout
        lrot, lpos, legs = read_transition(it.window, it.ctx, lay)
        s = it.match.scale
        if s != 1.0:
            lpos, legs = lpos / s, legs / s
        self._stage(it, "decode", t)
        if it.req.ik:
            t = time.perf_counter()
            lrot = fix_legs_model_order(lrot, lpos, legs, lay)
            it.ik_applied = True
            self._stage(it, "ik", t)
        inv = it.match.inverse
        # Joints keep their own lpos (bone lengths) from the clip; only the chain down to the
        # trajectory joint moves, and decode put it in the clip's frame and scale above.
        it.lrot, it.lpos = lrot[:, inv], lpos[:, inv]

    def _slerp(self, it: _Item) -> None:
        t = time.perf_counter()
        b, a, n = it.before, it.after, it.n
        lrot = np.concatenate([b.lrot[-1:], np.repeat(b.lrot[-1:], n, 0), a.lrot[:1]])[None]
        lpos = np.concatenate([b.lpos[-1:], np.repeat(b.lpos[-1:], n, 0), a.lpos[:1]])[None]
        r, p = interp(lrot, lpos, slice(1, 1 + n))
        it.lrot, it.lpos = r[0], p[0]
        self._stage(it, "decode", t)

    # ------------------------------------------------------------------ output
    def _response(self, it: _Item) -> InterpolateResponse:
        b = it.before
        root = trajectory_joint(b) if it.match is None else int(it.match.order[self.engine.layout.root])
        root_pos = _world_positions(it.lrot, it.lpos, b.parents, root)
        bvh = None
        if it.req.output == "bvh":
            if it.req.include_context:
                lrot = np.concatenate([b.lrot, it.lrot, it.after.lrot])
                lpos = np.concatenate([b.lpos, it.lpos, it.after.lpos])
            else:
                lrot, lpos = it.lrot, it.lpos
            bvh = write_bvh(b.with_frames(lrot, lpos))
        rot = np.round(it.lrot, _DECIMALS)
        timing = Timing(**{k: round(v, 3) for k, v in it.timing.items()})
        return InterpolateResponse(
            frames=it.n,
            frames_source=it.source,
            method=it.req.method,
            fps=round(b.fps, 6),
            joints=list(b.names),
            root_joint=b.names[root],
            ik_applied=it.ik_applied,
            transition=Transition(root_positions=np.round(root_pos, _DECIMALS).tolist(), rotations=rot.tolist()),
            bvh=bvh,
            timing_ms=timing,
        )


def fix_legs_model_order(lrot: Array, lpos: Array, legs: Array, layout: Any) -> Array:
    """CCD IK on both legs towards the generator's predicted leg-joint positions.

    lrot (n, J, 4), lpos (n, J, 3) in the model's joint order and the clip's frame; legs (n, 8, 3)
    world targets of ``layout.leg_joints``. Returns the corrected lrot.
    """
    from ik.fix import fix_legs

    return fix_legs(lrot, lpos, np.asarray(layout.parents), layout.legs, legs)
