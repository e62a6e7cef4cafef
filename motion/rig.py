"""Any humanoid rig onto the model's skeleton, and generated frames back onto the rig.

Three steps, each a function of arrays:

1. :func:`recognise` maps the clip's joints onto body roles (hips, spine, chest, neck, head,
   and per side shoulder, upper arm, lower arm, hand, upper leg, lower leg, foot, toes). Limb
   joints are found by name (the side and the stem of the name, across the common naming
   conventions), the spine by hierarchy: the hips are the lowest common ancestor of the two
   upper legs and the head, the chest that of the two arms and the head. The model's own
   skeleton goes through the same function, so a role links a clip joint to a model joint.
2. :meth:`Retarget.fit` looks at one key frame of the clip: it finds the up axis (head above
   feet), the scale (leg length), the floor (the lowest ankle), and for each model joint the
   world rotation whose bones point where the clip's bones point, twisted like the model's
   neutral pose. From that pose it keeps a constant rotation offset per joint, clip frame ->
   model frame. Nothing depends on the rig's zero pose or its joint axes.
3. :meth:`Retarget.to_model` and :meth:`Retarget.to_clip` apply the offsets to any frames.
   ``to_clip`` writes the model's world rotations back onto the clip's joints; joints the
   model does not know (a pelvis between hips and legs, twist bones, fingers, props) keep
   their local rotations, interpolated between the two key frames. The key frames go through
   both ways unchanged.

Quaternions are (w, x, y, z), as in :mod:`dmin.motion.quat`; arrays have frames first.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from dmin.motion import fast_rig, jit, quat, rotmat
from dmin.motion.clip import FPS_RTOL, Motion
from dmin.motion.fk_levels import fk, joint_positions, levels, roots
from dmin.motion.image import Layout
from dmin.motion.interp import interpolate_keys
from dmin.motion.kinematics import ancestors, subset_parents, with_ancestors
from dmin.motion.skeleton import leg_length

Array = np.ndarray

LIMBS = {
    "arm": ("shoulder", "upper_arm", "lower_arm", "hand"),
    "leg": ("upper_leg", "lower_leg", "foot", "toes"),
}
CENTRE = ("hips", "spine", "chest", "neck", "head")
SIDES = ("l", "r")
ROLES = (*CENTRE, *(f"{r}_{s}" for s in SIDES for limb in LIMBS.values() for r in limb))
_ROLE_INDEX = {r: i for i, r in enumerate(ROLES)}
REQUIRED = tuple(f"{r}_{s}" for s in SIDES for r in ("upper_leg", "lower_leg", "foot"))

# Name stems (lower case, side and digits removed) -> role; weak stems count only when no
# strong one plays that role on that side (SMPL's "L_Hip" is the upper leg; CMU's "LHipJoint"
# is not, and its stem is "hipjoint").
_STRONG = {
    "thigh": "upper_leg", "upleg": "upper_leg", "upperleg": "upper_leg", "femur": "upper_leg",
    "leg": "lower_leg", "lowerleg": "lower_leg", "loleg": "lower_leg", "calf": "lower_leg",
    "shin": "lower_leg", "knee": "lower_leg", "tibia": "lower_leg",
    "foot": "foot", "ankle": "foot",
    "toe": "toes", "toes": "toes", "toebase": "toes", "ball": "toes",
    "clavicle": "shoulder", "collar": "shoulder", "shoulder": "shoulder",
    "arm": "upper_arm", "upperarm": "upper_arm", "uparm": "upper_arm", "shldr": "upper_arm",
    "humerus": "upper_arm",
    "forearm": "lower_arm", "lowerarm": "lower_arm", "loarm": "lower_arm", "elbow": "lower_arm",
    "hand": "hand", "wrist": "hand",
}  # fmt: skip
_WEAK = {"hip": "upper_leg"}
_PREFIX = re.compile(r"^(mixamorig\d*|cc_base_|bip0*1[ _]?|def[-_]|org[-_]|b_|j_|jnt_|bn_)", re.IGNORECASE)
_TOKEN = re.compile(r"[A-Z]+(?=[A-Z][a-z])|[A-Z]?[a-z]+|[A-Z]+|\d+")
_SIDE_WORDS = {"l": "l", "left": "l", "r": "r", "right": "r"}

# The Bandai skeleton's mean local rotations over its data set: the pose that joints a clip
# lacks (toes, hands) take, and the twist reference for the others. Joints of other model
# skeletons fall back to identity.
NEUTRAL = {
    "Spine": (0.709, 0.7035, -0.0311, 0.0387), "Chest": (0.9994, -0.0078, 0.0108, 0.0309),
    "Neck": (0.999, -0.0132, 0.0025, 0.0417), "Head": (0.9999, -0.0099, 0.001, 0.0011),
    "Shoulder_L": (0.5771, -0.4065, -0.4093, -0.5781), "UpperArm_L": (0.8595, -0.0689, -0.2387, -0.4467),
    "LowerArm_L": (0.904, 0.1452, -0.3955, 0.0726), "Hand_L": (0.9879, 0.0383, 0.0161, 0.1493),
    "Shoulder_R": (0.5813, 0.4343, -0.4099, 0.5527), "UpperArm_R": (0.8654, -0.0524, -0.2497, -0.4313),
    "LowerArm_R": (0.9224, 0.0203, -0.3852, 0.0199), "Hand_R": (0.9818, 0.0548, -0.027, 0.18),
    "UpperLeg_L": (0.0479, -0.0591, 0.0721, -0.9945), "LowerLeg_L": (0.9624, 0.0007, 0.2718, -0.0002),
    "Foot_L": (0.8387, 0.0323, -0.543, -0.0253), "Toes_L": (0.9899, -0.0003, -0.1419, -0.0002),
    "UpperLeg_R": (-0.1197, -0.9916, 0.0133, 0.0465), "LowerLeg_R": (0.9664, 0.0002, 0.2572, 0.0),
    "Foot_R": (0.8413, 0.0495, -0.5383, -0.0096), "Toes_R": (0.989, -0.0005, -0.1476, -0.0003),
    "Hips": (0.7165, -0.0503, 0.0029, 0.6958),
}  # fmt: skip
# The lowest ankle of a Bandai clip sits this fraction of the leg length above the floor.
ANKLE_HEIGHT = 0.1466
# Bones shorter than this fraction of the leg length give no direction (a spine joint placed
# on the pelvis, as Blender metarigs do).
_SHORT = 0.05
UP_AXES = {
    "y": (0.0, 1.0, 0.0), "-y": (0.0, -1.0, 0.0), "z": (0.0, 0.0, 1.0), "-z": (0.0, 0.0, -1.0),
    "x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0),
}  # fmt: skip


class RigError(ValueError):
    """A clip that cannot be mapped onto the model: ``code`` and ``details`` name the joint or
    the number."""

    def __init__(self, code: str, message: str, details: dict | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
        self.details = details or {}


# --------------------------------------------------------------------------- names
def parse_name(name: str) -> tuple[str | None, str]:
    """(side 'l' / 'r' / None, stem) of a joint name: namespace and tool prefixes dropped, the
    side word removed, the rest lower case without separators or digits.

    ``mixamorig:LeftUpLeg`` -> ('l', 'upleg'); ``CC_Base_R_Calf`` -> ('r', 'calf');
    ``thigh.L`` -> ('l', 'thigh'); ``lShin`` -> ('l', 'shin'); ``spine_01`` -> (None, 'spine')."""
    base = re.split(r"[:|]", name)[-1].strip()
    base = _PREFIX.sub("", base)
    tokens = _TOKEN.findall(base)
    side = None
    keep = []
    for k, tok in enumerate(tokens):
        s = _SIDE_WORDS.get(tok.lower())
        # A side word is a whole token at either end ("LeftArm", "thigh_l", "lThigh").
        if s is not None and side is None and k in (0, len(tokens) - 1) and len(tokens) > 1:
            side = s
            continue
        if not tok.isdigit():
            keep.append(tok.lower())
    return side, "".join(keep)


def _depths(parents: Array) -> Array:
    d = np.zeros(len(parents), dtype=np.int64)
    for j in range(1, len(parents)):
        d[j] = d[parents[j]] + 1 if parents[j] >= 0 else 0
    return d


def _lca(parents: Array, joints: list[int]) -> int:
    common = set(ancestors(parents, joints[0]))
    for j in joints[1:]:
        common &= set(ancestors(parents, j))
    return max(common, key=lambda k: len(ancestors(parents, k)))


def _path(parents: Array, top: int, bottom: int) -> list[int]:
    """Joints strictly between ``top`` and its descendant ``bottom``, top first."""
    chain = ancestors(parents, bottom)
    if top not in chain:
        return []
    return chain[1 : chain.index(top)][::-1]


def _limb_roles(names: list[str], parents: Array) -> dict[str, int]:
    depth = _depths(parents)
    parsed = [parse_name(n) for n in names]
    roles: dict[str, int] = {}
    for side in SIDES:
        for limb in LIMBS.values():
            strong = [(j, _STRONG[st]) for j, (s, st) in enumerate(parsed) if s == side and _STRONG.get(st) in limb]
            weak = [
                (j, _WEAK[st])
                for j, (s, st) in enumerate(parsed)
                if s == side and _WEAK.get(st) in limb and all(r != _WEAK[st] for _, r in strong)
            ]
            cands = sorted(strong + weak, key=lambda jr: (depth[jr[0]], jr[0]))
            # Down the limb, roles come in order: a second joint named like a role already
            # taken by its ancestor plays the next role (SMPL: L_Collar, L_Shoulder -> shoulder,
            # upper arm; L_Ankle, L_Foot -> foot, toes).
            nxt = 0
            last = -1
            for j, role in cands:
                k = limb.index(role)
                if last >= 0 and last not in ancestors(parents, j):
                    continue  # another branch (a twist bone's child, a prop)
                if k < nxt:
                    k = nxt if k == nxt - 1 else len(limb)
                if k >= len(limb):
                    continue
                roles[f"{limb[k]}_{side}"] = j
                nxt, last = k + 1, j
    return roles


def _top_of_chain(parents: Array, chest: int, arms: list[int], parsed: list[tuple[str | None, str]]) -> int | None:
    """The last joint of the unsided chain that leaves ``chest`` away from the arms."""
    avoid = set()
    for a in arms:
        avoid.update(ancestors(parents, a))
    j = chest
    while True:
        kids = [k for k in range(len(parents)) if parents[k] == j and k not in avoid and parsed[k][0] is None]
        if not kids:
            return j if j != chest else None
        j = kids[0]


def recognise(names: list[str], parents: Array, forced: dict[str, int] | None = None) -> dict[str, int]:
    """Role -> joint index for the roles this skeleton has (see the module docstring);
    ``forced`` roles (a joint map) replace what the names say.

    Raises RigError ``not_humanoid`` when a leg (upper leg, lower leg, foot on each side) is
    not found."""
    parents = np.asarray(parents)
    roles = _limb_roles(names, parents)
    if forced:
        taken = set(forced.values())
        roles = {r: j for r, j in roles.items() if j not in taken and r not in forced}
        roles.update({r: j for r, j in forced.items() if r not in CENTRE})
    missing = [r for r in REQUIRED if r not in roles]
    if missing:
        raise RigError(
            "not_humanoid",
            f"no humanoid legs found: no joint for {', '.join(missing)} (name the legs with joint_map)",
            {"missing_roles": missing},
        )
    parsed = [parse_name(n) for n in names]
    depth = _depths(parents)
    centre = [j for j in np.argsort(depth, kind="stable") if parsed[j][0] is None]
    head = next((int(j) for j in centre if parsed[j][1] == "head"), None)
    if head is None:
        head = next((int(j) for j in centre if parsed[j][1] == "face"), None)
    if head is None:  # a head of another name: the neck's first child
        neck = next((int(j) for j in centre if parsed[j][1].startswith("neck")), None)
        kids = [] if neck is None else [k for k in range(len(names)) if parents[k] == neck and parsed[k][0] is None]
        head = kids[0] if kids else None
    arms = [roles.get(f"shoulder_{s}", roles.get(f"upper_arm_{s}")) for s in SIDES]
    if head is None and None not in arms:  # no names at all: the end of the chain above the arms
        head = _top_of_chain(parents, _lca(parents, arms), arms, parsed)  # type: ignore[arg-type]
    top = head if head is not None else (_lca(parents, arms) if None not in arms else None)  # type: ignore[arg-type]
    hips = _lca(parents, [roles["upper_leg_l"], roles["upper_leg_r"], *([top] if top is not None else [])])
    roles["hips"] = hips
    if head is not None and head != hips:
        roles["head"] = head
    chest = None
    if None not in arms:
        chest = _lca(parents, [*arms, *([head] if head is not None else [])])  # type: ignore[list-item]
        if chest != hips and hips in ancestors(parents, chest):
            roles["chest"] = chest
        else:
            chest = None
    upper = chest if chest is not None else head
    if upper is not None:
        path = _path(parents, hips, upper)
        if path:
            roles["spine"] = path[0]
    if head is not None and chest is not None:
        path = _path(parents, chest, head)
        neck = next((j for j in path if parsed[j][1].startswith("neck")), path[0] if path else None)
        if neck is not None:
            roles["neck"] = neck
    if forced:
        taken = set(forced.values())
        roles = {r: j for r, j in roles.items() if j not in taken or r in forced}
        roles.update(forced)
    return roles


# --------------------------------------------------------------------------- the model side
@dataclass(frozen=True)
class ModelRig:
    """The model skeleton's roles and neutral pose (built once per layout).

    names (Jm,), parents (Jm,), offsets (Jm, 3); role_of (Jm,) role or ''; neutral (Jm, 4)
    local rotations; n_grot (Jm, 4), n_gpos (Jm, 3) the neutral pose's world transforms; root:
    the trajectory joint (the hips); leg_length: hip -> knee -> ankle."""

    names: tuple[str, ...]
    parents: Array
    offsets: Array
    role_of: tuple[str, ...]
    neutral: Array
    n_grot: Array
    n_gpos: Array
    root: int
    leg_length: float
    bones: Array  # (Jm, Jm, 3): joint m -> joint d in m's frame, neutral pose

    def joint(self, role: str) -> int:
        return self.role_of.index(role) if role in self.role_of else -1


def model_rig(names: tuple[str, ...], parents: tuple[int, ...], offsets: tuple[tuple[float, ...], ...], root: int) -> ModelRig:
    """The :class:`ModelRig` of a model skeleton (memoised: the engine's layout never changes)."""
    return _model_rig(tuple(names), tuple(int(p) for p in parents), tuple(tuple(map(float, o)) for o in offsets), int(root))


@lru_cache(maxsize=8)
def _model_rig(names: tuple[str, ...], parents: tuple[int, ...], offsets: tuple, root: int) -> ModelRig:
    par = np.asarray(parents)
    off = np.asarray(offsets, dtype=np.float64)
    roles = recognise(list(names), par)
    role_of = [""] * len(names)
    for r, j in roles.items():
        role_of[j] = r
    neutral = np.array([NEUTRAL.get(n, (1.0, 0.0, 0.0, 0.0)) for n in names], dtype=np.float64)
    neutral = quat.normalize(neutral)
    g, p = fk(neutral, off, par)
    leg = _leg_length({r: p[j] for r, j in roles.items()})
    bones = quat.inv_mul_vec(g[:, None, :], p[None, :, :] - p[:, None, :])
    return ModelRig(tuple(names), par, off, tuple(role_of), neutral, g, p, root, leg, bones)


def _leg_length(pos: dict[str, Array]) -> float:
    """:func:`motion.skeleton.leg_length` of world positions; pos: role -> (3,)."""
    joints = np.array([[pos[f"{r}_{s}"] for r in ("upper_leg", "lower_leg", "foot")] for s in SIDES])  # (2, 3, 3)
    return float(leg_length(np.diff(joints, axis=1)))


# --------------------------------------------------------------------------- mapping
@dataclass(frozen=True)
class RigMap:
    """Which clip joint plays each model joint.

    clip_of (Jm,) clip joint index, -1 where the clip lacks the model joint; roles: role ->
    clip joint; carried: clip joints no model joint maps to (interpolated between the keys)."""

    clip_of: Array
    roles: dict[str, int]
    carried: tuple[int, ...]
    # Retarget.fit's index sets, per clip skeleton (_fit_tables): the same for every key frame
    _tables: dict[tuple, _FitTables] = field(default_factory=dict, compare=False, repr=False)

    @property
    def present(self) -> Array:
        return self.clip_of >= 0


def map_rig(names: list[str], parents: Array, model: ModelRig, joint_map: dict[str, str] | None = None) -> RigMap:
    """Clip joints -> model joints by role; ``joint_map`` {clip joint: model joint} overrides
    (and may be partial). Raises RigError naming the joint."""
    parents = np.asarray(parents)
    index = {n: j for j, n in enumerate(names)}
    forced: dict[str, int] = {}
    if joint_map:
        unknown = [k for k in joint_map if k not in index]
        if unknown:
            raise RigError("invalid_joint_map", f"joint_map names joints the clip does not have: {unknown[:10]}", {"unknown": unknown[:20]})
        bad = [v for v in joint_map.values() if v not in model.names]
        if bad:
            raise RigError("invalid_joint_map", f"joint_map names joints the model does not have: {bad[:10]}", {"unknown_model_joints": bad[:20]})
        seen: dict[str, str] = {}
        for k, v in joint_map.items():
            if v in seen:
                raise RigError("invalid_joint_map", f"joint_map maps {seen[v]!r} and {k!r} onto one model joint {v!r}", {"model_joint": v, "clip_joints": [seen[v], k]})
            seen[v] = k
            role = model.role_of[model.names.index(v)]
            if role:
                forced[role] = index[k]
    roles = recognise(names, parents, forced)
    by_joint: dict[int, str] = {}
    for r, j in roles.items():
        if j in by_joint:
            raise RigError(
                "invalid_joint_map",
                f"joint {names[j]!r} is mapped onto two model joints ({by_joint[j]}, {r})",
                {"joint": names[j], "roles": [by_joint[j], r]},
            )
        by_joint[j] = r
    clip_of = np.full(len(model.names), -1, dtype=np.int64)
    for m, role in enumerate(model.role_of):
        if role and role in roles:
            clip_of[m] = roles[role]
    # Mapped joints keep the model's ancestry: a model joint's nearest mapped ancestor plays a
    # clip ancestor of the joint's clip joint.
    for m in range(len(model.names)):
        if clip_of[m] < 0:
            continue
        a = int(model.parents[m])
        while a >= 0 and clip_of[a] < 0:
            a = int(model.parents[a])
        if a >= 0 and int(clip_of[a]) not in ancestors(parents, int(clip_of[m]))[1:]:
            raise RigError(
                "hierarchy_mismatch",
                f"{names[clip_of[m]]!r} (as {model.names[m]}) is not below {names[clip_of[a]]!r} (as {model.names[a]})",
                {"joint": names[clip_of[m]], "expected_ancestor": names[clip_of[a]]},
            )
    carried = tuple(j for j in range(len(names)) if j not in by_joint)
    return RigMap(clip_of, dict(roles), carried)


def _two_vector(a1: Array, b1: Array, a2: Array, b2: Array) -> Array:
    """The rotation taking a1 onto b1 exactly and a2 as close to b2 as it can (3-vectors)."""
    r1 = quat.between(a1, b1)
    n = b1 / max(np.linalg.norm(b1), 1e-12)
    x = quat.mul_vec(r1, a2)
    x = x - n * np.dot(x, n)
    y = b2 - n * np.dot(b2, n)
    if np.linalg.norm(x) < 1e-9 or np.linalg.norm(y) < 1e-9:
        return r1
    angle = np.arctan2(np.dot(quat.cross(x, y), n), np.dot(x, y))
    return quat.mul(quat.from_angle_axis(np.asarray(angle), n), r1)


@dataclass
class Retarget:
    """The fitted transfer between one clip skeleton and the model (see the module docstring).

    up: (4,) rotation clip world -> Y-up world; scale: clip units -> model units; floor: the
    vertical shift (model units) that puts the lowest ankle of the model's view where the
    model's data has it (:meth:`ground`);
    offset: (Jm, 4) per model joint, model world rotation = up * clip world rotation * offset;
    the skeleton's index sets (the kept joints, the carrier of the hips, ...) are its rig map's
    (:func:`_fit_tables`)."""

    rig: RigMap
    model: ModelRig
    parents: Array
    up: Array
    scale: float
    floor: float
    offset: Array
    _tables: _FitTables = field(repr=False)
    up_axis: str = "y"

    # ------------------------------------------------------------------ fit
    @classmethod
    def fit(
        cls,
        rig: RigMap,
        model: ModelRig,
        parents: Array,
        key_lrot: Array,
        key_lpos: Array,
        end_sites: dict[int, Array] | None = None,
        has_positions: Array | None = None,
        up: str | None = None,
    ) -> Retarget:
        """From one key frame (Jc, 4), (Jc, 3) of the clip (then :meth:`ground` fixes the floor).
        ``has_positions`` (Jc,) bool: joints whose position channels
        can carry the body (default: the root only). ``up``: 'y', 'z', ... or None (found)."""
        parents = np.asarray(parents)
        roles = rig.roles
        pos_ok = has_positions if has_positions is not None else np.arange(len(parents)) == 0
        t = _fit_tables(rig, model, parents, end_sites, pos_ok)
        keep, col = t.keep, t.col
        g, p = fk(key_lrot[keep], key_lpos[keep], t.sub)
        gpos = {r: p[col[j]] for r, j in roles.items() if j in col}

        if up is None:
            up = _up_axis(gpos)
        if up not in UP_AXES:
            raise RigError("invalid_up_axis", f"up must be one of {sorted(UP_AXES)}, not {up!r}", {"up": up})
        u = quat.between(np.asarray(UP_AXES[up]), np.array([0.0, 1.0, 0.0]))

        leg = _leg_length(gpos)
        if not np.isfinite(leg) or leg < 1e-9:
            raise RigError("degenerate_skeleton", "the legs have zero length; cannot scale the clip to the model")
        scale = model.leg_length / leg

        # World directions of the key pose, in the Y-up world.
        names = list(gpos)
        turned = quat.mul_vec(u, np.stack([gpos[r] for r in names]))
        wpos = dict(zip(names, turned, strict=True))
        ends = t.ends
        end = {}
        if ends:
            k = [col[j] for _, j in ends]
            tips = p[k] + quat.mul_vec(g[k], np.stack([np.asarray(end_sites[j], dtype=float) for _, j in ends]))  # type: ignore[index]
            end = dict(zip([r for r, _ in ends], quat.mul_vec(u, tips), strict=True))
        gm = _fit_pose_fast(model, wpos, end, leg * _SHORT)
        offset = quat.eye((len(model.names),))
        c = t.columns
        offset[c.on] = quat.normalize(quat.inv_mul(quat.mul(u, g[c.cols]), gm[c.on]))
        return cls(rig, model, parents, u, float(scale), 0.0, offset, t, up)

    def ground(self, lrot: Array, lpos: Array) -> Array:
        """Fix the floor from model frames (..., F, Jm, 4), (..., F, Jm, 3) made with
        :meth:`to_model` before it was fixed: their lowest ankle moves to the model's ankle
        height. Returns lpos moved accordingly; later frames of either direction use it."""
        model = self.model
        feet = [model.joint("foot_l"), model.joint("foot_r")]
        low = float(np.min(joint_positions(lrot, lpos, model.parents, feet)[..., 1]))
        shift = ANKLE_HEIGHT * model.leg_length - low
        self.floor += shift
        out = lpos.copy()
        out[..., model.root, 1] += shift
        return out

    # ------------------------------------------------------------------ transfer
    def point_to_model(self, points: Array) -> Array:
        """World points (..., 3) of the clip (its units and up axis) -> the model's world (model
        units, Y up, the floor fixed by :meth:`ground`): where :meth:`to_model` puts the hips."""
        out = quat.mul_vec(self.up, np.asarray(points, dtype=np.float64)) * self.scale
        out[..., 1] += self.floor
        return out

    def proportions(self, key_lrot: Array, key_lpos: Array) -> Array:
        """The model's offsets (Jm, 3) with the clip's bones: for each mapped model joint whose
        parent is mapped too, the vector between the two clip joints at the key frame (Jc, 4),
        (Jc, 3), in model units and in the model parent's frame; the model's own elsewhere.
        The offset between two joints' world rotations is constant, so model frames from
        :meth:`to_model` with these offsets put the mapped joints where the clip has them in
        every frame (as long as the clip joints carried between them hold their key pose):
        what a leg solve on the model skeleton must see to keep the client's feet still."""
        model, clip_of, keep, col = self.model, self.rig.clip_of, self._keep, self._tables.col
        _, p = fk(key_lrot[keep], key_lpos[keep], self._sub_parents)
        at = self.point_to_model(p)  # (K, 3)
        r, q = self.kept_to_model(key_lrot[keep], key_lpos[keep])
        g, _ = fk(r, q, model.parents)
        off = model.offsets.copy()
        par = model.parents
        on = [m for m in range(len(par)) if par[m] >= 0 and clip_of[m] >= 0 and clip_of[par[m]] >= 0]
        if on:
            bone = at[[col[int(clip_of[m])] for m in on]] - at[[col[int(clip_of[par[m]])] for m in on]]
            off[on] = quat.inv_mul_vec(g[par[on]], bone)
        return off

    @property
    def carrier(self) -> int:
        """The clip joint whose position channels carry the hips."""
        return self._tables.carrier

    @property
    def _keep(self) -> list[int]:
        return self._tables.keep

    @property
    def _sub_parents(self) -> Array:
        return self._tables.sub

    @property
    def _cols(self) -> _Columns:
        """The index sets of the compiled transfers (:class:`_Columns`)."""
        return self._tables.columns

    @property
    def keep(self) -> list[int]:
        """The clip joints the transfer reads: the mapped joints and their ancestors (sorted)."""
        return self._keep

    def to_model(self, lrot: Array, lpos: Array) -> tuple[Array, Array]:
        """Clip frames lrot (..., F, Jc, 4), lpos (..., F, Jc, 3) -> the model skeleton's
        lrot (..., F, Jm, 4), lpos (..., F, Jm, 3) in model units, Y up."""
        return self.kept_to_model(lrot[..., self._keep, :], lpos[..., self._keep, :])

    def kept_to_model(self, lrot: Array, lpos: Array) -> tuple[Array, Array]:
        """:meth:`to_model` of the :attr:`keep` joints only: lrot (..., F, K, 4), lpos (..., F, K, 3)."""
        model, clip_of, c = self.model, self.rig.clip_of, self._cols
        if jit.ENABLED:
            shape, jm = lrot.shape[:-2], len(model.names)
            r, p = fast_rig.to_model(_f64(lrot, 4), _f64(lpos, 3), self._sub_parents, self.up, self.offset, c.mcol,
                                     model.parents, model.neutral, model.offsets, model.root, c.above, c.hips,
                                     self.scale, self.floor)  # fmt: skip
            return r.reshape(*shape, jm, 4), p.reshape(*shape, jm, 3)
        g, p = fk(lrot, lpos, self._sub_parents)
        jm = len(model.names)
        shape = lrot.shape[:-2]
        grot = np.empty((*shape, jm, 4))
        grot[..., c.on, :] = quat.mul(quat.mul(self.up, g[..., c.cols, :]), self.offset[c.on])
        # Joints the clip lacks hang from their parents in the neutral pose.
        for idx, par in levels(model.parents):
            free = clip_of[idx] < 0
            if free.any():
                grot[..., idx[free], :] = quat.mul(grot[..., par[free], :], model.neutral[idx[free]])
        for r in roots(model.parents):
            if clip_of[r] < 0:
                grot[..., r, :] = quat.eye()
        out_rot = grot.copy()
        kids = np.flatnonzero(model.parents >= 0)
        out_rot[..., kids, :] = quat.inv_mul(grot[..., model.parents[kids], :], grot[..., kids, :])
        out_rot = quat.normalize(out_rot)
        out_pos = np.broadcast_to(model.offsets, (*shape, jm, 3)).copy()
        root = model.root
        hips = quat.mul_vec(self.up, p[..., c.hips, :]) * self.scale
        hips[..., 1] += self.floor
        # The model's joints above its root stay at their offsets with identity rotations.
        above = ancestors(model.parents, root)[1:]
        out_pos[..., root, :] = hips - sum((model.offsets[a] for a in above), np.zeros(3))
        for a in above:
            out_rot[..., a, :] = quat.eye()
        return out_rot, out_pos

    def to_clip(self, lrot: Array, lpos: Array, key0: tuple[Array, Array], key1: tuple[Array, Array], u: Array) -> tuple[Array, Array]:
        """Model frames lrot (F, Jm, 4), lpos (F, Jm, 3) -> the clip's lrot (F, Jc, 4), lpos
        (F, Jc, 3). Joints no model joint maps to take their local transforms from the key frames
        key0 and key1 ((Jc, 4), (Jc, 3)) interpolated at ``u`` (F,) in [0, 1]."""
        out_rot, out_pos = interpolate_keys(key0, key1, u)
        out_rot[:, self._keep], out_pos[:, self._keep] = self.to_clip_kept(lrot, lpos, key0, key1, u)
        return out_rot, out_pos

    def to_clip_kept(self, lrot: Array, lpos: Array, key0: tuple[Array, Array], key1: tuple[Array, Array], u: Array) -> tuple[Array, Array]:
        """:meth:`to_clip` of the :attr:`keep` joints only: (F, K, 4), (F, K, 3). The other
        clip joints are :func:`interpolate_keys` of the key frames."""
        model, c = self.model, self._cols
        if jit.ENABLED:
            k = self._keep
            keys = (np.ascontiguousarray(a[k], dtype=np.float64) for a in (*key0, *key1))
            return fast_rig.to_clip(_f64(lrot, 4), _f64(lpos, 3), model.parents, *keys, np.ascontiguousarray(u, dtype=np.float64),
                                    c.plays, self._sub_parents, self.up, self.offset, model.root, self.floor, self.scale,
                                    c.chain, c.carrier, c.carrier_parent)  # fmt: skip
        mg, mp = fk(lrot, lpos, model.parents)
        keep, sub = self._keep, self._sub_parents
        local, out_pos = interpolate_keys((key0[0][keep], key0[1][keep]), (key1[0][keep], key1[1][keep]), u)
        plays = c.plays  # for each kept clip joint, the model joint it plays (-1: none, it keeps its local)
        on = np.flatnonzero(plays >= 0)
        want = np.empty((len(lrot), len(keep), 4))
        want[:, on] = quat.mul(quat.mul(quat.inv(self.up), mg[:, plays[on]]), quat.inv(self.offset[plays[on]]))
        # The loop runs on matrices (one matmul a level where quaternions take dozens of calls).
        w, lm = rotmat.from_quat(want), rotmat.from_quat(local)
        g = np.empty_like(w)
        for r in roots(sub):
            g[:, r] = w[:, r] if plays[r] >= 0 else lm[:, r]
            lm[:, r] = g[:, r]
        for idx, par in levels(sub):
            hit = plays[idx] >= 0
            i, pi = idx[hit], par[hit]
            g[:, i] = w[:, i]
            lm[:, i] = rotmat.t(g[:, pi]) @ w[:, i]
            i, pi = idx[~hit], par[~hit]
            g[:, i] = g[:, pi] @ lm[:, i]
        local = rotmat.to_quat(lm)
        # The hips' world position, through the joint whose position channels carry it: down
        # the chain from the root with the world rotations the loop found.
        target = mp[:, model.root].copy()
        target[:, 1] -= self.floor
        target = quat.mul_vec(quat.inv(self.up), target / self.scale)
        at = out_pos[:, c.chain[0]]
        for a, k in zip(c.chain, c.chain[1:], strict=False):
            at = at + rotmat.apply(g[:, a], out_pos[:, k])
        delta = target - at
        if c.carrier_parent >= 0:
            delta = rotmat.apply_t(g[:, c.carrier_parent], delta)
        out_pos[:, c.carrier] += delta
        return local, out_pos


def _up_axis(gpos: dict[str, Array]) -> str:
    """The world axis from the feet to the head (or the highest spine joint found)."""
    feet = (gpos["foot_l"] + gpos["foot_r"]) / 2.0
    top = next((gpos[r] for r in ("head", "neck", "chest", "spine") if r in gpos), gpos["hips"])
    v = top - feet
    if np.linalg.norm(v) < 1e-9:
        raise RigError("degenerate_skeleton", "the head and the feet are at one point; cannot find the up axis")
    axis = int(np.argmax(np.abs(v)))
    return ("-" if v[axis] < 0 else "") + "xyz"[axis]


def up_axis(rig: RigMap, parents: Array, lrot: Array, lpos: Array) -> str:
    """The up axis of one frame lrot (Jc, 4), lpos (Jc, 3) of a clip, found as Retarget.fit does."""
    roles = {r: rig.roles[r] for r in ("foot_l", "foot_r", "head", "neck", "chest", "spine", "hips") if r in rig.roles}
    keep = with_ancestors(np.asarray(parents), list(roles.values()))
    _, p = fk(lrot[keep], lpos[keep], subset_parents(np.asarray(parents), keep))
    col = {j: k for k, j in enumerate(keep)}
    return _up_axis({r: p[col[j]] for r, j in roles.items()})


def same_rest_pose(lpos: Array, model: ModelRig, cos: float = 0.995) -> bool:
    """Whether a clip already in the model's joint order (lpos (Jm, 3), one frame) has the
    model's zero-pose convention: every bone along the model's bone, in the parent's frame."""
    a = np.asarray(lpos, dtype=np.float64)
    b = model.offsets
    na, nb = np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1)
    long = nb > _SHORT * model.leg_length * 0.1
    long[ancestors(model.parents, model.root)] = False  # the trajectory, not a bone
    c = (a[long] * b[long]).sum(-1) / np.maximum(na[long] * nb[long], 1e-12)
    return bool(np.all(c > cos))


