"""Armature <-> clip: what the add-on sends to the service and what it keys from the answer.

The service speaks BVH's convention: Y up, every joint's rest orientation the identity, a
joint's local rotation in its parent's frame, local positions in the parent's frame. Blender
bones have rest orientations of their own (``bone.matrix_local``), are posed by a basis
(``location``, rotation) relative to that rest, and Blender's world is Z up. For each bone

    A_b = W @ R_b                         (W: world -> clip rotation, R_b: the bone's rest rotation)
    local rotation  L_b = A_b q_b A_b^-1   (q_b: the pose bone's basis rotation)
    local position  p_b = o_b + s A_b l_b  (l_b: the basis location, o_b: the clip OFFSET)

where clip space is ``CLIP_FROM_WORLD @ armature.matrix_world`` (W its rotation, s its uniform
scale). This is exactly the inverse of Blender's own BVH importer, so a Bandai BVH imported
into Blender comes back as the numbers in the file (in Blender units), and keys written from an
answer play back the answer. Constraints, drivers, bone scale and non-default inheritance
(``use_inherit_rotation`` off, ...) are not modelled: the basis is taken as the whole pose.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any

import bpy
from bpy_extras import anim_utils
from bpy_extras.io_utils import axis_conversion
from mathutils import Euler, Matrix, Quaternion, Vector

# Blender world (Z up, -Y forward) -> BVH (Y up, +Z forward): the inverse of the BVH importer's
# default axis conversion (forward -Z, up Y).
CLIP_FROM_WORLD: Matrix = axis_conversion(from_forward="Y", from_up="Z", to_forward="-Z", to_up="Y").to_4x4()
WORLD_FROM_CLIP: Matrix = CLIP_FROM_WORLD.inverted()

EULER_ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")
POSITION_CHANNELS = ["Xposition", "Yposition", "Zposition"]
ROTATION_CHANNELS = ["Zrotation", "Xrotation", "Yrotation"]
_BONE_PATH = re.compile(r'^pose\.bones\["((?:[^"\\]|\\.)*)"\]\.(\w+)$')


class RigError(ValueError):
    """The armature or an action cannot be turned into a clip."""


@dataclass
class Rig:
    """One armature's rest data in clip space, bones parents first."""

    object_name: str
    names: list[str]
    parents: list[int]
    rest: list[Quaternion]  # A_b
    offsets: list[Vector]  # o_b (clip units)
    scale: float  # s
    connected: list[bool]
    end_sites: dict[int, Vector] = field(default_factory=dict)

    def index(self) -> dict[str, int]:
        return {n: i for i, n in enumerate(self.names)}


@dataclass
class Sampled:
    """An action evaluated at integer frames: basis and clip-space locals, per frame and bone."""

    action_name: str
    frames: list[int]
    basis_loc: list[list[Vector]]
    basis_rot: list[list[Quaternion]]
    has_loc: list[bool]  # bones whose location the action animates
    rot: list[list[Quaternion]]  # L_b
    pos: list[list[Vector]]  # p_b


def _clip_transform(ob: bpy.types.Object) -> tuple[Vector, Quaternion, float]:
    t, w, sc = (CLIP_FROM_WORLD @ ob.matrix_world).decompose()
    s = (sc.x + sc.y + sc.z) / 3.0
    if s <= 0 or max(abs(sc.x - s), abs(sc.y - s), abs(sc.z - s)) > 1e-4 * s:
        raise RigError(f"{ob.name}: the armature's scale {tuple(round(v, 4) for v in sc)} is not uniform; "
                       "apply it first (Object > Apply > Scale)")
    return t, w, s


def build_rig(ob: bpy.types.Object) -> Rig:
    """Rest data of armature object ``ob`` (all its bones)."""
    if ob is None or ob.type != "ARMATURE":
        raise RigError("select an armature")
    bones = ob.data.bones
    roots = [b for b in bones if b.parent is None]
    if not roots:
        raise RigError(f"{ob.name} has no bones")
    if len(roots) > 1:
        raise RigError(f"{ob.name} has {len(roots)} root bones ({', '.join(b.name for b in roots[:5])}); "
                       "a clip needs one: parent the others to a single root bone")
    t, w, s = _clip_transform(ob)
    names: list[str] = []
    parents: list[int] = []
    order: list[Any] = []
    stack = [(roots[0], -1)]
    while stack:  # depth first, children in Blender's order: parents always come first
        b, p = stack.pop()
        parents.append(p)
        names.append(b.name)
        order.append(b)
        me = len(order) - 1
        stack.extend((c, me) for c in reversed(b.children))
    rest, offsets, connected = [], [], []
    end_sites: dict[int, Vector] = {}
    for k, b in enumerate(order):
        r = b.matrix_local.to_quaternion()
        rest.append((w @ r).normalized())
        if parents[k] < 0:
            offsets.append(t + s * (w @ b.head_local))
        else:
            offsets.append(s * (w @ (b.head_local - order[parents[k]].head_local)))
        connected.append(bool(b.use_connect))
        if not b.children:
            end_sites[k] = s * (w @ (b.tail_local - b.head_local))
    return Rig(ob.name, names, parents, rest, offsets, s, connected, end_sites)


