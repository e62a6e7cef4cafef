"""Operators: make the transition (``dmin.interpolate``) and get a joint map (``dmin.guess_joint_map``: the
service's rig mapping, POST /rig, or a guess by name when the service cannot be asked)."""

from __future__ import annotations

import json
import logging
import os
import time
import urllib.parse
from dataclasses import dataclass
from typing import Any

import bpy

from . import client, keys, names, rig
from .rig import Rig, RigError, Sampled

log = logging.getLogger(__name__)

# The end of the Before action shown to POST /rig (a mapping is fitted on its last frame).
CONTEXT_FRAMES = 30


def token_of(context: bpy.types.Context) -> str:
    # The token lives on the window manager, which is never saved into the .blend file.
    return (context.window_manager.dmin_token or os.environ.get("DMIN_API_TOKEN", "")).strip()


def url_of(context: bpy.types.Context) -> str:
    return context.scene.dmin_service.url.strip() or os.environ.get("DMIN_URL", client.DEFAULT_URL)


def _check_online(url: str) -> None:
    # Blender's "Allow Online Access" governs the internet; a service on this machine is not.
    host = urllib.parse.urlsplit(url).hostname or ""
    if not client.is_loopback(host) and not getattr(bpy.app, "online_access", True):
        raise client.ServiceError("online access is off (Preferences > System > Network); "
                                  "allow it, or run the service on this machine")


def joint_map_of(props: Any) -> dict[str, str] | None:
    text = props.joint_map
    if text is None:
        return None
    raw = text.as_string().strip()
    if not raw:
        return None
    try:
        m = json.loads(raw)
    except ValueError as exc:
        raise RigError(f"joint map text {text.name!r} is not JSON: {exc}") from None
    if not isinstance(m, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in m.items()):
        raise RigError(f'joint map text {text.name!r} must be a JSON object {{"bone": "model joint", ...}}')
    return m or None


def _in_order(r: Rig, s: Sampled, names: list[str]) -> tuple[Rig, Sampled]:
    """``r`` and ``s`` with the bones in the order ``names`` (two imports of one skeleton may list
    children in another order; the service wants both clips alike)."""
    if r.names == names:
        return r, s
    idx = r.index()
    if set(idx) != set(names):
        extra = sorted(set(idx) ^ set(names))
        raise RigError(f"{r.object_name} and the target armature have different bones: {extra[:5]}")
    order = [idx[n] for n in names]
    where = {old: new for new, old in enumerate(order)}
    parents = [-1 if r.parents[o] < 0 else where[r.parents[o]] for o in order]
    r2 = Rig(r.object_name, list(names), parents, [r.rest[o] for o in order], [r.offsets[o] for o in order],
             r.scale, [r.connected[o] for o in order], {where[k]: v for k, v in r.end_sites.items()})

    def pick(rows: list[list[Any]]) -> list[list[Any]]:
        return [[row[o] for o in order] for row in rows]

    s2 = Sampled(s.action_name, s.frames, pick(s.basis_loc), pick(s.basis_rot), [s.has_loc[o] for o in order],
                 pick(s.rot), pick(s.pos))
    return r2, s2


@dataclass
class _Source:
    action: bpy.types.Action
    owner: bpy.types.Object
    rig: Rig
    sampled: Sampled
    native: bool  # the action already shows this motion on the target armature


def _source(action: bpy.types.Action, target_ob: bpy.types.Object, target: Rig) -> _Source:
    owner = rig.owner_of(action, prefer=target_ob) or target_ob
    r = target if owner is target_ob else rig.build_rig(owner)
    s = rig.sample(action, owner, r)
    r, s = _in_order(r, s, target.names)
    return _Source(action, owner, r, s, owner is target_ob or rig.same_rest(r, target))


def keys_action_of(props: Any, ob: bpy.types.Object) -> bpy.types.Action | None:
    """The action holding the poses blocked inside the gap: the Keys Action setting, else the
    armature's active action when it is neither Before nor After."""
    if props.keys_action is not None:
        return props.keys_action
    ad = ob.animation_data
    act = ad.action if ad is not None else None
    if act is None or act in (props.before_action, props.after_action):
        return None
    return act