def retarget_clip(m: Motion, layout: Layout, fps: float = 30.0, joint_map: dict[str, str] | None = None) -> tuple[Array, Array, Array]:
    """A whole clip of any humanoid rig on the model's skeleton at ``fps``: lrot (F', Jm, 4),
    lpos (F', Jm, 3) in model units, and present (Jm,) bool, the model joints the clip has.
    Its first frame is the key frame of the fit; its lowest ankle is the floor."""
    from dmin.motion.resample import resample

    model = model_rig(layout.names, layout.parents, layout.offsets, layout.root)
    rig = map_rig(list(m.names), m.parents, model, joint_map)
    lrot, lpos = m.lrot, m.lpos
    if abs(m.fps - fps) > FPS_RTOL * fps:
        at = np.arange(0.0, m.num_frames - 1 + 1e-9, m.fps / fps)
        lrot, lpos = resample(lrot, lpos, at)
    pos_ok = m.position_mask()
    rt = Retarget.fit(rig, model, m.parents, lrot[0], lpos[0], m.end_sites, pos_ok)
    r, p = rt.to_model(lrot, lpos)
    return quat.unroll(r, axis=0), rt.ground(r, p), rig.present


def _f64(a: Array, width: int) -> Array:
    """a (..., K, width) as one C-contiguous float64 block (N, K, width), the kernels' input."""
    a = np.asarray(a, dtype=np.float64)
    return np.ascontiguousarray(a.reshape(-1, *a.shape[-2:]) if a.ndim != 3 else a)


