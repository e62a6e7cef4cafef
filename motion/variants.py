"""The same motion on other rigs: renamed to other naming conventions, with joints inserted or
added, with other joint frames (another zero-pose convention), Z up, in other units.

These build the foreign rigs that the rig mapping (:mod:`dmin.motion.rig`) is tested and
benchmarked on from a clip of the model's own skeleton; a tool integrating the service can use
them the same way. Every function returns a new :class:`~dmin.motion.clip.Motion`.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from dmin.motion import quat
from dmin.motion.clip import Motion

Array = np.ndarray

BANDAI = ["joint_Root", "Hips", "Spine", "Chest", "Neck", "Head",
          "Shoulder_L", "UpperArm_L", "LowerArm_L", "Hand_L", "Shoulder_R", "UpperArm_R", "LowerArm_R", "Hand_R",
          "UpperLeg_L", "LowerLeg_L", "Foot_L", "Toes_L", "UpperLeg_R", "LowerLeg_R", "Foot_R", "Toes_R"]  # fmt: skip


def convention(centre: list[str], arm: tuple[str, ...], leg: tuple[str, ...], sides: tuple[str, str]) -> list[str]:
    """Bandai's order: the centre, the arms (left, right), the legs (left, right)."""
    return [*centre, *(n.replace("#", s) for s in sides for n in arm), *(n.replace("#", s) for s in sides for n in leg)]


# Bandai's 22 joints under each convention's names, in Bandai's order.
CONVENTIONS = {
    "mixamo": convention(["mixamorig:Armature", "mixamorig:Hips", "mixamorig:Spine", "mixamorig:Spine2", "mixamorig:Neck", "mixamorig:Head"],
                          ("mixamorig:#Shoulder", "mixamorig:#Arm", "mixamorig:#ForeArm", "mixamorig:#Hand"),
                          ("mixamorig:#UpLeg", "mixamorig:#Leg", "mixamorig:#Foot", "mixamorig:#ToeBase"), ("Left", "Right")),
    "cc": convention(["CC_Base_BoneRoot", "CC_Base_Hip", "CC_Base_Waist", "CC_Base_Spine02", "CC_Base_NeckTwist01", "CC_Base_Head"],
                      ("CC_Base_#_Clavicle", "CC_Base_#_Upperarm", "CC_Base_#_Forearm", "CC_Base_#_Hand"),
                      ("CC_Base_#_Thigh", "CC_Base_#_Calf", "CC_Base_#_Foot", "CC_Base_#_ToeBase"), ("L", "R")),
    "unreal": convention(["root", "pelvis", "spine_01", "spine_03", "neck_01", "head"],
                          ("clavicle_#", "upperarm_#", "lowerarm_#", "hand_#"), ("thigh_#", "calf_#", "foot_#", "ball_#"), ("l", "r")),
    "unity": convention(["Root", "Hips", "Spine", "Chest", "Neck", "Head"],
                         ("#Shoulder", "#UpperArm", "#LowerArm", "#Hand"), ("#UpperLeg", "#LowerLeg", "#Foot", "#Toes"), ("Left", "Right")),
    "humanik": convention(["Reference", "Hips", "Spine", "Spine1", "Neck", "Head"],
                           ("#Shoulder", "#Arm", "#ForeArm", "#Hand"), ("#UpLeg", "#Leg", "#Foot", "#ToeBase"), ("Left", "Right")),
    "rokoko": convention(["Reference", "Hips", "Spine1", "Spine4", "Neck", "Head"],
                          ("#Shoulder", "#Arm", "#ForeArm", "#Hand"), ("#Thigh", "#Shin", "#Foot", "#Toe"), ("Left", "Right")),
    "cgspeed": convention(["root", "hip", "abdomen", "chest", "neck", "head"],
                           ("#Collar", "#Shldr", "#ForeArm", "#Hand"), ("#Thigh", "#Shin", "#Foot", "#Toe"), ("l", "r")),
    "cmu-asf": convention(["Root", "Hips", "LowerBack", "Spine1", "Neck", "Head"],
                           ("#Shoulder", "#Arm", "#ForeArm", "#Hand"), ("#UpLeg", "#Leg", "#Foot", "#ToeBase"), ("Left", "Right")),
    "rigify": convention(["root", "DEF-spine", "DEF-spine.001", "DEF-spine.003", "DEF-spine.004", "DEF-spine.006"],
                          ("DEF-shoulder.#", "DEF-upper_arm.#", "DEF-forearm.#", "DEF-hand.#"),
                          ("DEF-thigh.#", "DEF-shin.#", "DEF-foot.#", "DEF-toe.#"), ("L", "R")),
    "smpl": convention(["root", "Pelvis", "Spine1", "Spine3", "Neck", "Head"],
                        ("#_Collar", "#_Shoulder", "#_Elbow", "#_Wrist"), ("#_Hip", "#_Knee", "#_Ankle", "#_Foot"), ("L", "R")),
}  # fmt: skip