def gap_conditions(props: Any, ob: bpy.types.Object, target: Rig, before: _Source, positions: list[bool],
                   f1: int, n: int | None) -> tuple[list[dict[str, Any]], dict[str, Any] | None]:
    """The request's ``keys`` and ``root_path`` from the keys action: its keyframed poses at the
    frames strictly inside the gap (f1, f1 + n + 1), numbered from the gap's first frame (1), and
    the trajectory bone's keyed positions there as path points. ``n`` None: the AIN chooses, and
    anything keyed after the before clip is an error (a key needs the gap's length)."""
    action = keys_action_of(props, ob)
    if action is None or not (props.use_keys or props.use_root_path):
        return [], None
    hi = None if n is None else f1 + n + 1
    key_frames = rig.keyframes_between(action, ob, f1, hi) if props.use_keys else []
    traj = rig.moving_joint(before.sampled, positions)
    path_frames = (rig.keyframes_between(action, ob, f1, hi, [target.names[traj]], "location")
                   if props.use_root_path else [])
    if not key_frames and not path_frames:
        return [], None
    if n is None:
        raise RigError(f"action {action.name!r} has keys after the before clip: set the transition length "
                       "(turn Auto off), or turn Keys / Root Path off")
    frames = sorted(set(key_frames) | set(path_frames))
    s = rig.sample(action, ob, target, frames)
    at = {f: k for k, f in enumerate(frames)}
    keys_out = []
    for f in key_frames:
        rot, pos = s.rot[at[f]], s.pos[at[f]]
        key: dict[str, Any] = {"frame": f - f1, "rotations": [[rig.round7(x) for x in q] for q in rot],
                               "root_position": [rig.round7(x) for x in pos[0]]}
        moving = {target.names[j]: [rig.round7(x) for x in pos[j]] for j in range(1, len(pos)) if positions[j]}
        if moving:
            key["joint_positions"] = moving
        keys_out.append(key)
    # The result replaces the armature's active action (NLA: clears it): keep the blocking.
    action.use_fake_user = True
    path = None
    if path_frames:
        points = [{"frame": f - f1, "position": [rig.round7(x) for x in
                                                 rig.clip_position(target, s.rot[at[f]], s.pos[at[f]], traj)]}
                  for f in path_frames]
        path = {"points": points, "weight": float(props.root_path_weight)}
    return keys_out, path


def _fps(context: bpy.types.Context, props: Any) -> float:
    if props.fps > 0:
        return float(props.fps)
    rd = context.scene.render
    return rd.fps / rd.fps_base