@dataclass(frozen=True)
class _Columns:
    """A fitted transfer's index sets for the kernels of :mod:`dmin.motion.fast_rig`: mcol (Jm,)
    the kept column of each model joint (-1: none); above (Jm,) the model's joints above its
    root; hips: the hips' kept column; plays (K,) the model joint each kept joint plays (-1:
    none); chain: kept columns from the root down to the hips; carrier: the column that carries
    the hips, carrier_parent its parent's (-1: a root); on: the mapped model joints, cols: their
    kept columns (mcol[on])."""

    mcol: Array
    above: Array
    hips: int
    plays: Array
    chain: Array
    carrier: int
    carrier_parent: int
    on: Array
    cols: Array


@dataclass(frozen=True)
class _FitTables:
    """What :meth:`Retarget.fit` reads of a clip skeleton, whatever its key frame: keep (the
    mapped joints with their ancestors), sub (their parents array), col (clip joint -> kept
    column), ends (role, joint) of the mapped joints with End Sites, carrier (the joint whose
    position channels carry the hips) and the transfers' columns (:class:`_Columns`)."""

    model: ModelRig
    keep: list[int]
    sub: Array
    col: dict[int, int]
    ends: list[tuple[str, int]]
    carrier: int
    columns: _Columns


def _fit_tables(rig: RigMap, model: ModelRig, parents: Array, end_sites: dict[int, Array] | None, pos_ok: Array) -> _FitTables:
    """:class:`_FitTables`, memoised on ``rig`` per hierarchy, End Site joints and position
    channels (a rig map is made for one model: a table of another model is made again)."""
    key = (parents.tobytes(), tuple(sorted(end_sites)) if end_sites else (), np.asarray(pos_ok, dtype=bool).tobytes())
    got = rig._tables.get(key)
    if got is not None and got.model is model:
        return got
    keep = with_ancestors(parents, [j for j in rig.clip_of if j >= 0])
    col = {j: k for k, j in enumerate(keep)}
    ends = [(r, j) for r, j in rig.roles.items() if end_sites and j in end_sites and j in col]
    carrier = int(next((a for a in ancestors(parents, rig.roles["hips"]) if pos_ok[a]), 0))
    sub = subset_parents(parents, keep)
    got = _FitTables(model, keep, sub, col, ends, carrier, _columns(rig, model, parents, sub, col, carrier))
    if len(rig._tables) >= 16:  # a map serves one skeleton: a few layouts of channels at most
        rig._tables.clear()
    rig._tables[key] = got
    return got


