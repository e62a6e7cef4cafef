"""Benchmark methods backed by the exported ONNX models (DMIN generator, DMIN + CCD IK).

onnxruntime is never imported here: the caller opens the ``InferenceSession`` (inside the CLI
command) and passes it in, so that importing the evaluation package stays light.
"""

from __future__ import annotations

import json
import logging
from typing import Any

import numpy as np

from evaluation.benchmark import Method
from motion import quat
from motion.canonical import apply, canonicalize

Array = np.ndarray

log = logging.getLogger(__name__)


def read_metadata(session: Any) -> dict[str, str]:
    """The ONNX model's metadata_props as a dict of strings."""
    return dict(session.get_modelmeta().custom_metadata_map)


def layout_of(session: Any) -> Any:
    """The :class:`motion.image.Layout` stored in the model's ``dmin.layout`` metadata."""
    from motion.image import Layout

    meta = read_metadata(session)
    if "dmin.layout" not in meta:
        raise ValueError("the ONNX model has no dmin.layout metadata")
    return Layout.from_json(meta["dmin.layout"])


def check_skeleton(layout: Any, names: list[str], parents: Array) -> None:
    """Refuse a model trained on another skeleton than the cache's."""
    if [str(n) for n in names] != list(layout.names) or [int(p) for p in parents] != list(layout.parents):
        raise ValueError("the model's skeleton (dmin.layout) differs from the cache's")


def context_images(lrot: Array, lpos: Array, gap: slice, layout: Any) -> tuple[Array, Array, Any]:
    """The canonicalised context rows of a batch of windows.

    lrot (B, F, J, 4), lpos (B, F, J, 3), gap -> image (B, 2C, D) (C = layout.context frames
    before the gap, then C after), the canonical local positions (B, 2C, J, 3) and the transform
    clip -> canonical frame (batched :class:`motion.canonical.Rigid`). Same steps as
    ``motion.image.make_window``, batched.
    """
    from motion.image import encode

    c = layout.context
    s, e = gap.start, gap.stop
    if s < c or lrot.shape[1] - e < c:
        raise ValueError(f"the generator needs {c} context frames on each side of the gap")
    r = np.concatenate([lrot[:, s - c : s], lrot[:, e : e + c]], axis=1)
    p = np.concatenate([lpos[:, s - c : s], lpos[:, e : e + c]], axis=1)
    r_c, p_c, xf = canonicalize(r, p, np.asarray(layout.parents), c - 1, layout.root, layout.hips)
    return encode(r_c, p_c, layout), p_c, xf


def make_generator_method(session: Any, layout: Any, batch_size: int = 64) -> Method:
    """The "DMIN" method: the generator filling the gap through the motion-image canvas."""
    method, _ = _generator(session, layout, batch_size)
    return method


def _generator(session: Any, layout: Any, batch_size: int) -> tuple[Method, Any]:
    """The generator as a method, plus a variant that also returns the predicted world positions
    of the leg joints (B, n, 8, 3), in the windows' frame (the IK targets)."""
    from motion.image import decode, place

    def run(lrot: Array, lpos: Array, gap: slice) -> tuple[Array, Array, Array]:
        c = layout.context
        n = gap.stop - gap.start
        img, p_c, xf = context_images(lrot, lpos, gap, layout)
        canv, masks, spans = [], [], set()
        for b in range(len(img)):
            cv, mk, span = place(img[b, :c], img[b, c:], n, layout.canvas)
            canv.append(cv)
            masks.append(mk)
            spans.add(span)
        ((gs, ge),) = spans  # the same gap length gives the same placement for every window
        canv_a = np.stack(canv).astype(np.float32)
        mask_a = np.stack(masks).astype(np.float32)
        outs = []
        for i in range(0, len(canv_a), batch_size):
            (out,) = session.run(
                ["motion_out"], {"motion": canv_a[i : i + batch_size], "mask": mask_a[i : i + batch_size]}
            )
            outs.append(out[:, gs:ge])
        gen = np.concatenate(outs, axis=0)
        r, p, legs = decode(gen, layout, p_c[:, c - 1])
        inv = xf.inverse()
        r, p = apply(r, p, inv)
        legs = quat.mul_vec(inv.rot[:, None, None, :], legs) + inv.pos[:, None, None, :]
        # Unroll from the last context frame so the filled track continues its hemisphere.
        r = quat.unroll(np.concatenate([lrot[:, gap.start - 1 : gap.start], r], axis=1), axis=1)[:, 1:]
        return r, p, legs

    def method(lrot: Array, lpos: Array, gap: slice) -> tuple[Array, Array]:
        r, p, _ = run(lrot, lpos, gap)
        return r, p

    return method, run


def make_ik_method(session: Any, layout: Any, batch_size: int = 64) -> Method:
    """The "DMIN+IK" method: the generator, then ``ik.fix.fix_legs`` pulling the legs onto the
    generated leg positions (CCD IK)."""
    from ik import fix  # the CCD IK package; imported here so the benchmark runs without it

    _, run = _generator(session, layout, batch_size)
    parents = np.asarray(layout.parents)

    def method(lrot: Array, lpos: Array, gap: slice) -> tuple[Array, Array]:
        r, p, legs = run(lrot, lpos, gap)
        r = fix.fix_legs(r, p, parents, layout.legs, legs)
        return np.asarray(r), p

    return method


def ain_classes(session: Any) -> list[int]:
    """The AIN's gap classes (frames) from its ``dmin.classes`` metadata."""
    meta = read_metadata(session)
    if "dmin.classes" in meta:
        return [int(c) for c in json.loads(meta["dmin.classes"])]
    from evaluation.ain import DEFAULT_CLASSES

    log.warning("the AIN has no dmin.classes metadata; assuming %s", list(DEFAULT_CLASSES))
    return list(DEFAULT_CLASSES)
