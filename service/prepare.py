"""Checked clips -> the model's arrays: skeleton and frame-rate matching, the canonical context
windows (batched), the gap length (request or AIN) and the generator's canvases with any inner
keys and root path."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from dmin.motion import quat
from dmin.motion.canonical import Rigid
from dmin.motion.image import add_keys, add_root_path, place
from dmin.service import conditions, rigs
from dmin.service.clips import Match
from dmin.service.engine import Engine
from dmin.service.errors import APIError
from dmin.service.intake import Parsed
from dmin.service.runner import Job, NonFiniteOutput
from dmin.service.transition import context_pose
from dmin.service.window import context_images, encode_rows

Array = np.ndarray

# The farthest the root may travel from key to key, in the model's units (centimetres on the
# Bandai skeleton): 50 m, more than a sprint covers in the longest gap (3 s).
MAX_TRAVEL = 5000.0


@dataclass(frozen=True)
class Converted:
    """A clip whose rig or frame rate the model does not share: converted on the way in and out
    (service.rigs)."""

    plan: rigs.RigPlan
    ctx: rigs.Context


@dataclass(eq=False)
class Window:
    """The model's view of a transition's context: ``image`` (2C, D) in the canonical frame
    ``xf`` (clip -> canonical), ``ref_lpos`` (J, 3) the canonical local positions of the last
    before-frame, ``legs`` (2C, 8, 3) the leg joints' world positions (clip size, for the IK),
    ``edges`` the last two frames before the gap and the first two after it, (4, J, 4) and
    (4, J, 3) in the model's joint order, as decode gives frames (the middle two are the keys)."""

    image: Array
    xf: Rigid
    ref_lpos: Array
    legs: Array
    edges: tuple[Array, Array]


@dataclass(eq=False)
class Fitted:
    """A parsed request matched to the model: ``match`` takes the clip to the model's joint
    order and size (identity when ``rig`` converts it)."""

    parsed: Parsed
    match: Match
    rig: Converted | None
    window: Window

    @property
    def job(self) -> Job:
        return self.parsed.job


@dataclass(eq=False)
class Sized:
    """A transition of known length: ``n`` frames as it is made (the model's frames for a
    generated, converted clip), ``clip_n`` in the clip's frames (the answer's)."""

    parsed: Parsed
    fit: Fitted | None  # None: a slerp transition with its length given, the model never reads it
    n: int
    clip_n: int
    source: str  # "request" or "ain"

    @property
    def job(self) -> Job:
        return self.parsed.job

    @property
    def model(self) -> Fitted:
        """The model's view, which every generated transition has."""
        if self.fit is None:
            raise RuntimeError("a generated transition without its context window")
        return self.fit

    def rows(self, frames: Array) -> Array:
        """1-based transition frames (K,) of the clip -> the model's (K,)."""
        return conditions.model_rows(frames, self.clip_n, self.n)

    def to_model(self, lrot: Array, lpos: Array) -> tuple[Array, Array]:
        """Poses of the clip's skeleton (K, Jc, 4), (K, Jc, 3) -> the model's skeleton, in the
        model's units and world (the frame its context was made in)."""
        f = self.model
        if f.rig is not None and f.rig.ctx.retarget is not None:
            rt = f.rig.ctx.retarget
            r, p = rt.kept_to_model(lrot[:, rt.keep], lpos[:, rt.keep])
            return quat.normalize(r), p
        if f.rig is not None:
            o, s = f.rig.plan.order, f.rig.ctx.scale
            assert o is not None  # a native plan has its order
        else:
            o, s = f.match.order, f.match.scale
        return lrot[:, o], lpos[:, o] * s

    def path_to_model(self, path: Array) -> Array:
        """Trajectory-joint world positions (P, 3) of the clip -> the model root's, model units."""
        f = self.model
        if f.rig is not None and f.rig.ctx.retarget is not None:
            return f.rig.ctx.retarget.point_to_model(path)
        return path * (f.rig.ctx.scale if f.rig is not None else f.match.scale)


