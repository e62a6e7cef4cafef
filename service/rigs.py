"""A request's clips on the model's skeleton and frame rate, and the transition back.

:func:`plan` decides, once per skeleton (memoised), how a clip reaches the model: ``native``
(the model's own joints and zero pose: a permutation and a scale, exactly as the model was
trained) or ``retarget`` (any other humanoid rig, through :mod:`dmin.motion.rig`). Frame rates
other than the model's are resampled on the way in and out (:mod:`dmin.motion.resample`).
:func:`context` builds the model-rate, model-skeleton context frames of one transition and the
fitted :class:`~dmin.motion.rig.Retarget`; :func:`back` turns the generated model frames into
the client's skeleton and frame rate. Errors are :class:`~dmin.service.errors.APIError` (422)
naming the joint or the number.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from dmin.motion import quat
from dmin.motion.clip import FPS_RTOL, Motion
from dmin.motion.image import Layout
from dmin.motion.kinematics import fk_rot, subset_parents, with_ancestors
from dmin.motion.resample import frame_count, resample
from dmin.motion.rig import (
    ModelRig,
    Retarget,
    RigError,
    RigMap,
    map_rig,
    model_rig,
    same_rest_pose,
)
from dmin.service.clips import Match, leg_scale, match_skeleton
from dmin.service.conditions import Conditions, through_keys
from dmin.service.errors import APIError

Array = np.ndarray

MIN_FPS, MAX_FPS = 10.0, 240.0
DEFAULT_FPS = 30.0  # the model's rate when no model is loaded (slerp only)


@dataclass(frozen=True)
class RigPlan:
    """How one clip skeleton reaches the model.

    kind: 'native' or 'retarget'; order: (Jm,) for native, the clip joint of each model joint;
    rig: the role mapping (both kinds; for reports); up: the requested up axis or None; scale:
    the native plan's leg scale (service.clips.leg_scale), 1 for a retarget (it fits its own)."""

    kind: str
    rig: RigMap
    model: ModelRig
    order: Array | None
    up: str | None
    scale: float = 1.0


def _rig_error(err: RigError) -> APIError:
    return APIError(422, err.code, err.message, err.details)


_PLANS: dict[tuple, tuple[RigMap, ModelRig, Array | None]] = {}  # skeleton -> its mapping
_MAX_PLANS = 256


def model_of(layout: Layout) -> ModelRig:
    return model_rig(tuple(layout.names), tuple(layout.parents), tuple(map(tuple, layout.offsets)), layout.root)


def plan_clip(m: Motion, layout: Layout, joint_map: dict[str, str] | None, up: str | None) -> RigPlan:
    """The plan of clip ``m``: the exact name-and-hierarchy match of the model's joints first
    (service.clips.match_skeleton, memoised), the rig recognition otherwise."""
    try:
        native: Match | None = match_skeleton(m, layout, joint_map)
    except APIError:
        native = None  # not the model's own skeleton: the rig mapping decides
    return plan(m, layout, joint_map, up, native)


def match_of(p: RigPlan) -> Match:
    """A native plan as the pipeline's model-order stages read it: the permutation and scale."""
    assert p.kind == "native" and p.order is not None  # a native plan has its order
    return Match(order=p.order, scale=p.scale)


def plan(m: Motion, layout: Layout, joint_map: dict[str, str] | None, up: str | None, native: Match | None) -> RigPlan:
    """The plan for clip ``m``; ``native``: the exact name-and-hierarchy match of the model's
    joints (service.clips.match_skeleton, its order and leg scale), or None when there is none. The role mapping is
    memoised per skeleton; whether the clip is the model's own (its zero pose, its up axis) is
    read from its frames on every call."""
    key = (tuple(m.names), m.parents.tobytes(), tuple(sorted(joint_map.items())) if joint_map else (), id(layout),
           None if native is None else native.order.tobytes())  # fmt: skip
    got = _PLANS.get(key)
    if got is None:
        got = _map(m, layout, joint_map, None if native is None else native.order)
        if len(_PLANS) >= _MAX_PLANS:
            _PLANS.clear()
        _PLANS[key] = got
    rig, model, order = got
    if order is not None and up in (None, "y") and same_rest_pose(m.lpos[-1][order], model):
        if up == "y" or _upright(m, order, model):
            # the exact match has measured the legs already; a renamed skeleton measures them here
            scale = native.scale if native is not None else leg_scale(m, order, layout)
            return RigPlan("native", rig, model, order, up, scale)
    # another rig, or the model's joints in another zero pose or lying in another world: the
    # retarget reads the poses themselves
    return RigPlan("retarget", rig, model, None, up)


