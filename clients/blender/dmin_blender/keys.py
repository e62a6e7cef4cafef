"""Writing pose-bone keys into a new action, and laying actions out on the NLA."""

from __future__ import annotations

from typing import Any

import bpy
from bpy.utils import escape_identifier
from bpy_extras import anim_utils
from mathutils import Euler, Quaternion, Vector

from .rig import EULER_ORDERS, Rig

_LINEAR = bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items["LINEAR"].value


def new_action(name: str, ob: bpy.types.Object) -> tuple[bpy.types.Action, Any, Any]:
    """An empty action with one object slot and its channelbag (Blender 4.4+ layered actions)."""
    action = bpy.data.actions.new(name)
    # The slot name BVH imports use, so the action can be swapped with theirs on one armature.
    slot = action.slots.new("OBJECT", "Slot")
    bag = anim_utils.action_ensure_channelbag_for_slot(action, slot)
    return action, slot, bag


def _curve(bag: Any, bone: str, prop: str, index: int, frames: list[int], values: list[float]) -> None:
    fc = bag.fcurves.new(f'pose.bones["{escape_identifier(bone)}"].{prop}', index=index, group_name=bone)
    kp = fc.keyframe_points
    kp.add(len(frames))
    co = [0.0] * (2 * len(frames))
    co[0::2] = [float(f) for f in frames]
    co[1::2] = values
    kp.foreach_set("co", co)
    # Linear like the BVH importer: one key per frame, and no Bezier overshoot between them.
    kp.foreach_set("interpolation", [_LINEAR] * len(frames))
    fc.update()


def rotation_values(q_seq: list[Quaternion], mode: str, prev: Quaternion | None) -> tuple[str, list[list[float]]]:
    """Keys for a bone's rotation channel in its rotation mode, continuous with ``prev`` (the
    key before them): quaternions stay in one hemisphere, Euler angles do not wrap."""
    if mode == "QUATERNION":
        out, last = [], prev
        for q in q_seq:
            q = q.copy()
            if last is not None and last.dot(q) < 0.0:
                q.negate()
            out.append(list(q))
            last = q
        return "rotation_quaternion", [list(c) for c in zip(*out, strict=True)]
    if mode == "AXIS_ANGLE":
        out = []
        for q in q_seq:
            axis, angle = q.to_axis_angle()
            out.append([angle, *axis])
        return "rotation_axis_angle", [list(c) for c in zip(*out, strict=True)]
    order = mode if mode in EULER_ORDERS else "XYZ"
    last_e = prev.to_euler(order) if prev is not None else Euler((0.0, 0.0, 0.0), order)
    out = []
    for q in q_seq:
        e = q.to_euler(order, last_e)
        out.append(list(e))
        last_e = e
    return "rotation_euler", [list(c) for c in zip(*out, strict=True)]


def write_keys(bag: Any, ob: bpy.types.Object, rig: Rig, frames: list[int], locs: list[list[Vector]],
               rots: list[list[Quaternion]], keyed_loc: list[bool], prev_rot: list[Quaternion] | None = None) -> None:
    """One key per frame and bone: rotation in the pose bone's own mode, location where
    ``keyed_loc`` (connected bones never get one: Blender ignores it)."""
    for j, name in enumerate(rig.names):
        pb = ob.pose.bones.get(name)
        if pb is None:
            continue
        if keyed_loc[j] and not rig.connected[j]:
            for i in range(3):
                _curve(bag, name, "location", i, frames, [fr[j][i] for fr in locs])
        prop, chans = rotation_values([fr[j] for fr in rots], pb.rotation_mode, prev_rot[j] if prev_rot else None)
        for i, vals in enumerate(chans):
            _curve(bag, name, prop, i, frames, vals)


def place_nla(ob: bpy.types.Object, track_name: str, strips: list[tuple[str, int, bpy.types.Action, Any]]) -> Any:
    """A new NLA track on top holding ``strips`` [(name, start frame, action, slot)] one after the
    other; the active action is cleared so that the NLA plays (Blender would otherwise lay the
    active action over it)."""
    ad = ob.animation_data_create()
    ad.action = None
    track = ad.nla_tracks.new()
    track.name = track_name
    for k, (name, start, action, slot) in enumerate(strips):
        st = track.strips.new(name, start, action)
        if slot is not None and st.action_slot != slot:
            st.action_slot = slot
        st.blend_type = "REPLACE"
        st.extrapolation = "HOLD" if k == 0 else "HOLD_FORWARD"
    return track
