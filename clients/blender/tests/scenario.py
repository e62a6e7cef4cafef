"""Runs inside Blender (the ``bpy`` module's Python): import a BVH pair with Blender's own
importer, run the add-on's operator against a live service, and dump what the test checks.

    python scenario.py --url http://127.0.0.1:PORT --before a.bvh --after b.bvh --out result.json
        [--frames 30 | --auto] [--result NLA|ACTION] [--scale 1.0] [--rename] [--bvh out.bvh]
        [--block K:F ...] [--no-keys] [--root-path [--root-weight W]]

The JSON written to --out holds the request and the answer exchanged with the service (recorded
around the add-on's client), the frame layout, and the world positions of every bone head at
every frame of the result, read back from Blender's evaluated depsgraph. tests/test_blender.py
compares them with forward kinematics of the answer and of the BVH files.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import socket
import subprocess
import sys
import time
from pathlib import Path

import bpy

HERE = Path(__file__).resolve().parent
ADDON = HERE.parent / "dmin_blender"

log = logging.getLogger("scenario")


def closed_port() -> int:
    """A loopback port nothing listens on (bound, then released)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def rename(name: str) -> str:
    """Another rig's spelling of a Bandai bone: a namespace, lower case, Blender's side suffix
    ("UpperLeg_L" -> "rig:upperleg.L")."""
    base = name.lower()
    if base.endswith(("_l", "_r")):
        base = base[:-2] + "." + base[-1].upper()
    return "rig:" + base


class FakeLayout:
    """Stands in for ``UILayout`` to run the panel's ``draw`` headless: every property it draws
    must exist on its data, every operator must be registered."""

    def __init__(self, drawn: list[str]) -> None:
        self.drawn = drawn
        self.enabled = True

    def column(self, **_: object) -> FakeLayout:
        return self

    row = box = column

    def prop(self, data: object, name: str, **_: object) -> None:
        assert name in data.bl_rna.properties, f"the panel draws a missing property {name!r}"
        self.drawn.append(name)

    def operator(self, idname: str, **_: object) -> None:
        mod, op = idname.split(".")
        assert hasattr(getattr(bpy.ops, mod), op) and getattr(getattr(bpy.ops, mod), op).poll() in (True, False)
        self.drawn.append(idname)

    def label(self, text: str = "", **_: object) -> None:
        self.drawn.append(f"label:{text}")


def draw_panel(ui) -> list[str]:
    DMIN_PT_panel = ui.DMIN_PT_panel
    assert DMIN_PT_panel.poll(bpy.context)
    drawn: list[str] = []
    # A Panel cannot be instantiated outside Blender's UI: call its draw on a stand-in.
    shim = type("PanelShim", (), {"layout": FakeLayout(drawn)})()
    DMIN_PT_panel.draw(shim, bpy.context)
    ui.DMIN_PT_import.draw(shim, bpy.context)
    return drawn