def _map(m: Motion, layout: Layout, joint_map: dict[str, str] | None, native: Array | None) -> tuple[RigMap, ModelRig, Array | None]:
    model = model_of(layout)
    try:
        rig = map_rig(list(m.names), m.parents, model, joint_map)
    except RigError as err:
        raise _rig_error(err) from None
    return rig, model, native if native is not None else _same_skeleton(rig, m.parents, model)


def _upright(m: Motion, order: Array, model: ModelRig) -> bool:
    """Whether a clip of the model's own skeleton stands in a Y-up world at its last frame: the
    model's hips-to-head line, turned by the clip's hips, points up (the model's joints and zero
    pose, so the root's world rotation is all there is to read)."""
    hips, head = model.root, model.joint("head")
    if head < 0:
        return True
    chain = with_ancestors(model.parents, [hips])
    g = fk_rot(m.lrot[-1, order[chain]], subset_parents(model.parents, chain))[-1]
    v = quat.mul_vec(g, model.bones[hips, head])
    return int(np.argmax(np.abs(v))) == 1 and v[1] > 0


def _same_skeleton(rig: RigMap, parents: Array, model: ModelRig) -> Array | None:
    """The model's joints under other names: the clip joint of each model joint when the roles
    cover every joint but one root on each side and the hierarchy agrees, else None."""
    order = rig.clip_of.copy()
    free = [k for k, c in enumerate(order) if c < 0]
    if len(order) != len(parents) or len(free) != 1 or len(rig.carried) != 1:
        return None
    order[free[0]] = rig.carried[0]
    for k, c in enumerate(order):
        p = int(model.parents[k])
        if int(parents[c]) != (-1 if p < 0 else int(order[p])):
            return None
    return order


def check_fps(fps: float, clip: str | None = None) -> None:
    """A frame rate the resampling covers; ``clip``: which of two clips at different rates
    (both are checked: the after clip is resampled to the before clip's, service.intake)."""
    if np.isfinite(fps) and MIN_FPS <= fps <= MAX_FPS:
        return
    what = "the clips are" if clip is None else f"{clip} is"
    why = "" if clip is None else " (clips at two rates are resampled to the before clip's, whatever the method)"
    details: dict[str, object] = {"fps": float(fps) if np.isfinite(fps) else None, "min": MIN_FPS, "max": MAX_FPS}
    if clip is not None:
        details["clip"] = clip
    raise APIError(422, "unsupported_frame_rate",
                   f"{what} {fps:.4g} fps; the supported range is {MIN_FPS:g} to {MAX_FPS:g} fps{why}", details)  # fmt: skip


def same_rate(fps: float, model_fps: float) -> bool:
    return abs(fps - model_fps) <= FPS_RTOL * model_fps


@dataclass
class Context:
    """One transition's way into the model: ``lrot`` (2C, Jm, 4), ``lpos`` (2C, Jm, 3) the
    model-skeleton context at the model's rate (C before, C after the gap), in model units;
    ``retarget`` the fitted transfer (None: native, ``order``/``scale`` say it all)."""

    lrot: Array
    lpos: Array
    retarget: Retarget | None
    scale: float
    key0: tuple[Array, Array]  # the clip's last before-frame (Jc, 4), (Jc, 3)
    key1: tuple[Array, Array]  # the clip's first after-frame


def _edges(m: Motion, c: int, ratio: float, before: bool, joints: list[int] | None = None) -> tuple[Array, Array]:
    """C frames at the model's rate ending at the clip's last frame (before) or starting at its
    first (after), of ``joints`` (default all); clips shorter than that repeat their edge frame."""
    f = m.num_frames
    k = np.arange(c, dtype=np.float64)
    at = (f - 1) - (c - 1 - k) * ratio if before else k * ratio
    if joints is None:
        return resample(m.lrot, m.lpos, at)
    return resample(m.lrot[:, joints], m.lpos[:, joints], at)


def context(p: RigPlan, b: Motion, a: Motion, c: int, model_fps: float) -> Context:
    """The model-skeleton context of ``b`` -> gap -> ``a`` (see :class:`Context`)."""
    ratio = b.fps / model_fps
    key0 = (b.lrot[-1], b.lpos[-1])
    key1 = (a.lrot[0], a.lpos[0])
    if p.kind == "native":
        o = p.order
        assert o is not None  # a native plan has its order
        br, bp = _edges(b, c, ratio, before=True)
        ar, ap = _edges(a, c, ratio, before=False)
        lrot = np.concatenate([br[:, o], ar[:, o]])
        lpos = np.concatenate([bp[:, o], ap[:, o]]) * p.scale
        return Context(lrot, lpos, None, p.scale, key0, key1)
    has_positions = b.position_mask()
    try:
        rt = Retarget.fit(p.rig, p.model, b.parents, key0[0], key0[1], b.end_sites, has_positions, p.up)
    except RigError as err:
        raise _rig_error(err) from None
    # Only the joints the transfer reads are resampled.
    br, bp = _edges(b, c, ratio, before=True, joints=rt.keep)
    ar, ap = _edges(a, c, ratio, before=False, joints=rt.keep)
    lrot, lpos = rt.kept_to_model(np.concatenate([br, ar]), np.concatenate([bp, ap]))
    lpos = rt.ground(lrot, lpos)
    return Context(quat.normalize(lrot), lpos, rt, 1.0, key0, key1)