def _columns(rig: RigMap, model: ModelRig, parents: Array, sub: Array, col: dict[int, int], carrier: int) -> _Columns:
    mcol = np.array([col[int(c)] if c >= 0 else -1 for c in rig.clip_of], dtype=np.int64)
    plays = np.full(len(col), -1, dtype=np.int64)
    on = np.flatnonzero(mcol >= 0)
    plays[mcol[on]] = on
    above = np.zeros(len(model.names), dtype=np.bool_)
    above[ancestors(model.parents, model.root)[1:]] = True
    hips = col[rig.roles["hips"]]
    chain = np.array(ancestors(sub, hips)[::-1], dtype=np.int64)
    par = int(parents[carrier])
    return _Columns(mcol, above, hips, plays, chain, col[carrier], col[par] if par >= 0 else -1, on, mcol[on])


@lru_cache(maxsize=256)
def _fit_program(role_of: tuple[str, ...], parents: tuple[int, ...], wroles: frozenset[str], eroles: frozenset[str]) -> tuple[Array, ...]:
    """:func:`_fit_pose`'s decisions that depend only on the model's roles and hierarchy and on
    which roles the key frame has (wroles: positions; eroles: End Sites), as the index arrays of
    :func:`dmin.motion.fast_rig.fit_pose`. Points: row i is the position of ROLES[i], row
    len(ROLES) + i the End Site of ROLES[i]."""

    def joint(role: str) -> int:  # ModelRig.joint
        return role_of.index(role) if role in role_of else -1

    jm, nr, w = len(role_of), len(ROLES), _ROLE_INDEX
    kind = np.zeros(jm, dtype=np.int64)
    cstart, cand_d, cand_i0, cand_i1 = [0], [], [], []
    cand_thr: list[float] = []
    bend = np.full((jm, 3), -1, dtype=np.int64)
    pstart, pair_i, pair_d = [0], [], []
    dflt_i = np.full((jm, 2), -1, dtype=np.int64)
    dflt_d = np.full((jm, 2), -1, dtype=np.int64)

    def add(d: int, i0: int, i1: int, thr: float) -> None:
        cand_d.append(d)
        cand_i0.append(i0)
        cand_i1.append(i1)
        cand_thr.append(thr)

    def chain(m: int, roles: tuple[str, ...]) -> None:  # _fit_pose's first()
        r0 = role_of[m]
        if r0 not in wroles:
            return
        for r in roles:
            d = joint(r)
            if d < 0:
                continue
            if r in wroles:
                add(d, w[r0], w[r], 1.0)
            elif r0 in eroles:
                add(d, w[r0], nr + w[r0], 1.0)

    for m in range(jm):
        role = role_of[m]
        if parents[m] >= 0 and role in ("hips", "chest") and role in wroles:
            kind[m] = 1
            chain(m, ("spine", "chest", "neck", "head") if role == "hips" else ("neck", "head"))
            limb = LIMBS["leg"] if role == "hips" else LIMBS["arm"]
            for r in limb:
                e = (f"{r}_l", f"{r}_r")
                if all(x in wroles and joint(x) >= 0 for x in e):
                    pair_i.append((w[e[0]], w[e[1]]))
                    pair_d.append((joint(e[0]), joint(e[1])))
            e = (f"{limb[0]}_l", f"{limb[0]}_r")
            if all(x in wroles and joint(x) >= 0 for x in e):
                dflt_i[m] = (w[e[0]], w[e[1]])
                dflt_d[m] = (joint(e[0]), joint(e[1]))
        elif parents[m] >= 0 and role in _NEXT:
            kind[m] = 2
            chain(m, _NEXT[role])
            d = joint(_NEXT[role][0])
            if role in eroles and d >= 0:
                add(d, w[role], nr + w[role], 0.2)
            tip = _BEND.get(role)
            if tip is not None and joint(tip) >= 0 and tip in wroles:
                bend[m] = (joint(tip), w[role], w[tip])
        cstart.append(len(cand_d))
        pstart.append(len(pair_d))
    ints = [np.asarray(x, dtype=np.int64) for x in (cstart, cand_d, cand_i0, cand_i1)]
    pairs = [np.asarray(x, dtype=np.int64).reshape(-1, 2) for x in (pair_i, pair_d)]
    return (kind, *ints, np.asarray(cand_thr, dtype=np.float64), bend[:, 0].copy(), bend[:, 1].copy(), bend[:, 2].copy(),
            np.asarray(pstart, dtype=np.int64), *pairs, dflt_i, dflt_d)  # fmt: skip