class DMIN_OT_interpolate(bpy.types.Operator):
    """Generate the transition from the 'before' action to the 'after' action with the DMIN
    service and insert it on this armature"""

    bl_idname = "dmin.interpolate"
    bl_label = "Interpolate"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        ob = context.active_object
        if ob is None or ob.type != "ARMATURE":
            return False
        if ob.mode == "EDIT":
            # Edit bones are not written back to the rest pose until Edit Mode is left.
            cls.poll_message_set("leave Edit Mode first")
            return False
        return True

    def execute(self, context: bpy.types.Context) -> set[str]:
        ob = context.active_object
        try:
            summary = self._run(context, ob)
        except (RigError, client.ServiceError) as exc:
            ob.dmin.last_result = f"failed: {exc}"
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        ob.dmin.last_result = summary
        self.report({"INFO"}, summary)
        return {"FINISHED"}

    def _run(self, context: bpy.types.Context, ob: bpy.types.Object) -> str:
        props = ob.dmin
        if props.before_action is None or props.after_action is None:
            raise RigError("choose the action before and the action after the gap")
        t0 = time.perf_counter()
        target = rig.build_rig(ob)
        before = _source(props.before_action, ob, target)
        after = _source(props.after_action, ob, target)
        fps = _fps(context, props)
        bvh_path = bpy.path.abspath(props.bvh_path) if props.bvh_path.strip() else ""
        positions = [a or b for a, b in zip(before.sampled.has_loc, after.sampled.has_loc, strict=True)]
        nb = len(before.sampled.frames)
        # A stitched BVH repeats both clips whole; otherwise the frames the service reads are enough.
        k = client.sent_frames(fps)
        first, last = (0, None) if bvh_path else (max(0, nb - k), k)
        body = {
            "before": rig.to_clip(before.rig, before.sampled, fps, first, None, positions),
            "after": rig.to_clip(after.rig, after.sampled, fps, 0, last, positions),
            "frames": None if props.auto_gap else int(props.frames),
            "method": props.method,
            "ik": bool(props.ik),
            "output": "bvh" if bvh_path else "json",
            "include_context": bool(bvh_path),
        }
        jm = joint_map_of(props)
        if jm:
            body["joint_map"] = jm
        f1 = rig.action_range(before.action)[1]
        inner, path = gap_conditions(props, ob, target, before, positions, f1, body["frames"])
        if inner:
            body["keys"] = inner
        if path is not None:
            body["root_path"] = path
        url = url_of(context)
        _check_online(url)
        wm = context.window_manager
        wm.progress_begin(0, 1)
        try:
            resp = client.interpolate(url, body, token_of(context), float(context.scene.dmin_service.timeout))
        finally:
            wm.progress_end()

        n = int(resp["frames"])
        f0, f1 = rig.action_range(before.action)
        t_frames = list(range(f1 + 1, f1 + 1 + n))
        rots, poss = rig.answer_to_clip_space(resp, before.rig, target)
        t_loc, t_rot = rig.to_basis(target, rots, poss)
        keyed_loc = [j == 0 or p for j, p in enumerate(positions)]
        b_loc, b_rot = (before.sampled.basis_loc, before.sampled.basis_rot) if before.native \
            else rig.retarget(before.sampled, before.rig, target)
        a_loc, a_rot = (after.sampled.basis_loc, after.sampled.basis_rot) if after.native \
            else rig.retarget(after.sampled, after.rig, target)
        a_start = f1 + n + 1
        label = f"{before.action.name} \u2192 {after.action.name}"

        if props.result == "NLA":
            trans, slot, bag = keys.new_action(f"DMIN {label}", ob)
            k_frames, k_loc, k_rot = t_frames, t_loc, t_rot
            if n == 1:
                # A strip is at least one frame long, so a one-key strip would also cover the
                # after strip's first frame: key that frame too (the after clip's first pose).
                k_frames, k_loc, k_rot = [*t_frames, a_start], [*t_loc, a_loc[0]], [*t_rot, a_rot[0]]
            keys.write_keys(bag, ob, target, k_frames, k_loc, k_rot, keyed_loc, prev_rot=b_rot[-1])
            strips = []
            for src, locs, rots_, name in ((before, b_loc, b_rot, before.action.name), (after, a_loc, a_rot, after.action.name)):
                if src.native:
                    strips.append((name, src.sampled.frames[0], src.action, None))
                else:
                    # The action would show another armature's rest pose here (each BVH import
                    # bakes its file's OFFSETs into its bones): key a copy that shows its motion.
                    act, sl, bg = keys.new_action(f"{name} (on {ob.name})", ob)
                    keys.write_keys(bg, ob, target, src.sampled.frames, locs, rots_, keyed_loc)
                    strips.append((act.name, src.sampled.frames[0], act, sl))
            b_strip, a_strip = strips
            keys.place_nla(ob, f"DMIN {label}", [b_strip, (trans.name, f1 + 1, trans, slot),
                                                (a_strip[0], a_start, a_strip[2], a_strip[3])])
            where = f"NLA track 'DMIN {label}'"
        else:
            act, slot, bag = keys.new_action(f"DMIN {before.action.name} + {after.action.name}", ob)
            frames = [*range(f0, f0 + len(b_loc)), *t_frames, *range(a_start, a_start + len(a_loc))]
            keys.write_keys(bag, ob, target, frames, [*b_loc, *t_loc, *a_loc], [*b_rot, *t_rot, *a_rot], keyed_loc)
            ad = ob.animation_data_create()
            ad.action = act
            ad.action_slot = slot
            where = f"action '{act.name}'"

        end = a_start + len(a_loc) - 1
        scene = context.scene
        if scene.frame_end < end:
            scene.frame_end = end
        if bvh_path:
            os.makedirs(os.path.dirname(bvh_path) or ".", exist_ok=True)
            with open(bvh_path, "w", encoding="utf-8") as f:
                f.write(resp.get("bvh") or "")
        ms = 1000.0 * (time.perf_counter() - t0)
        extra = " + IK" if resp.get("ik_applied") else ""
        chose = (resp.get("self_check") or {}).get("method")
        if chose == "slerp":
            extra += " (the self-check found slerp better in these clips)"
        elif chose == "base":
            extra += " (its base curve: the self-check found it better in these clips)"
        if inner:
            extra += f", through {len(inner)} key{'s' if len(inner) > 1 else ''}"
        if path is not None:
            extra += f", along a root path ({len(path['points'])} points)"
        how = "chosen by the AIN" if resp.get("frames_source") == "ain" else "requested"
        summary = (f"{n} frames ({how}), {resp.get('method')}{extra}, frames {f1 + 1}-{f1 + n}, in {where}; "
                   f"{ms:.0f} ms")
        if bvh_path:
            summary += f"; BVH written to {bvh_path}"
        log.info("DMIN: %s", summary)
        return summary


