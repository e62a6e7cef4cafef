"""Matching an armature's bone names to the model's joints (pure Python: no bpy)."""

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
