"""Matching an armature's bone names to the model's joints (pure Python: no bpy).

The service recognises rigs itself (POST /rig, any common naming convention, by hierarchy where
names are ambiguous): :func:`joint_map_from_rig` and :func:`rig_lines` turn its answer into the
add-on's joint-map text and panel lines. :func:`guess_joint_map` is the local stand-in for when
the service cannot be asked: names that normalise alike only.
"""

from __future__ import annotations

import re


def _norm(name: str) -> str:
    """A bone name with namespaces, case, separators, common rig prefixes and the spelling of
    the side (Left/L/.l/_L/l_) taken out, so "mixamorig:LeftUpLeg" and "upleg.L" compare alike."""
    n = re.split(r"[:|]", name)[-1].lower()
    side = ""
    m = re.search(r"(?:^|[._\-\s])([lr])$", n)
    if m:
        side, n = m.group(1), n[: m.start()]
    else:
        m = re.match(r"^([lr])[._\-\s]", n)
        if m:
            side, n = m.group(1), n[m.end():]
        elif "left" in n:
            side, n = "l", n.replace("left", "")
        elif "right" in n:
            side, n = "r", n.replace("right", "")
    core = re.sub(r"[^a-z0-9]", "", n)
    for p in ("mixamorig", "def", "bip01", "joint"):
        if core.startswith(p) and len(core) > len(p):
            core = core[len(p):]
    return f"{core}/{side}"


def guess_joint_map(bones: list[str], model: list[str]) -> tuple[dict[str, str], list[str]]:
    """{bone: model joint} for the bones whose names differ from the model's but normalise alike;
    and the model joints left without a bone."""
    by_norm: dict[str, list[str]] = {}
    for b in bones:
        by_norm.setdefault(_norm(b), []).append(b)
    mapping: dict[str, str] = {}
    unmatched = []
    bone_set = set(bones)
    for mj in model:
        if mj in bone_set:
            continue
        hits = by_norm.get(_norm(mj), [])
        if len(hits) == 1 and hits[0] not in mapping:
            mapping[hits[0]] = mj
        else:
            unmatched.append(mj)
    return mapping, unmatched


# The bundled model's joints (Bandai), the local guess's target when the service cannot say which
# joints its model has.
BANDAI_JOINTS = (
    "joint_Root", "Hips", "Spine", "Chest", "Neck", "Head",
    "Shoulder_L", "UpperArm_L", "LowerArm_L", "Hand_L", "Shoulder_R", "UpperArm_R", "LowerArm_R", "Hand_R",
    "UpperLeg_L", "LowerLeg_L", "Foot_L", "Toes_L", "UpperLeg_R", "LowerLeg_R", "Foot_R", "Toes_R",
)  # fmt: skip

_SHOWN = 6  # names per panel line; the rest are counted


def _names(items: list[str]) -> str:
    more = len(items) - _SHOWN
    return ", ".join(items[:_SHOWN]) + (f" (+{more} more)" if more > 0 else "")


def joint_map_from_rig(info: dict) -> dict[str, str]:
    """{bone: model joint} from a POST /rig answer, for the bones named otherwise than their
    model joint (the others need no entry)."""
    return {b: m for b, m in (info.get("joints") or {}).items() if b != m}


def rig_lines(info: dict) -> list[str]:
    """A POST /rig answer as short lines for the panel."""
    joints = info.get("joints") or {}
    kind = "the model's own skeleton" if info.get("kind") == "native" else "retargeted"
    scale = info.get("scale")
    lines = [f"{len(joints)} bones mapped ({kind}), up {info.get('up', '?')}"
             + (f", scale {scale:.4g}" if isinstance(scale, (int, float)) else "")]
    fps, model_fps = info.get("fps"), info.get("model_fps")
    if isinstance(fps, (int, float)):
        same = isinstance(model_fps, (int, float)) and abs(fps - model_fps) <= 1e-3 * model_fps
        lines.append(f"{fps:.4g} fps" + ("" if same or model_fps is None else f" (resampled to {model_fps:.4g})"))
    if info.get("carried"):
        lines.append(f"carried: {_names(list(info['carried']))}")
    if info.get("missing"):
        lines.append(f"no bone for: {_names(list(info['missing']))}")
    if info.get("supported") is False:
        lines.append(f"DMIN will refuse it: {info.get('reason') or 'unsupported'}")
    return lines


def guess_lines(mapping: dict[str, str], unmatched: list[str], why: str) -> list[str]:
    """The local guess's result as panel lines; ``why``: why the service was not asked."""
    lines = [f"guessed by name here ({why}): {len(mapping)} bones renamed"]
    if unmatched:
        lines.append(f"no bone for: {_names(unmatched)}")
    return lines
