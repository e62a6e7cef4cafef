"""DMIN in-betweening for Blender: the transition between two actions of an armature, made by
a DMIN-serve service (POST /interpolate) and inserted as keyframes (NLA strips or one action).

Install: zip this folder (``dmin_blender/``) and use Preferences > Add-ons > Install from Disk
(an extension, blender_manifest.toml) or "Install legacy Add-on" (bl_info). The panel is in the
3D Viewport's sidebar (N), tab "DMIN", with an armature active. See docs/clients.md.
"""

from __future__ import annotations

import bpy
from bpy.props import PointerProperty, StringProperty

from . import ops, ui

bl_info = {
    "name": "DMIN In-betweening",
    "author": "DMIN-serve",
    "version": (0, 1, 0),
    "blender": (4, 4, 0),
    "location": "3D Viewport > Sidebar > DMIN",
    "description": "Motion transitions between two actions from a DMIN-serve service",
    "category": "Animation",
}

_CLASSES = (
    ui.DMIN_ArmatureSettings,
    ui.DMIN_ServiceSettings,
    ops.DMIN_OT_interpolate,
    ops.DMIN_OT_guess_joint_map,
    ops.DMIN_OT_import_bvh_pair,
    ui.DMIN_PT_import,
    ui.DMIN_PT_panel,
)


def register() -> None:
    for cls in _CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Object.dmin = PointerProperty(type=ui.DMIN_ArmatureSettings)
    bpy.types.Scene.dmin_service = PointerProperty(type=ui.DMIN_ServiceSettings)
    # On the window manager: a token is never written into a saved .blend file.
    bpy.types.WindowManager.dmin_token = StringProperty(
        name="Token", subtype="PASSWORD", default="", options={"SKIP_SAVE"},
        description="Bearer token when the service sets DMIN_API_TOKEN (empty: the DMIN_API_TOKEN environment variable)")


def unregister() -> None:
    del bpy.types.WindowManager.dmin_token
    del bpy.types.Scene.dmin_service
    del bpy.types.Object.dmin
    for cls in reversed(_CLASSES):
        bpy.utils.unregister_class(cls)