def install_extension(out_dir: Path) -> str:
    """Build the extension zip with Blender's own tool (which validates blender_manifest.toml) and
    install it as a user would (Install from Disk), enabled. Returns the package name."""
    tool = Path(bpy.utils.system_resource("SCRIPTS")) / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"
    r = subprocess.run([sys.executable, str(tool), "build", "--source-dir", str(ADDON), "--output-dir", str(out_dir)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    (zip_path,) = out_dir.glob("dmin_blender-*.zip")
    res = bpy.ops.extensions.package_install_files(filepath=str(zip_path), repo="user_default", enable_on_install=True)
    assert res == {"FINISHED"}, res
    name = "bl_ext.user_default.dmin_blender"
    assert name in bpy.context.preferences.addons, list(bpy.context.preferences.addons.keys())
    return name


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--url", required=True)
    ap.add_argument("--before", required=True)
    ap.add_argument("--after", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--auto", action="store_true")
    ap.add_argument("--method", default="dmin")
    ap.add_argument("--no-ik", dest="ik", action="store_false")
    ap.add_argument("--result", default="NLA")
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--rename", action="store_true")
    ap.add_argument("--bvh", default="")
    ap.add_argument("--token", default="")
    ap.add_argument("--install", action="store_true",
                    help="install the add-on as an extension zip (else: import it from the source tree and register)")
    ap.add_argument("--import-with-addon", action="store_true", help="import the pair with the add-on's operator")
    ap.add_argument("--bad-token-first", action="store_true", help="first try with a wrong token (must fail cleanly)")
    ap.add_argument("--block", action="append", default=[], metavar="K:F",
                    help="key the before clip's frame F (0-based) at gap frame K into a new active action (blocking)")
    ap.add_argument("--no-keys", dest="use_keys", action="store_false", help="turn the add-on's Keys in Gap off")
    ap.add_argument("--root-path", action="store_true", help="turn the add-on's Root Path on")
    ap.add_argument("--root-weight", type=float, default=1.0)
    args = ap.parse_args(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:])
    logging.basicConfig(level=logging.INFO)

    t0 = time.perf_counter()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if args.install:
        pkg_name = install_extension(Path(args.out).parent)
    else:
        sys.path.insert(0, str(ADDON.parent))
        importlib.import_module("dmin_blender").register()
        pkg_name = "dmin_blender"
    client = importlib.import_module(pkg_name + ".client")
    ui = importlib.import_module(pkg_name + ".ui")

    if args.import_with_addon:
        # The add-on's own "Import BVH Pair": Blender's importer twice, Before and After set up.
        st = bpy.context.scene.dmin_service
        st.before_bvh, st.after_bvh, st.import_scale = args.before, args.after, args.scale
        res = bpy.ops.dmin.import_bvh_pair()
        assert res == {"FINISHED"}, res
        arm_b = bpy.context.view_layer.objects.active
        act_b, act_a = arm_b.dmin.before_action, arm_b.dmin.after_action
        arm_a = next(o for o in bpy.data.objects if o.type == "ARMATURE" and o is not arm_b)
        imported = [arm_b, arm_a]
    else:
        imported = []
        for k, path in enumerate((args.before, args.after)):
            # The importer's defaults (forward -Z, up Y -> Blender's Z up), 1:1 frames, scene fps from the file.
            res = bpy.ops.import_anim.bvh(filepath=path, global_scale=args.scale, update_scene_fps=k == 0)
            assert res == {"FINISHED"}, res
            imported.append(bpy.context.active_object)
        arm_b, arm_a = imported
        act_b, act_a = arm_b.animation_data.action, arm_a.animation_data.action
    names0 = [b.name for b in arm_b.data.bones]
    renames = {}
    if args.rename:
        for ob in imported:
            for b in ob.data.bones:
                # Renaming a bone also renames the F-curve paths of the armature's own action.
                b.name = renames.setdefault(b.name, rename(b.name))

    for ob in bpy.context.view_layer.objects:
        ob.select_set(ob is arm_b)
    bpy.context.view_layer.objects.active = arm_b
    bpy.context.scene.dmin_service.url = args.url
    bpy.context.window_manager.dmin_token = args.token
    props = arm_b.dmin
    props.before_action = act_b
    props.after_action = act_a
    props.auto_gap = args.auto
    props.frames = args.frames
    props.method = args.method
    props.ik = args.ik
    props.result = args.result
    props.bvh_path = args.bvh
    props.use_keys = args.use_keys
    props.use_root_path = args.root_path
    props.root_path_weight = args.root_weight

    blocking = None
    if args.block:
        # An animator's blocking: a new action, active on the armature, with whole poses keyed
        # at frames inside the gap (here poses of the before clip, so that the test knows them).
        rig = importlib.import_module(pkg_name + ".rig")
        keys = importlib.import_module(pkg_name + ".keys")
        target = rig.build_rig(arm_b)
        s = rig.sample(act_b, arm_b, target)
        f1 = int(round(act_b.frame_range[1]))
        pairs = [tuple(int(x) for x in b.split(":")) for b in args.block]
        act, slot, bag = keys.new_action("Blocking", arm_b)
        frames = [f1 + k for k, _ in pairs]
        keys.write_keys(bag, arm_b, target, frames, [s.basis_loc[f] for _, f in pairs],
                        [s.basis_rot[f] for _, f in pairs], s.has_loc)
        arm_b.animation_data.action = act
        arm_b.animation_data.action_slot = slot
        blocking = {"frames": frames, "source_frames": [f for _, f in pairs], "action": act.name}

    guessed = None
    offline = None
    if args.rename:
        # No service on a closed port first: the add-on guesses by name itself.
        bpy.context.scene.dmin_service.url = f"http://127.0.0.1:{closed_port()}"
        res = bpy.ops.dmin.guess_joint_map()
        assert res == {"FINISHED"}, res
        offline = {"map": json.loads(props.joint_map.as_string()), "summary": props.rig_summary}
        bpy.context.scene.dmin_service.url = args.url
        res = bpy.ops.dmin.guess_joint_map()  # the service's own mapping (POST /rig)
        assert res == {"FINISHED"}, res
        guessed = json.loads(props.joint_map.as_string())

    calls = []
    real = client.request

    def recording(method, base_url, path, body=None, token=None, timeout=120.0):
        answer = real(method, base_url, path, body, token, timeout)
        calls.append({"method": method, "path": path, "body": body, "answer": answer})
        return answer

    failed_first = None
    if args.bad_token_first:
        bpy.context.window_manager.dmin_token = "wrong-" + args.token
        try:
            res = bpy.ops.dmin.interpolate()
        except RuntimeError as exc:  # an operator that reports an error raises when called from Python
            res = {"CANCELLED"}
            log.info("refused as expected: %s", exc)
        failed_first = {"result": sorted(res), "last_result": props.last_result,
                        "actions": sorted(a.name for a in bpy.data.actions)}
        bpy.context.window_manager.dmin_token = args.token

    client.request = recording
    try:
        res = bpy.ops.dmin.interpolate()
    finally:
        client.request = real
    assert res == {"FINISHED"}, (res, props.last_result)
    call = next(c for c in calls if c["path"] == "/interpolate")
    drawn = draw_panel(ui)

    scene = bpy.context.scene
    f0, f1 = (int(round(x)) for x in act_b.frame_range)
    n = call["answer"]["frames"]
    last = f1 + n + int(round(act_a.frame_range[1] - act_a.frame_range[0])) + 1
    depsgraph = bpy.context.evaluated_depsgraph_get()
    world: dict[str, dict[str, list[float]]] = {}
    for f in range(f0, last + 1):
        scene.frame_set(f)
        ev = arm_b.evaluated_get(depsgraph)
        mw = ev.matrix_world
        world[str(f)] = {pb.name: list(mw @ pb.head) for pb in ev.pose.bones}

    ad = arm_b.animation_data
    layout = {
        "before_first": f0, "before_last": f1, "transition_first": f1 + 1, "transition_last": f1 + n,
        "after_first": f1 + n + 1, "last": last,
        "nla": [[tr.name, [[s.name, s.action.name, s.frame_start, s.frame_end] for s in tr.strips]] for tr in ad.nla_tracks],
        "action": ad.action.name if ad.action else None,
        "actions": sorted(a.name for a in bpy.data.actions),
    }
    out = {
        "request": call["body"], "answer": call["answer"], "layout": layout, "world": world,
        "bone_names": [b.name for b in arm_b.data.bones], "original_names": names0, "renames": renames,
        "guessed_joint_map": guessed, "rig_summary": props.rig_summary, "offline_guess": offline,
        "last_result": props.last_result, "scale": args.scale,
        "failed_first": failed_first, "panel": drawn, "addon_module": pkg_name, "blocking": blocking,
        "blocking_kept": blocking is not None and bpy.data.actions[blocking["action"]].use_fake_user,
        "fps": scene.render.fps / scene.render.fps_base, "seconds": time.perf_counter() - t0,
        "blender": bpy.app.version_string,
    }
    Path(args.out).write_text(json.dumps(out))
    log.info("scenario done in %.2f s: %s", out["seconds"], props.last_result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
