"""The motion image: the layout the generator and AIN see, and the canvas around a gap.

Per frame (one image row), the columns are

    [ local quaternions of all J joints (J*4) | world position of the root joint (3) |
      world positions of the 8 leg joints (24) ]

in the canonical frame of the last frame before the gap (:mod:`motion.canonical`), with the
quaternions sign-continuous along time. The generator's canvas has ``canvas`` rows: ``context``
frames before the gap, the gap, ``context`` frames after it, centred, with the rows outside that
block repeating the nearest context frame. ``mask`` (T, 3) marks the gap rows (column 0), the
known rows (column 1: the real context rows, and inner keys: known poses inside the gap,
:func:`add_keys`) and the gap rows whose root position is given (column 2: a root path,
:func:`add_root_path`). A model trained before inner keys and root paths reads columns 0-1.

Everything here is numpy. :func:`make_window` is the plain construction (canonicalise, then
encode), which the benchmark uses; the service's batches and the training sampler build the same
rows in :mod:`dmin.motion.fast_image` from joint positions computed once (tested against
:func:`make_window`), and every window goes through :func:`place`, so the network never sees a
layout it was not trained on.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

import numpy as np
from dmin.motion import quat
from dmin.motion.canonical import Rigid, apply, canonicalize
from dmin.motion.kinematics import fk, subset_parents, with_ancestors

Array = np.ndarray

CANVAS = 112
MASK_CHANNELS = 3  # gap rows, known rows, rows with a given root position
CONTEXT = 10  # frames on each side of the gap
MAX_GAP = 90
AIN_CLASSES = (5, 25, 45, 65, 85)  # the transition lengths (frames) the AIN chooses between

# Joint-name candidates for the roles the layout needs, Bandai names first.
_ROLE_NAMES = {
    "hip_l": ("UpperLeg_L", "LeftUpLeg", "LeftHip", "LeftUpperLeg", "l_hip"),
    "hip_r": ("UpperLeg_R", "RightUpLeg", "RightHip", "RightUpperLeg", "r_hip"),
    "knee_l": ("LowerLeg_L", "LeftLeg", "LeftKnee", "LeftLowerLeg", "l_knee"),
    "knee_r": ("LowerLeg_R", "RightLeg", "RightKnee", "RightLowerLeg", "r_knee"),
    "foot_l": ("Foot_L", "LeftFoot", "LeftAnkle", "l_ankle"),
    "foot_r": ("Foot_R", "RightFoot", "RightAnkle", "r_ankle"),
    "toe_l": ("Toes_L", "LeftToeBase", "LeftToe", "l_toe"),
    "toe_r": ("Toes_R", "RightToeBase", "RightToe", "r_toe"),
}


class LayoutError(ValueError):
    """The skeleton lacks a joint the motion image needs."""


def _find(names: list[str], role: str) -> int:
    for cand in _ROLE_NAMES[role]:
        if cand in names:
            return names.index(cand)
    raise LayoutError(f"no joint for role {role!r}; tried {', '.join(_ROLE_NAMES[role])}")


@dataclass(frozen=True)
class Layout:
    """Skeleton and canvas constants; serialised into the ONNX metadata as ``dmin.layout``.

    names (J,), parents (J,), offsets (J, 3); root: the trajectory joint; hips: (left, right);
    legs: two chains (upper leg, lower leg, foot, toes), left first.
    """

    names: list[str]
    parents: list[int]
    offsets: list[list[float]]
    root: int
    hips: tuple[int, int]
    legs: tuple[tuple[int, ...], tuple[int, ...]]
    canvas: int = CANVAS
    context: int = CONTEXT
    max_gap: int = MAX_GAP
    columns: dict[str, list[int]] = field(default_factory=dict)

    @classmethod
    def from_skeleton(
        cls, names: list[str], parents: Array | list[int], offsets: Array, root: int | None = None, **kw: int
    ) -> Layout:
        """Find the roles by joint name. ``root`` defaults to the first child of a root that sits
        at the origin (Bandai's joint_Root -> Hips), else joint 0."""
        names = list(names)
        parents = [int(p) for p in parents]
        if root is None:
            root = 0
            kids = [i for i, p in enumerate(parents) if p == 0]
            if len(kids) == 1 and np.allclose(offsets[0], 0.0) and not np.allclose(offsets[kids[0]], 0.0):
                root = kids[0]
        legs = (
            tuple(_find(names, r) for r in ("hip_l", "knee_l", "foot_l", "toe_l")),
            tuple(_find(names, r) for r in ("hip_r", "knee_r", "foot_r", "toe_r")),
        )
        j = len(names)
        columns = {"quat": [0, 4 * j], "root": [4 * j, 4 * j + 3], "legs": [4 * j + 3, 4 * j + 27]}
        return cls(
            names=names,
            parents=parents,
            offsets=np.asarray(offsets, dtype=float).tolist(),
            root=int(root),
            hips=(legs[0][0], legs[1][0]),
            legs=legs,
            columns=columns,
            **kw,
        )

    @property
    def num_joints(self) -> int:
        return len(self.names)

    @property
    def width(self) -> int:
        """D, the number of image columns."""
        return 4 * self.num_joints + 3 + 3 * len(self.leg_joints)

    @property
    def leg_joints(self) -> list[int]:
        return [*self.legs[0], *self.legs[1]]

    @property
    def position_columns(self) -> tuple[int, int]:
        """[start, stop) of the world-position columns: the root, then the leg joints."""
        return self.columns["root"][0], self.columns["legs"][1]

    @property
    def image_joints(self) -> list[int]:
        """The joints whose world positions are image columns: the root, then the leg joints."""
        return [self.root, *self.leg_joints]

    @property
    def feet(self) -> list[int]:
        """Foot and toe joints, left then right."""
        return [self.legs[0][2], self.legs[0][3], self.legs[1][2], self.legs[1][3]]

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> Layout:
        d = json.loads(text)
        d["hips"] = tuple(d["hips"])
        d["legs"] = tuple(tuple(c) for c in d["legs"])
        return cls(**d)


def encode(lrot: Array, lpos: Array, layout: Layout, ref: int = 0) -> Array:
    """Frames in the canonical frame -> image rows.

    lrot (..., F, J, 4), lpos (..., F, J, 3) -> (..., F, D) float32. Quaternions are unrolled
    along F so that the image is continuous in time, with w >= 0 at frame ``ref`` so that
    every window puts each joint in the same hemisphere.
    """
    _, gpos = fk(lrot, lpos, layout.parents)
    q = quat.unroll(lrot, axis=-3)
    q = q * np.where(q[..., ref : ref + 1, :, :1] < 0.0, -1.0, 1.0)
    return rows(q, gpos[..., layout.image_joints, :])


def rows(q: Array, pos: Array) -> Array:
    """The image's columns, in their one order: q (..., F, J, 4) local rotations and pos
    (..., F, 9, 3) world positions of ``Layout.image_joints`` (the root, then the leg joints)
    -> rows (..., F, D) float32."""
    lead = q.shape[:-2]
    return np.concatenate([q.reshape(*lead, -1), pos.reshape(*lead, -1)], axis=-1).astype(np.float32)


def decode(image: Array, layout: Layout, ref_lpos: Array) -> tuple[Array, Array, Array]:
    """Image rows -> local rotations and positions, still in the canonical frame.

    image (..., n, D); ref_lpos (..., J, 3): the local positions of the last frame before the
    gap, used for every joint but the root (bone lengths are constant). Returns lrot
    (..., n, J, 4) unit quaternions, lpos (..., n, J, 3), and the predicted world positions of
    the leg joints (..., n, 8, 3) (the IK targets).
    """
    image = np.asarray(image, dtype=np.float64)
    j = layout.num_joints
    lead = image.shape[:-1]
    lrot = quat.normalize(image[..., : 4 * j].reshape(*lead, j, 4))
    root_g = image[..., 4 * j : 4 * j + 3]
    legs = image[..., 4 * j + 3 :].reshape(*lead, len(layout.leg_joints), 3)
    lpos = np.broadcast_to(np.asarray(ref_lpos)[..., None, :, :], (*lead, j, 3)).copy()
    r = layout.root
    if r == 0:
        lpos[..., 0, :] = root_g
    else:
        # The root's parent chain keeps the generated rotations; its world transform turns the
        # root's predicted world position into the local position channel.
        chain = with_ancestors(layout.parents, [layout.parents[r]])  # the root of the hierarchy down to r's parent
        pgrot, pgpos = fk(lrot[..., chain, :], lpos[..., chain, :], subset_parents(layout.parents, chain))
        lpos[..., r, :] = quat.inv_mul_vec(pgrot[..., -1, :], root_g - pgpos[..., -1, :])
    return lrot, lpos, legs


@dataclass
class Window:
    """One transition request turned into the network's canvas.

    canvas (T, D), mask (T, 3), gap: (start, stop) rows of the gap in the canvas, xf: the
    transform clip -> canonical frame, ref_lpos (J, 3) the last before-frame's local positions.
    """

    canvas: Array
    mask: Array
    gap: tuple[int, int]
    xf: Rigid
    ref_lpos: Array


def place(before_img: Array, after_img: Array, n: int, canvas: int = CANVAS) -> tuple[Array, Array, tuple[int, int]]:
    """Lay out context images around a gap of n rows.

    before_img (C, D), after_img (C2, D) -> canvas (T, D), mask (T, 3), gap (start, stop).
    """
    c1, c2 = len(before_img), len(after_img)
    total = c1 + n + c2
    if n < 1 or total > canvas:
        raise ValueError(f"gap of {n} frames with {c1}+{c2} context frames does not fit a canvas of {canvas}")
    o = (canvas - total) // 2
    s, e = o + c1, o + c1 + n
    img = np.empty((canvas, before_img.shape[-1]), dtype=np.float32)
    img[:o] = before_img[0]
    img[o:s] = before_img
    img[s:e] = before_img[-1]  # placeholder; the graph interpolates the gap itself
    img[e : e + c2] = after_img
    img[e + c2 :] = after_img[-1]
    mask = np.zeros((canvas, MASK_CHANNELS), dtype=np.float32)
    mask[s:e, 0] = 1.0
    mask[o:s, 1] = 1.0
    mask[e : e + c2, 1] = 1.0
    return img, mask, (s, e)


def add_keys(canvas: Array, mask: Array, rows: Array, images: Array) -> None:
    """Inner keys, in place: canvas rows ``rows`` (K,) (inside the gap) become the known image
    rows ``images`` (K, D). canvas (..., T, D), mask (..., T, 3)."""
    canvas[..., rows, :] = images
    mask[..., rows, 0] = 0.0
    mask[..., rows, 1] = 1.0


def add_root_path(canvas: Array, mask: Array, rows: Array, root: Array, layout: Layout) -> None:
    """A root path, in place: the root position columns of gap rows ``rows`` (K,) become
    ``root`` (K, 3) (canonical frame, model units), marked in mask column 2."""
    c = 4 * layout.num_joints
    canvas[..., rows, c : c + 3] = root
    mask[..., rows, 2] = 1.0


def make_window(
    before_lrot: Array, before_lpos: Array, after_lrot: Array, after_lpos: Array, n: int, layout: Layout
) -> Window:
    """Context frames of a transition -> the canvas.

    before_* (Cb, J, 4|3): the last frames before the gap (only the last ``layout.context`` are
    used); after_* (Ca, J, 4|3): the first frames after it. Canonicalised at the last frame
    before the gap.
    """
    c = layout.context
    if n > layout.max_gap:
        raise ValueError(f"gap of {n} frames is above the model's maximum of {layout.max_gap}")
    b_r, b_p = before_lrot[-c:], before_lpos[-c:]
    a_r, a_p = after_lrot[:c], after_lpos[:c]
    lrot = np.concatenate([b_r, a_r], axis=0)
    lpos = np.concatenate([b_p, a_p], axis=0)
    lrot_c, lpos_c, xf = canonicalize(lrot, lpos, np.asarray(layout.parents), len(b_r) - 1, layout.root, layout.hips)
    img = encode(lrot_c, lpos_c, layout, ref=len(b_r) - 1)
    canvas, mask, gap = place(img[: len(b_r)], img[len(b_r) :], n, layout.canvas)
    return Window(canvas, mask, gap, xf, lpos_c[len(b_r) - 1])


def context_image(window: Window, layout: Layout) -> Array:
    """The AIN input of a window: its real context rows, (2 * context, D)."""
    rows = window.mask[:, 1] > 0.5
    return window.canvas[rows]


def read_transition(window: Window, out_canvas: Array, layout: Layout) -> tuple[Array, Array, Array]:
    """The generator's output canvas -> the transition in the clip's frame.

    out_canvas (T, D) -> lrot (n, J, 4), lpos (n, J, 3), leg world positions (n, 8, 3).
    """
    s, e = window.gap
    return from_canonical(*decode(out_canvas[s:e], layout, window.ref_lpos), window.xf)


def from_canonical(lrot: Array, lpos: Array, legs: Array, xf: Rigid) -> tuple[Array, Array, Array]:
    """Decoded frames lrot (..., n, J, 4), lpos (..., n, J, 3) and leg positions (..., n, 8, 3)
    of windows made in the canonical frames ``xf`` (Rigid (..., 4), (..., 3)) -> the same in
    the clip's frame, the quaternions unrolled along n."""
    inv = xf.inverse()
    lrot, lpos = apply(lrot, lpos, inv)
    legs = Rigid(inv.rot[..., None, None, :], inv.pos[..., None, None, :]).move(legs)
    return quat.unroll(lrot, axis=-3), lpos, legs
