"""Benchmark methods backed by the exported ONNX models (DMIN generator, DMIN + CCD IK).

onnxruntime is never imported here: the caller opens the ``InferenceSession`` (inside the CLI
command) and passes it in, so that importing the evaluation package stays light.
"""

from __future__ import annotations

import json
import logging
from typing import Any

import numpy as np
from dmin.evaluation.benchmark import Method
from dmin.motion import quat

Array = np.ndarray

log = logging.getLogger(__name__)


def read_metadata(session: Any) -> dict[str, str]:
    """The ONNX model's metadata_props as a dict of strings."""
    return dict(session.get_modelmeta().custom_metadata_map)


def layout_of(session: Any) -> Any:
    """The :class:`motion.image.Layout` stored in the model's ``dmin.layout`` metadata."""
    from dmin.motion.image import Layout

    meta = read_metadata(session)
    if "dmin.layout" not in meta:
        raise ValueError("the ONNX model has no dmin.layout metadata")
    return Layout.from_json(meta["dmin.layout"])


def check_skeleton(layout: Any, names: list[str], parents: Array) -> None:
    """Refuse a model trained on another skeleton than the cache's."""
    if [str(n) for n in names] != list(layout.names) or [int(p) for p in parents] != list(layout.parents):
        raise ValueError("the model's skeleton (dmin.layout) differs from the cache's")


def make_generator_method(session: Any, layout: Any, batch_size: int = 64) -> Method:
    """The "DMIN" method: the generator filling the gap through the motion-image canvas."""
    method, _ = _generator(session, layout, batch_size)
    return method


def run_windows(session: Any, wins: list, layout: Any, last_before: Array, batch_size: int) -> tuple[Array, Array, Array]:
    """The generator over windows (``motion.image.Window``, one per batch item), batched:
    -> lrot (B, n, J, 4), lpos (B, n, J, 3), leg positions (B, n, 8, 3) in the clips' frame;
    the rotations unrolled from ``last_before`` (B, J, 4), the last context frame, so that the
    filled track continues its hemisphere."""
    from dmin.motion.image import read_transition

    canv = np.stack([w.canvas for w in wins]).astype(np.float32)
    # A model from before inner keys and root paths reads the first two mask channels.
    mask = np.stack([w.mask for w in wins]).astype(np.float32)[..., : session.get_inputs()[1].shape[-1]]
    outs = []
    for i in range(0, len(canv), batch_size):
        (out,) = session.run(["motion_out"], {"motion": canv[i : i + batch_size], "mask": mask[i : i + batch_size]})
        outs.append(out)
    out_all = np.concatenate(outs, axis=0)
    rs, ps, legs = zip(*(read_transition(w, o, layout) for w, o in zip(wins, out_all, strict=True)), strict=True)
    r = quat.unroll(np.concatenate([last_before[:, None], np.stack(rs)], axis=1), axis=1)[:, 1:]
    return r, np.stack(ps), np.stack(legs)


def _generator(session: Any, layout: Any, batch_size: int) -> tuple[Method, Any]:
    """The generator as a method, plus a variant that also returns the predicted world positions
    of the leg joints (B, n, 8, 3), in the windows' frame (the IK targets), and the windows.

    Each window goes through ``motion.image.make_window`` and ``read_transition``, the very
    functions the service uses, so the benchmark scores what a request would get; only the
    network runs batched.
    """
    from dmin.motion.image import make_window

    def run(lrot: Array, lpos: Array, gap: slice) -> tuple[Array, Array, Array, list]:
        c = layout.context
        s, e = gap.start, gap.stop
        n = e - s
        if s < c or lrot.shape[1] - e < c:
            raise ValueError(f"the generator needs {c} context frames on each side of the gap")
        wins = [
            make_window(
                lrot[b, s - c : s], lpos[b, s - c : s], lrot[b, e : e + c], lpos[b, e : e + c], n, layout
            )
            for b in range(len(lrot))
        ]
        return (*run_windows(session, wins, layout, lrot[:, s - 1], batch_size), wins)

    def method(lrot: Array, lpos: Array, gap: slice) -> tuple[Array, Array]:
        r, p, _, _ = run(lrot, lpos, gap)
        return r, p

    return method, run