def back(p: RigPlan, ctx: Context, lrot: Array, lpos: Array, n_clip: int, cond: Conditions | None = None) -> tuple[Array, Array]:
    """Generated model frames lrot (n, Jm, 4), lpos (n, Jm, 3) (model units after IK) ->
    the transition in the client's skeleton and frame rate: (n_clip, Jc, 4), (n_clip, Jc, 3).
    The clip joints no model joint drives go through the inner keys of ``cond``."""
    c = len(ctx.lrot) // 2
    n = len(lrot)
    # The model's key frames on both sides, so that the resampling spans key to key.
    mr = np.concatenate([ctx.lrot[c - 1 : c], lrot, ctx.lrot[c : c + 1]])
    mp = np.concatenate([ctx.lpos[c - 1 : c], lpos, ctx.lpos[c : c + 1]])
    u = np.linspace(0.0, 1.0, n + 2)
    at = np.arange(1, n_clip + 1, dtype=np.float64) * (n + 1) / (n_clip + 1)
    if ctx.retarget is None:
        assert p.order is not None  # native
        inv = np.empty_like(p.order)
        inv[p.order] = np.arange(len(p.order))
        cr, cp = mr[:, inv], mp[:, inv] / ctx.scale
        # Clip joints are all model joints here; position channels keep their scale.
        cr[0], cp[0] = ctx.key0
        cr[-1], cp[-1] = ctx.key1
        return resample(quat.unroll(cr, axis=0), cp, at)
    # The joints the model does not drive are the keys' interpolation, straight at the clip's
    # times; the driven ones are resampled from the model's.
    rt = ctx.retarget
    out_rot, out_pos = through_keys(ctx.key0, ctx.key1, cond, n_clip)
    kr, kp = rt.to_clip_kept(mr, mp, ctx.key0, ctx.key1, u)
    out_rot[:, rt.keep], out_pos[:, rt.keep] = resample(quat.unroll(kr, axis=0), kp, at)
    return out_rot, out_pos


def model_frames(n_clip: int, fps: float, model_fps: float) -> int:
    """A gap of ``n_clip`` clip frames in model frames."""
    return n_clip if same_rate(fps, model_fps) else frame_count(n_clip, fps, model_fps)


def clip_frames(n_model: int, fps: float, model_fps: float) -> int:
    return n_model if same_rate(fps, model_fps) else frame_count(n_model, model_fps, fps)


def max_frames(max_gap: int, fps: float, model_fps: float) -> int:
    """The longest gap in clip frames: the model's longest in seconds."""
    return max_gap if same_rate(fps, model_fps) else int(np.floor(max_gap / model_fps * fps + 1e-9))


def describe(p: RigPlan, m: Motion, fps: float, retarget: Retarget | None) -> dict:
    """The mapping as plain data, for ``POST /rig``. A native plan feeds every clip joint to the
    model (a permutation: the root joint with no body role too), so nothing is carried or
    missing; a retarget maps the role joints and carries the rest."""
    rig, model = p.rig, p.model
    roles = {r: m.names[j] for r, j in sorted(rig.roles.items())}
    if p.kind == "native":
        assert p.order is not None  # a native plan has its order
        joints = {m.names[int(c)]: model.names[k] for k, c in enumerate(p.order)}
        return {"kind": p.kind, "joints": joints, "roles": roles, "carried": [], "missing": [],
                "up": "y", "scale": float(p.scale), "fps": fps}  # fmt: skip
    return {
        "kind": p.kind,
        "joints": {m.names[int(c)]: model.names[k] for k, c in enumerate(rig.clip_of) if c >= 0},
        "roles": roles,
        "carried": [m.names[j] for j in rig.carried],
        "missing": [model.names[k] for k, c in enumerate(rig.clip_of) if c < 0 and model.role_of[k]],
        "up": retarget.up_axis if retarget is not None else "y",
        "scale": retarget.scale if retarget is not None else None,
        "fps": fps,
    }