class Prepare:
    """The model's side of the stages before the generator, for one :class:`Engine`."""

    def __init__(self, engine: Engine, max_gap: int) -> None:
        self.engine = engine
        self.layout = engine.layout
        self.context = engine.layout.context
        self.model_fps = engine.fps
        self.max_gap = max_gap

    def clamp(self, n: int) -> int:
        return int(min(max(n, 1), self.max_gap))

    # ------------------------------------------------------------------ windows
    def fit(self, items: list[Parsed]) -> list[Fitted | Exception]:
        """Match each clip to the model and make the context windows of all at once
        (:func:`service.window.context_images`: the canonical frame of the last before-frame)."""
        lay, c = self.layout, self.context
        out: list[Fitted | Exception] = [RuntimeError("not fitted")] * len(items)
        staged: list[tuple[int, Match, Converted | None, tuple[Array, Array]]] = []
        rs, ps = [], []
        for k, p in enumerate(items):
            try:
                match, plan = self._match(p)
                b, a = p.before.motion, p.after.motion
                rig = None
                if plan is not None:
                    rc = rigs.context(plan, b, a, c, self.model_fps)
                    rig = Converted(plan, rc)
                    lrot, lpos = rc.lrot, rc.lpos
                    edges = (lrot[c - 2 : c + 2], lpos[c - 2 : c + 2])
                else:
                    o = match.order
                    # decode gives the clip's size: the key frames unscaled, in the model's order
                    # a one-frame clip repeats its frame, as the canvas's context does
                    at_b, at_a = [max(b.num_frames - 2, 0), b.num_frames - 1], [0, min(1, a.num_frames - 1)]
                    edges = (np.concatenate([b.lrot[at_b][:, o], a.lrot[at_a][:, o]]),
                             np.concatenate([b.lpos[at_b][:, o], a.lpos[at_a][:, o]]))  # fmt: skip
                    lrot, lpos = context_pose(b, a, o, match.scale, c)
            except Exception as exc:  # fails this item only
                out[k] = exc
                continue
            staged.append((k, match, rig, edges))
            rs.append(lrot)
            ps.append(lpos)
        if not staged:
            return out
        img, xf, ref_lpos, legs = context_images(np.stack(rs), np.stack(ps), lay, c - 1)
        lo, hi = lay.columns["root"]
        for i, (k, match, rig, edges) in enumerate(staged):
            p = items[k]
            try:
                if p.req.method == "dmin":
                    self._check_travel(img[i, :, lo:hi], match, rig)
                window = Window(img[i], Rigid(xf.rot[i], xf.pos[i]), ref_lpos[i], legs[i] / match.scale, edges)
                out[k] = Fitted(p, match, rig, window)
            except Exception as exc:  # fails this item only
                out[k] = exc
        return out

    def _match(self, p: Parsed) -> tuple[Match, rigs.RigPlan | None]:
        """Skeleton and frame rate against the model (slerp without frames needs them for the
        AIN): the match, and the plan of a clip that is converted."""
        b = p.before.motion
        lay = self.layout
        req = p.req
        plan = None
        try:
            rp = rigs.plan_clip(b, lay, req.joint_map, None if req.up == "auto" else req.up)
            native_rate = rigs.same_rate(b.fps, self.model_fps)
            if rp.kind != "native" or not native_rate:
                # The rig or the rate is converted on the way in and out (service.rigs): the
                # model-order stages then see the model's skeleton as it is.
                plan = rp
            # A converted clip reaches the model's order as it is (identity, model units).
            match = rigs.match_of(rp) if plan is None else Match(order=np.arange(lay.num_joints), scale=1.0)
        except APIError as err:
            if req.method == "dmin":
                raise
            raise APIError(
                422,
                "frames_required",
                "frames is required for method 'slerp' on a clip the AIN cannot read: " + err.message,
                {"reason": err.code, **(err.details or {})},
            ) from None
        if p.cond is not None and req.method == "dmin" and self.engine.mask_channels < 3:
            raise APIError(
                422, "keys_unsupported", "the served model was not trained for keys or a root path; use method 'slerp'", {}
            )
        return match, plan

    def _check_travel(self, root: Array, match: Match, rig: Converted | None) -> None:
        """The root's distance from key to key (model units, root (2C, 3) of the context image)
        within MAX_TRAVEL: farther is no transition a body makes in the longest gap."""
        c = self.context
        d = float(np.linalg.norm(root[c, [0, 2]] - root[c - 1, [0, 2]]))
        if d > MAX_TRAVEL:
            rc = rig.ctx if rig is not None else None
            scale = match.scale if rc is None else (rc.retarget.scale if rc.retarget is not None else rc.scale)
            raise APIError(
                422,
                "gap_too_far",
                f"the after clip starts {d / scale:.4g} units from where the before clip ends; the limit "
                f"is {MAX_TRAVEL / scale:.4g} (50 m for a human-sized rig)",
                {"distance": d / scale, "limit": MAX_TRAVEL / scale},
            )

    # ------------------------------------------------------------------ gap length
    def requested(self, p: Parsed, f: Fitted | None, frames: int) -> Sized:
        """The transition of ``frames`` frames that the request asks for."""
        if f is not None and f.rig is not None:  # requested in the clip's frames
            return Sized(p, f, self.clamp(rigs.model_frames(frames, p.before.motion.fps, self.model_fps)), frames, "request")
        return Sized(p, f, frames, frames, "request")

    def clip_frames(self, f: Fitted, n: int) -> int:
        """A length of ``n`` model frames in the clip's frames (the AIN counts the model's; the
        client counts its own), within the longest gap."""
        if f.rig is None:
            return n
        fps = f.parsed.before.motion.fps
        return min(rigs.clip_frames(n, fps, self.model_fps), rigs.max_frames(self.max_gap, fps, self.model_fps))

    def ain_length(self, f: Fitted, probs: Array) -> tuple[int, int]:
        """The length the AIN's probabilities (K,) choose for ``f``: (model frames, clip frames)."""
        if not np.isfinite(probs).all():  # argmax of NaN is 0: a silent wrong answer
            raise NonFiniteOutput("the AIN returned non-finite probabilities")
        n = self.clamp(self.engine.classes[int(np.argmax(probs))])
        return n, self.clip_frames(f, n)

    def ain(self, items: list[Fitted]) -> list[Sized | Exception]:
        """The AIN's length for each item: one forward pass for all."""
        probs = self.engine.predict(np.stack([f.window.image for f in items]))
        out: list[Sized | Exception] = []
        for f, pr in zip(items, probs, strict=True):
            try:
                n, clip_n = self.ain_length(f, pr)
            except NonFiniteOutput as err:
                out.append(err)
                continue
            if f.parsed.req.method == "slerp":  # interpolated in the clip's own frames
                n = clip_n
            out.append(Sized(f.parsed, f, n, clip_n, "ain"))
        return out

    # ------------------------------------------------------------------ canvases
    def canvases(self, items: list[Sized]) -> tuple[Array, Array, list[tuple[int, int]]]:
        """The generator's input: canvases (B, T, D), masks (B, T, 3), and each gap's rows."""
        lay, c = self.layout, self.context
        canvases, masks, gaps = [], [], []
        for s in items:
            img = s.model.window.image
            canvas, mask, gap = place(img[:c], img[c:], s.n, lay.canvas)
            if s.parsed.cond is not None:
                self._condition(s, s.parsed.cond, canvas, mask, gap[0])
            canvases.append(canvas)
            masks.append(mask)
            gaps.append(gap)
        return np.stack(canvases), np.stack(masks), gaps

    def _condition(self, s: Sized, cond: conditions.Conditions, canvas: Array, mask: Array, start: int) -> None:
        """The item's inner keys and root path into its canvas (T, D) and mask (T, 3)."""
        lay, c = self.layout, self.context
        w = s.model.window
        if cond.has_keys:
            r, p = s.to_model(cond.lrot, cond.lpos)
            ref = w.image[c - 1, slice(*lay.columns["quat"])].reshape(lay.num_joints, 4)
            rows = start - 1 + s.rows(cond.frames)
            add_keys(canvas, mask, rows, encode_rows(r, p, lay, w.xf, ref.astype(np.float64)))
        if cond.has_path and cond.weight >= 1.0:
            # A hard path is the model's to follow; a soft one moves its free answer afterwards
            # (conditioned on the path, the answer would be on it whatever the weight).
            rows = start - 1 + s.rows(cond.path_frames)
            free = mask[rows, 0] > 0.5  # a key's row has its root already
            pts = w.xf.move(s.path_to_model(cond.path))
            add_root_path(canvas, mask, rows[free], pts[free], lay)
