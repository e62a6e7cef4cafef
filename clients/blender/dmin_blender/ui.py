"""Settings (per armature, per scene, per session) and the sidebar panel."""

from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty

from . import client


def _object_action(self: bpy.types.PropertyGroup, action: bpy.types.Action) -> bool:
    # Actions whose slots can animate an object (all BVH imports), or legacy ones without slots.
    slots = getattr(action, "slots", None)
    return not slots or any(s.target_id_type in ("OBJECT", "UNSPECIFIED") for s in slots)


class DMIN_ArmatureSettings(bpy.types.PropertyGroup):
    before_action: PointerProperty(name="Before", type=bpy.types.Action, poll=_object_action,
                                   description="The clip before the gap; the transition starts after its last frame")
    after_action: PointerProperty(name="After", type=bpy.types.Action, poll=_object_action,
                                  description="The clip after the gap; the transition ends before its first frame")
    auto_gap: BoolProperty(name="Auto", default=False,
                           description="Let the service's AIN choose the transition length")
    frames: IntProperty(name="Frames", default=30, min=1, max=90, description="Transition length in frames")
    method: EnumProperty(name="Method", default="dmin", items=[
        ("dmin", "DMIN", "The DMIN generator (needs the model's skeleton, or a joint map onto it)"),
        ("slerp", "Interp", "The Interp baseline: linear root, SLERP rotations; works on any skeleton"),
    ])
    ik: BoolProperty(name="Foot IK", default=True, description="Fix the legs with CCD IK (DMIN only)")
    result: EnumProperty(name="Result", default="NLA", items=[
        ("NLA", "NLA Strips", "A new NLA track: before, the transition (a new action), after, one after the other"),
        ("ACTION", "New Action", "One new action with before, the transition and after baked in, made active"),
    ])
    joint_map: PointerProperty(name="Joint Map", type=bpy.types.Text,
                               description='Text holding JSON {"bone": "model joint"} for bones named '
                                           "otherwise than the model's joints")
    bvh_path: StringProperty(name="Stitched BVH", subtype="FILE_PATH", default="",
                             description="Also write before + transition + after as one BVH here (empty: don't)")
    fps: FloatProperty(name="Clip FPS", default=0.0, min=0.0, soft_max=240.0,
                       description="Frame rate of the actions; 0: the scene's")
    use_keys: BoolProperty(name="Keys in Gap", default=True,
                           description="Send the poses keyed inside the gap (in the Keys Action) as keys: the "
                                       "transition passes exactly through each. Nothing is sent when none is keyed there")
    keys_action: PointerProperty(name="Keys Action", type=bpy.types.Action, poll=_object_action,
                                 description="The action holding the poses blocked inside the gap (empty: the "
                                             "armature's active action, when it is neither Before nor After)")
    use_root_path: BoolProperty(name="Root Path", default=False,
                                description="Send the hips' (trajectory bone's) keyed locations inside the gap, in "
                                            "the Keys Action, as a root path for the transition to follow")
    root_path_weight: FloatProperty(name="Weight", default=1.0, min=0.0, max=1.0,
                                    description="1: the root passes through every path point; less: that share of "
                                                "the way from the generated root")
    last_result: StringProperty(name="Last Result", default="", options={"SKIP_SAVE"})
    rig_summary: StringProperty(name="Rig", default="", options={"SKIP_SAVE"},
                                description="How the service maps this armature's bones (Guess Joint Map)")


class DMIN_ServiceSettings(bpy.types.PropertyGroup):
    url: StringProperty(name="Service", default=client.DEFAULT_URL, description="URL of the DMIN service")
    timeout: FloatProperty(name="Timeout", default=120.0, min=1.0, max=3600.0, unit="TIME_ABSOLUTE",
                           description="Seconds to wait for an answer")
    before_bvh: StringProperty(name="Before BVH", subtype="FILE_PATH", default="",
                               description="BVH file of the clip before the gap")
    after_bvh: StringProperty(name="After BVH", subtype="FILE_PATH", default="",
                              description="BVH file of the clip after the gap")
    import_scale: FloatProperty(name="Scale", default=1.0, min=1e-4, soft_max=10.0,
                                description="The BVH importer's scale (0.01: centimetre files in metres)")


class DMIN_PT_import(bpy.types.Panel):
    """Two BVH files -> two armatures with their actions, set up as Before and After."""

    bl_label = "DMIN: BVH Pair"
    bl_idname = "DMIN_PT_import"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "DMIN"
    bl_order = 0
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context: bpy.types.Context) -> None:
        st = context.scene.dmin_service
        col = self.layout.column()
        col.prop(st, "before_bvh")
        col.prop(st, "after_bvh")
        col.prop(st, "import_scale")
        col.operator("dmin.import_bvh_pair", icon="IMPORT")


class DMIN_PT_panel(bpy.types.Panel):
    bl_label = "DMIN In-betweening"
    bl_idname = "DMIN_PT_panel"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "DMIN"
    bl_order = 1

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        ob = context.active_object
        return ob is not None and ob.type == "ARMATURE"

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        props = context.active_object.dmin
        col = layout.column(align=True)
        col.prop(context.scene.dmin_service, "url", text="")
        col.prop(context.window_manager, "dmin_token", text="Token")

        col = layout.column()
        col.prop(props, "before_action")
        col.prop(props, "after_action")
        row = col.row(align=True)
        row.prop(props, "auto_gap", toggle=True)
        sub = row.row(align=True)
        sub.enabled = not props.auto_gap
        sub.prop(props, "frames")
        col.prop(props, "method", expand=True)
        sub = col.row()
        sub.enabled = props.method == "dmin"
        sub.prop(props, "ik")
        col.prop(props, "result", expand=True)
        row = col.row(align=True)
        row.prop(props, "joint_map")
        row.operator("dmin.guess_joint_map", text="", icon="BONE_DATA")
        if props.rig_summary:
            box = col.box()
            for line in props.rig_summary.split("\n"):
                box.label(text=line)
        box = col.box()
        box.prop(props, "use_keys")
        box.prop(props, "keys_action")
        row = box.row(align=True)
        row.prop(props, "use_root_path", toggle=True)
        sub = row.row(align=True)
        sub.enabled = props.use_root_path
        sub.prop(props, "root_path_weight")
        col.prop(props, "bvh_path")
        col.prop(props, "fps")

        layout.operator("dmin.interpolate", icon="IPO_EASE_IN_OUT")
        if props.last_result:
            box = layout.box()
            for line in props.last_result.split("; "):
                box.label(text=line)