# ----------------------------------------------------------------------------- actions


def action_range(action: bpy.types.Action) -> tuple[int, int]:
    f0, f1 = action.frame_range
    return int(round(f0)), max(int(round(f0)), int(round(f1)))


def _channelbag(action: bpy.types.Action, ob: bpy.types.Object | None) -> Any:
    """The F-curves of ``action`` meant for ``ob``: its assigned slot if it has one, else the
    first object slot (Blender 4.4+ slotted actions)."""
    slot = None
    ad = ob.animation_data if ob is not None else None
    if ad is not None and ad.action == action and ad.action_slot is not None:
        slot = ad.action_slot
    if slot is None:
        for sl in action.slots:
            if sl.target_id_type in ("OBJECT", "UNSPECIFIED"):
                slot = sl
                break
    if slot is None:
        return None
    return anim_utils.action_get_channelbag_for_slot(action, slot)


def bone_curves(action: bpy.types.Action, ob: bpy.types.Object | None) -> dict[str, dict[tuple[str, int], Any]]:
    """{bone name: {(property, array index): fcurve}}."""
    cb = _channelbag(action, ob)
    out: dict[str, dict[tuple[str, int], Any]] = {}
    if cb is None:
        return out
    for fc in cb.fcurves:
        m = _BONE_PATH.match(fc.data_path)
        if m is None:
            continue
        name = re.sub(r"\\(.)", r"\1", m.group(1))
        out.setdefault(name, {})[(m.group(2), fc.array_index)] = fc
    return out


def owner_of(action: bpy.types.Action, prefer: bpy.types.Object | None = None) -> bpy.types.Object | None:
    """An armature that plays ``action`` (as its action or in an NLA strip), ``prefer`` first.

    Each BVH import makes its own armature, whose rest pose holds that file's OFFSETs (Bandai's
    Hips OFFSET differs from file to file by metres): an action means what it shows on *its*
    armature, not on another one."""
    cands = [prefer] if prefer is not None else []
    cands += [o for o in bpy.data.objects if o.type == "ARMATURE" and o is not prefer]
    for o in cands:
        ad = o.animation_data
        if ad is None:
            continue
        if ad.action == action:
            return o
        for tr in ad.nla_tracks:
            if any(st.action == action for st in tr.strips):
                return o
    return None


def _rotation_source(props: dict[tuple[str, int], Any], mode: str) -> str | None:
    have = {p for p, _ in props}
    prefer = {"QUATERNION": "rotation_quaternion", "AXIS_ANGLE": "rotation_axis_angle"}.get(mode, "rotation_euler")
    for p in (prefer, "rotation_quaternion", "rotation_euler", "rotation_axis_angle"):
        if p in have:
            return p
    return None


def keyframes_between(action: bpy.types.Action, ob: bpy.types.Object | None, lo: int, hi: int | None,
                      bones: list[str] | None = None, prop: str | None = None) -> list[int]:
    """The frames (rounded, sorted, each once) strictly between ``lo`` and ``hi`` (None: no upper
    end) at which ``action`` has a keyframe on a bone's F-curve; only ``bones`` and only the
    property ``prop`` ("location", ...) when given."""
    out: set[int] = set()
    for name, props in bone_curves(action, ob).items():
        if bones is not None and name not in bones:
            continue
        for (p, _), fc in props.items():
            if prop is not None and p != prop:
                continue
            for kp in fc.keyframe_points:
                f = int(round(kp.co[0]))
                if f > lo and (hi is None or f < hi):
                    out.add(f)
    return sorted(out)


def moving_joint(s: Sampled, positions: list[bool]) -> int:
    """The bone whose clip-space position is the service's trajectory (the first joint whose
    position channels move, as the service finds it; the hips of most rigs), else the root."""
    for j in range(len(positions)):
        if j == 0 or positions[j]:
            column = [fr[j] for fr in s.pos]
            if any((v - column[0]).length > 1e-6 for v in column):
                return j
    return 0