def _fit_pose_fast(model: ModelRig, wpos: dict[str, Array], end: dict[str, Array], short: float) -> Array:
    """:func:`_fit_pose` through :func:`dmin.motion.fast_rig.fit_pose` (tested against it)."""
    prog = _fit_program(model.role_of, tuple(int(p) for p in model.parents), frozenset(wpos), frozenset(end))
    nr = len(ROLES)
    points = np.zeros((2 * nr, 3))
    w = _ROLE_INDEX
    if wpos:
        points[[w[r] for r in wpos]] = np.stack(list(wpos.values()))
    if end:
        points[[nr + w[r] for r in end]] = np.stack(list(end.values()))
    return fast_rig.fit_pose(points, float(short), model.parents, model.neutral, model.bones, model.n_grot, *prog)


def _fit_pose(model: ModelRig, wpos: dict[str, Array], end: dict[str, Array], short: float) -> Array:
    """The model's world rotations (Jm, 4) whose bones point along the clip's (wpos: role ->
    world position in the Y-up world; end: role -> the End Site of that joint), twisted like
    the neutral pose where the bones leave the twist open. The reference of
    :func:`_fit_pose_fast`, which the fit runs."""
    jm = len(model.names)
    role_of = model.role_of
    gm = np.empty((jm, 4))

    def vec(m: int, d: int) -> Array:  # model bone m -> d in m's frame, neutral pose
        return model.bones[m, d]

    def clip_dir(r0: str, r1: str) -> Array | None:
        if r0 not in wpos:
            return None
        b = wpos.get(r1, end.get(r0) if r1 not in wpos else None)
        if b is None:
            return None
        v = b - wpos[r0]
        return v if np.linalg.norm(v) > short else None

    def first(m: int, chain: tuple[str, ...]) -> tuple[int, Array] | None:
        for r in chain:
            d = model.joint(r)
            if d >= 0:
                v = clip_dir(role_of[m], r)
                if v is not None:
                    return d, v
        return None

    nxt = _NEXT
    for r in roots(model.parents):
        gm[r] = model.neutral[r]
    # One depth level at a time: a level's joints depend only on their parents.
    for idx, par in levels(model.parents):
        default = quat.mul(gm[par], model.neutral[idx])
        g = default.copy()
        rows: list[int] = []
        a: list[Array] = []
        b: list[Array] = []
        bend: list[tuple[int, Array, Array]] = []  # (row, model vector to the limb's end, clip's)
        for k, m in enumerate(idx):
            role = role_of[m]
            if role in ("hips", "chest") and role in wpos:
                g[k] = _centre(model, m, role, default[k], wpos, first, short)
            elif role in nxt:
                hit = first(m, nxt[role])
                if hit is None and role in end:
                    d = model.joint(nxt[role][0])
                    v = end[role] - wpos[role]
                    hit = (d, v) if d >= 0 and np.linalg.norm(v) > short * 0.2 else None
                if hit is None:
                    continue
                rows.append(k)
                a.append(vec(m, hit[0]))
                b.append(hit[1])
                tip = _BEND.get(role)
                if tip is not None and model.joint(tip) >= 0 and tip in wpos:
                    bend.append((len(rows) - 1, vec(m, model.joint(tip)), wpos[tip] - wpos[role]))
        if rows:
            d0 = default[rows]
            bone = np.stack(b)
            sw = quat.mul(quat.between(quat.mul_vec(d0, np.stack(a)), bone), d0)
            if bend:
                sel = [r for r, _, _ in bend]
                sw[sel] = _bend_twist(sw[sel], bone[sel], np.stack([v for _, v, _ in bend]), np.stack([w for _, _, w in bend]))
            g[rows] = sw
        gm[idx] = quat.normalize(g)
    return gm