def renamed(m: Motion, names: list[str]) -> Motion:
    return replace(m, names=list(names))


def insert_joint(m: Motion, parent: str, name: str, children: list[str], offset: Array | None = None) -> Motion:
    """A joint between ``parent`` and ``children`` that changes no world transform: at the
    parent's origin plus ``offset``, identity rotation, the children's offsets shortened."""
    p = m.names.index(parent)
    off = np.zeros(3) if offset is None else np.asarray(offset, dtype=float)
    order = list(range(p + 1)) + [-1] + list(range(p + 1, m.num_joints))
    old_to_new = {o: k for k, o in enumerate(order) if o >= 0}
    new = order.index(-1)
    kids = {m.names.index(c) for c in children}
    parents, names = [], []
    lrot = np.empty((m.num_frames, m.num_joints + 1, 4))
    lpos = np.empty((m.num_frames, m.num_joints + 1, 3))
    offsets = np.empty((m.num_joints + 1, 3))
    channels = []
    for k, o in enumerate(order):
        if o < 0:
            parents.append(old_to_new[p])
            names.append(name)
            lrot[:, k] = quat.eye()
            lpos[:, k] = off
            offsets[k] = off
            channels.append(("Xrotation", "Yrotation", "Zrotation"))
            continue
        op = int(m.parents[o])
        parents.append(new if o in kids else (old_to_new[op] if op >= 0 else -1))
        names.append(m.names[o])
        lrot[:, k] = m.lrot[:, o]
        lpos[:, k] = m.lpos[:, o] - (off if o in kids else 0.0)
        offsets[k] = m.offsets[o] - (off if o in kids else 0.0)
        channels.append(m.channels[o])
    ends = {old_to_new[j]: v for j, v in m.end_sites.items()}
    return Motion(names, np.array(parents), offsets, lrot, lpos, m.frame_time, channels, ends)


def add_leaf(m: Motion, parent: str, name: str, offset: tuple[float, float, float], rng: np.random.Generator) -> Motion:
    """An extra joint that moves on its own (a finger, a twist bone, a prop), as the last joint."""
    p = m.names.index(parent)
    f = m.num_frames
    rot = quat.from_angle_axis(np.linspace(0.0, 1.0, f), np.broadcast_to(rng.normal(size=3), (f, 3)))
    return Motion(
        [*m.names, name],
        np.append(m.parents, p),
        np.vstack([m.offsets, offset]),
        np.concatenate([m.lrot, rot[:, None]], axis=1),
        np.concatenate([m.lpos, np.broadcast_to(offset, (f, 1, 3))], axis=1),
        m.frame_time,
        [*m.channels, ("Zrotation", "Xrotation", "Yrotation")],
        dict(m.end_sites),
    )


def reorient(m: Motion, rng: np.random.Generator) -> Motion:
    """The same motion with every joint's frame turned by its own constant rotation C (another
    zero-pose convention): lrot' = inv(C_parent) lrot C, offsets' = inv(C_parent) offsets."""
    c = quat.normalize(rng.normal(size=(m.num_joints, 4)))
    lrot, lpos, offsets = m.lrot.copy(), m.lpos.copy(), m.offsets.copy()
    for j in range(m.num_joints):
        p = int(m.parents[j])
        cp = c[p] if p >= 0 else quat.eye()
        lrot[:, j] = quat.mul(quat.inv_mul(cp, m.lrot[:, j]), c[j])
        lpos[:, j] = quat.inv_mul_vec(cp, m.lpos[:, j])
        offsets[j] = quat.inv_mul_vec(cp, m.offsets[j])
    ends = {j: quat.inv_mul_vec(c[j], v) for j, v in m.end_sites.items()}
    return replace(m, lrot=lrot, lpos=lpos, offsets=offsets, end_sites=ends)


def z_up(m: Motion, scale: float) -> Motion:
    """The same motion in a Z-up world, in other units."""
    u = quat.between(np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    lrot, lpos = m.lrot.copy(), m.lpos * scale
    lrot[:, 0] = quat.mul(u, m.lrot[:, 0])
    lpos[:, 0] = quat.mul_vec(u, lpos[:, 0])
    ends = {j: v * scale for j, v in m.end_sites.items()}
    return replace(m, lrot=lrot, lpos=lpos, offsets=m.offsets * scale, end_sites=ends)