def clip_position(rig: Rig, rot: list[Quaternion], pos: list[Vector], j: int) -> Vector:
    """Clip-space position of bone ``j`` in one sampled pose (clip-space locals): forward
    kinematics through its ancestors, as the service computes the trajectory."""
    chain = []
    k = j
    while k >= 0:
        chain.append(k)
        k = rig.parents[k]
    chain.reverse()
    p, q = pos[chain[0]].copy(), rot[chain[0]].copy()
    for k in chain[1:]:
        p = p + q @ pos[k]
        q = q @ rot[k]
    return p


def sample(action: bpy.types.Action, ob: bpy.types.Object, rig: Rig, frames: list[int] | None = None) -> Sampled:
    """``action`` as the armature ``ob`` (described by ``rig``) plays it, frame by frame (at
    ``frames`` when given, else at every frame of its range).

    F-curves are evaluated directly (no scene frame changes); a channel the action does not
    animate stays at its rest value."""
    curves = bone_curves(action, ob)
    if not any(n in curves for n in rig.names):
        raise RigError(f"action {action.name!r} animates none of the bones of {ob.name}")
    if frames is None:
        f0, f1 = action_range(action)
        frames = list(range(f0, f1 + 1))
    has_loc = [any(p == "location" for p, _ in curves.get(n, {})) for n in rig.names]
    pose_bones = ob.pose.bones
    basis_loc: list[list[Vector]] = []
    basis_rot: list[list[Quaternion]] = []
    rot: list[list[Quaternion]] = []
    pos: list[list[Vector]] = []
    plan = []
    for j, name in enumerate(rig.names):
        props = curves.get(name, {})
        pb = pose_bones.get(name)
        mode = pb.rotation_mode if pb is not None else "QUATERNION"
        src = _rotation_source(props, mode)
        order = mode if mode in EULER_ORDERS else "XYZ"
        plan.append((j, props, src, order))
    for f in frames:
        locs, bas, rs, ps = [], [], [], []
        for j, props, src, order in plan:
            def ev(p: str, i: int, default: float, props: dict = props, f: int = f) -> float:
                fc = props.get((p, i))
                return fc.evaluate(f) if fc is not None else default

            loc = Vector((ev("location", 0, 0.0), ev("location", 1, 0.0), ev("location", 2, 0.0)))
            if src == "rotation_quaternion":
                q = Quaternion([ev(src, i, 1.0 if i == 0 else 0.0) for i in range(4)])
                if q.magnitude < 1e-12:
                    q = Quaternion()
                q.normalize()
            elif src == "rotation_euler":
                q = Euler([ev(src, i, 0.0) for i in range(3)], order).to_quaternion()
            elif src == "rotation_axis_angle":
                a = [ev(src, i, d) for i, d in enumerate((0.0, 0.0, 1.0, 0.0))]
                axis = Vector(a[1:])
                q = Quaternion(axis.normalized(), a[0]) if axis.length > 1e-12 else Quaternion()
            else:
                q = Quaternion()
            if rig.connected[j]:
                loc = Vector()  # Blender ignores the location of a connected bone
            a_b = rig.rest[j]
            locs.append(loc)
            bas.append(q)
            rs.append((a_b @ q @ a_b.inverted()).normalized())
            ps.append(rig.offsets[j] + rig.scale * (a_b @ loc))
        basis_loc.append(locs)
        basis_rot.append(bas)
        rot.append(rs)
        pos.append(ps)
    return Sampled(action.name, frames, basis_loc, basis_rot, has_loc, rot, pos)


# ----------------------------------------------------------------------------- clips


def _r(v: float) -> float:
    # Seven decimals: below float32 noise for rotations and for centimetres alike.
    return round(float(v), 7)


round7 = _r


def to_clip(rig: Rig, s: Sampled, fps: float, first: int = 0, last: int | None = None,
            positions: list[bool] | None = None) -> dict[str, Any]:
    """Frames ``[first, last)`` of a sampled action as the service's JSON clip form
    (docs/clip-format.md). ``positions``: the joints with position channels (default: those the
    action animates)."""
    pos_joints = positions if positions is not None else s.has_loc
    joints = []
    for j, name in enumerate(rig.names):
        moving = j == 0 or pos_joints[j]
        joints.append({
            "name": name,
            "parent": None if rig.parents[j] < 0 else rig.names[rig.parents[j]],
            "offset": [_r(x) for x in rig.offsets[j]],
            "channels": (POSITION_CHANNELS + ROTATION_CHANNELS) if moving else list(ROTATION_CHANNELS),
        })
    sl = slice(first, last)
    rot = s.rot[sl]
    pos = s.pos[sl]
    if not rot:
        raise RigError(f"action {s.action_name!r} has no frames in the requested range")
    return {
        "skeleton": {"joints": joints},
        "fps": fps,
        "root_positions": [[_r(x) for x in frame[0]] for frame in pos],
        "rotations": [[[_r(x) for x in q] for q in frame] for frame in rot],
        "joint_positions": {rig.names[j]: [[_r(x) for x in frame[j]] for frame in pos]
                            for j in range(1, len(rig.names)) if pos_joints[j]},
        "end_sites": {rig.names[j]: [_r(x) for x in v] for j, v in rig.end_sites.items()},
    }