def _centre(model: ModelRig, m: int, role: str, default: Array, wpos: dict[str, Array], first, short: float) -> Array:  # type: ignore[no-untyped-def]
    """The hips' or the chest's world rotation: the left-right line of the legs (arms) and the
    direction up the spine."""
    # The first pair of limb joints that stand apart (a metarig puts both shoulders on the neck).
    limb = LIMBS["leg"] if role == "hips" else LIMBS["arm"]
    ends = [f"{limb[0]}_l", f"{limb[0]}_r"]
    for r in limb:
        e = [f"{r}_{s}" for s in SIDES]
        if all(x in wpos and model.joint(x) >= 0 for x in e) and np.linalg.norm(wpos[e[0]] - wpos[e[1]]) > short:
            ends = e
            break
    up = first(m, ("spine", "chest", "neck", "head") if role == "hips" else ("neck", "head"))
    if all(r in wpos and model.joint(r) >= 0 for r in ends):
        a1 = model.bones[m, model.joint(ends[0])] - model.bones[m, model.joint(ends[1])]
        b1 = wpos[ends[0]] - wpos[ends[1]]
        if up is not None:
            return _two_vector(a1, b1, model.bones[m, up[0]], up[1])
        y = np.array([0.0, 1.0, 0.0])
        return _two_vector(a1, b1, quat.inv_mul_vec(model.n_grot[m], y), y)
    if up is not None:
        return quat.mul(quat.between(quat.mul_vec(default, model.bones[m, up[0]]), up[1]), default)
    return default