def make_ik_method(
    session: Any,
    layout: Any,
    batch_size: int = 64,
    before_frames: int = 2,
    prediction_weight: float | None = None,
    blend_fps: float | None = None,
) -> Method:
    """The "DMIN+IK" method: the generator, then ``ik.fix.fix_legs`` re-solving both legs (CCD)
    toward the generated foot and toe positions, with feet planted at a seam held where the
    context left them (``before_frames`` context frames on each side give the seams a speed).
    ``prediction_weight``: fix_legs's (None: its default, as the service). ``blend_fps``: the
    clips' frame rate, to put the service's still-pair blend between the two (``service.inplace``,
    as ``Pipeline._gate`` and ``_ik`` apply it: the blend towards the model's base, then the IK's
    change in the legs' share); None: without it."""
    from dmin.ik import fix  # the CCD IK package; imported here so the benchmark runs without it

    _, run = _generator(session, layout, batch_size)
    parents = np.asarray(layout.parents)
    chains = fix.LegChains.coerce(layout.legs)
    errors: dict[int, list[tuple[float, float, int]]] = {}
    w = fix.PREDICTION_WEIGHT if prediction_weight is None else prediction_weight
    base_frames = _tangent_frames(session) if blend_fps is not None else 0.0

    def method(lrot: Array, lpos: Array, gap: slice) -> tuple[Array, Array]:
        s, e = gap.start, gap.stop
        r, p, legs, wins = run(lrot, lpos, gap)
        share = None
        if blend_fps is not None:
            r, p, legs, share = _blend(lrot, lpos, gap, wins, r, p, legs, layout, blend_fps, base_frames)
        k = before_frames
        before = fix.joint_positions(lrot[:, s - k : s], lpos[:, s - k : s], parents, chains.joints)
        after = fix.joint_positions(lrot[:, e : e + k], lpos[:, e : e + k], parents, chains.joints)
        # Batched: fix_legs takes any leading axes; legs are the image's leg columns, which are
        # in chains.joints order, in the windows' world frame (read_transition put them there).
        r_new, info = fix.fix_legs(r, p, parents, chains, legs, before, after, prediction_weight=w)
        if share is not None:
            from dmin.service import inplace

            r_new = np.stack([inplace.partial(r[b], np.asarray(r_new[b]), float(share[b])) for b in range(len(r))])
        errors.setdefault(e - s, []).append(
            (info.get("mean_error_before", np.nan), info.get("mean_error", np.nan), len(r))
        )
        log.debug(
            "IK: foot/toe error %.3f -> %.3f cm",
            info.get("mean_error_before", np.nan),
            info.get("mean_error", np.nan),
        )
        return np.asarray(r_new), p

    method.ik_errors = errors  # type: ignore[attr-defined]  # per gap: (before, after, windows)
    method.prediction_weight = w  # type: ignore[attr-defined]
    return method


def _tangent_frames(session: Any) -> float:
    from dmin.service.engine import tangent_frames

    raw = read_metadata(session).get("dmin.config")
    return tangent_frames(json.loads(raw) if raw else None)


def _blend(
    lrot: Array,
    lpos: Array,
    gap: slice,
    wins: list,
    r: Array,
    p: Array,
    legs: Array,
    layout: Any,
    fps: float,
    base_frames: float,
) -> tuple[Array, Array, Array, Array]:
    """The service's still-pair blend of generated windows r (B, n, J, 4), p (B, n, J, 3), legs
    (B, n, 8, 3) cut from lrot/lpos (B, F, J, 4|3) at ``gap`` (``wins``: their
    ``motion.image.Window``, whose contexts the blend's weights read): the blended three and the
    legs' share of the generator (B,), by which the IK's change is taken."""
    from dmin.motion.image import context_image
    from dmin.service import inplace
    from dmin.service.transition import gate_weights

    s, e = gap.start, gap.stop
    n = e - s
    ctx = np.stack([context_image(w, layout) for w in wins])
    a, a_body = gate_weights(ctx, np.full(len(lrot), n), layout, fps)
    r, p, legs = r.copy(), p.copy(), legs.copy()
    edge = np.r_[s - 2 : s, e : e + 2]
    for b in range(len(lrot)):
        if min(a[b], a_body[b]) < 1.0:
            r[b], p[b], legs[b] = inplace.blend(
                r[b], p[b], legs[b], (lrot[b, edge], lpos[b, edge]), float(a[b]), layout, float(a_body[b]), base_frames
            )
    return r, p, legs, np.minimum(a, a_body)


def ik_error_table(errors: dict[int, list[tuple[float, float, int]]]) -> dict[int, dict[str, float]]:
    """Window-weighted mean foot/toe distance to the IK targets (cm), before and after IK, per gap."""
    out = {}
    for gap, rows in sorted(errors.items()):
        w = np.array([r[2] for r in rows], dtype=float)
        out[gap] = {
            "before_cm": float(np.average([r[0] for r in rows], weights=w)),
            "after_cm": float(np.average([r[1] for r in rows], weights=w)),
        }
    return out


def ain_classes(session: Any) -> list[int]:
    """The AIN's gap classes (frames) from its ``dmin.classes`` metadata."""
    meta = read_metadata(session)
    if "dmin.classes" in meta:
        return [int(c) for c in json.loads(meta["dmin.classes"])]
    from dmin.motion.image import AIN_CLASSES

    log.warning("the AIN has no dmin.classes metadata; assuming %s", list(AIN_CLASSES))
    return list(AIN_CLASSES)