def rest_clip(rig: Rig, fps: float) -> dict[str, Any]:
    """The armature's rest pose as a one-frame clip: what the service is shown of a rig when no
    action is chosen yet (its recognition and fit need only one pose)."""
    n = len(rig.names)
    ident = [Quaternion() for _ in range(n)]
    s = Sampled("rest pose", [0], [[Vector() for _ in range(n)]], [ident], [False] * n, [ident],
                [[o.copy() for o in rig.offsets]])
    return to_clip(rig, s, fps)


def answer_to_clip_space(resp: dict[str, Any], skeleton_rig: Rig, target: Rig) -> tuple[list[list[Quaternion]], list[list[Vector]]]:
    """The answer's transition as clip-space locals (rotations, positions) in ``target``'s bone
    order. Joints the answer gives no position for sit at their OFFSET in ``skeleton_rig``, the
    rig of the clip the answer is in (the before clip)."""
    tr = resp["transition"]
    names = resp["joints"]
    col = {n: i for i, n in enumerate(names)}
    missing = [n for n in target.names if n not in col]
    if missing:
        raise RigError(f"the answer lacks bones of {target.object_name}: {missing[:5]}")
    sk = skeleton_rig.index()
    root_name = names[0]
    jp = tr.get("joint_positions") or {}
    n = len(tr["rotations"])
    rots: list[list[Quaternion]] = []
    poss: list[list[Vector]] = []
    for k in range(n):
        fr = tr["rotations"][k]
        rs, ps = [], []
        for name in target.names:
            rs.append(Quaternion(fr[col[name]]).normalized())
            if name == root_name:
                ps.append(Vector(tr["root_positions"][k]))
            elif name in jp:
                ps.append(Vector(jp[name][k]))
            else:
                ps.append(skeleton_rig.offsets[sk[name]].copy() if name in sk else target.offsets[target.index()[name]].copy())
        rots.append(rs)
        poss.append(ps)
    return rots, poss


def to_basis(target: Rig, rots: list[list[Quaternion]], poss: list[list[Vector]]) -> tuple[list[list[Vector]], list[list[Quaternion]]]:
    """Clip-space locals -> pose-bone basis (location, rotation) of ``target``: the inverse of
    the mapping in :func:`sample`."""
    locs_out, rots_out = [], []
    inv = [a.inverted() for a in target.rest]
    for rs, ps in zip(rots, poss, strict=True):
        locs, qs = [], []
        for j, (q, p) in enumerate(zip(rs, ps, strict=True)):
            qs.append((inv[j] @ q @ target.rest[j]).normalized())
            locs.append(Vector() if target.connected[j] else (inv[j] @ (p - target.offsets[j])) / target.scale)
        locs_out.append(locs)
        rots_out.append(qs)
    return locs_out, rots_out


def retarget(s: Sampled, source: Rig, target: Rig) -> tuple[list[list[Vector]], list[list[Quaternion]]]:
    """Basis keys that make ``target`` show what ``source`` shows when playing ``s``."""
    if source is target or source.object_name == target.object_name:
        return s.basis_loc, s.basis_rot
    idx = source.index()
    missing = [n for n in target.names if n not in idx]
    if missing:
        raise RigError(f"{source.object_name} lacks bones of {target.object_name}: {missing[:5]}")
    order = [idx[n] for n in target.names]
    rots = [[fr[j] for j in order] for fr in s.rot]
    poss = [[fr[j] for j in order] for fr in s.pos]
    return to_basis(target, rots, poss)


def same_rest(a: Rig, b: Rig, tol: float = 1e-4) -> bool:
    """True when an action keyed for ``a`` shows the same motion on ``b``."""
    if a.names != b.names or a.parents != b.parents or abs(a.scale - b.scale) > tol * a.scale:
        return False
    for j in range(len(a.names)):
        if (a.offsets[j] - b.offsets[j]).length > tol * max(1.0, a.scale) or a.rest[j].rotation_difference(b.rest[j]).angle > 1e-5:
            return False
    return True


def angle_between(a: Quaternion, b: Quaternion) -> float:
    return 2.0 * math.acos(min(1.0, abs(a.dot(b))))