class DMIN_OT_guess_joint_map(bpy.types.Operator):
    """Ask the service how it maps this armature's bones onto its model's joints (POST /rig, on the
    Before action or the rest pose); the map goes into a text you can edit. Without a service to
    ask, the bones are matched by name here (case, namespace and side spelling ignored)"""

    bl_idname = "dmin.guess_joint_map"
    bl_label = "Guess Joint Map"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        ob = context.active_object
        return ob is not None and ob.type == "ARMATURE"

    def execute(self, context: bpy.types.Context) -> set[str]:
        ob = context.active_object
        url, token = url_of(context), token_of(context)
        timeout = float(context.scene.dmin_service.timeout)
        bones = [b.name for b in ob.data.bones]
        try:
            clip = _rig_clip(context, ob)
            _check_online(url)
            info = client.rig_mapping(url, clip, token=token, timeout=timeout)
            mapping, missing, lines = names.joint_map_from_rig(info), list(info.get("missing") or []), names.rig_lines(info)
        except RigError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except client.ServiceError as exc:
            if not client.unreachable(exc):
                ob.dmin.rig_summary = f"failed: {exc}"
                self.report({"ERROR"}, str(exc))
                return {"CANCELLED"}
            # Unreachable: asking GET /model would only wait out the timeout a second time.
            model = _model_joints(url, token, timeout) if exc.status is not None else list(names.BANDAI_JOINTS)
            mapping, missing = names.guess_joint_map(bones, model)
            lines = names.guess_lines(mapping, missing, "service unreachable" if exc.status is None else "no POST /rig")
            log.info("DMIN: guessing the joint map by name: %s", exc)
        name = f"DMIN joint map {ob.name}"
        text = bpy.data.texts.get(name) or bpy.data.texts.new(name)
        text.clear()
        text.write(json.dumps(mapping, indent=2) + "\n")
        ob.dmin.joint_map = text
        ob.dmin.rig_summary = "\n".join(lines)
        if missing:
            self.report({"WARNING"}, f"{len(mapping)} bones mapped; no bone for {len(missing)} model joints: "
                                     f"{', '.join(missing[:8])} (edit the text '{name}')")
        else:
            self.report({"INFO"}, f"{len(mapping)} bones renamed for the model; every model joint found")
        return {"FINISHED"}


def _rig_clip(context: bpy.types.Context, ob: bpy.types.Object) -> dict[str, Any]:
    """What the service is shown of the armature: the end of the Before action (a transition's
    mapping is fitted on its last frame), else the rest pose."""
    target = rig.build_rig(ob)
    fps = _fps(context, ob.dmin)
    action = ob.dmin.before_action
    if action is None:
        return rig.rest_clip(target, fps)
    src = _source(action, ob, target)
    return rig.to_clip(src.rig, src.sampled, fps, max(0, len(src.sampled.frames) - CONTEXT_FRAMES))


def _model_joints(url: str, token: str, timeout: float) -> list[str]:
    """The model's joint names from GET /model, or the bundled model's when that fails too."""
    try:
        got = client.model_info(url, token, timeout).get("layout", {}).get("names")
    except client.ServiceError:
        got = None
    return list(got) if got else list(names.BANDAI_JOINTS)


class DMIN_OT_import_bvh_pair(bpy.types.Operator):
    """Import the two BVH files with Blender's importer (its defaults: forward -Z, up Y, one key
    per frame; the scene takes the first file's frame rate) and set their actions up as Before
    and After on the first file's armature"""

    bl_idname = "dmin.import_bvh_pair"
    bl_label = "Import BVH Pair"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context: bpy.types.Context) -> set[str]:
        st = context.scene.dmin_service
        paths = [bpy.path.abspath(st.before_bvh), bpy.path.abspath(st.after_bvh)]
        missing = [p for p in paths if not p or not os.path.isfile(p)]
        if missing:
            self.report({"ERROR"}, f"choose two BVH files (not found: {', '.join(missing) or 'none chosen'})")
            return {"CANCELLED"}
        if not hasattr(bpy.ops.import_anim, "bvh"):
            self.report({"ERROR"}, "enable Blender's BVH importer (Preferences > Add-ons > BioVision Motion Capture)")
            return {"CANCELLED"}
        obs = []
        for k, path in enumerate(paths):
            res = bpy.ops.import_anim.bvh(filepath=path, global_scale=st.import_scale, update_scene_fps=k == 0)
            ob = context.view_layer.objects.active
            if res != {"FINISHED"} or ob is None or ob.type != "ARMATURE" or ob.animation_data is None:
                self.report({"ERROR"}, f"could not import {path}")
                return {"CANCELLED"}
            obs.append(ob)
        before, after = obs
        for ob in context.view_layer.objects:
            ob.select_set(ob is before)
        context.view_layer.objects.active = before
        before.dmin.before_action = before.animation_data.action
        before.dmin.after_action = after.animation_data.action
        self.report({"INFO"}, f"{before.name} (active) and {after.name} imported; their actions are Before and After")
        return {"FINISHED"}