_NEXT = {
    "spine": ("chest", "neck", "head"), "chest": ("neck", "head"), "neck": ("head",),
    **{f"{a}_{s}": (f"{b}_{s}",) for s in SIDES for limb in LIMBS.values() for a, b in zip(limb, limb[1:], strict=False)},
}  # fmt: skip
# Upper limbs and the end of their hinge: the knee and the elbow bend in the clip's plane.
_BEND = {f"{a}_{s}": f"{b}_{s}" for s in SIDES for a, b in (("upper_leg", "foot"), ("upper_arm", "hand"))}


def _bend_twist(g: Array, axis: Array, a: Array, b: Array) -> Array:
    """Upper limbs g (K, 4), their bones ``axis`` (K, 3) in the world, twisted about the bone so
    that the limb's end, ``a`` (K, 3) in the joint's frame, leaves the bone on the side of the
    clip's ``b`` (K, 3): where both the clip's limb and the neutral one are bent."""
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    a2 = quat.mul_vec(g, a)
    x = a2 - axis * np.sum(a2 * axis, axis=-1, keepdims=True)
    y = b - axis * np.sum(b * axis, axis=-1, keepdims=True)
    # Straight limbs leave the plane open: keep the neutral twist.
    bent = (np.linalg.norm(x, axis=-1) >= 0.2 * np.linalg.norm(a2, axis=-1)) & (
        np.linalg.norm(y, axis=-1) >= 0.2 * np.linalg.norm(b, axis=-1)
    )
    angle = np.arctan2(np.sum(quat.cross(x, y) * axis, axis=-1), np.sum(x * y, axis=-1))
    return quat.mul(quat.from_angle_axis(np.where(bent, angle, 0.0), axis), g)
