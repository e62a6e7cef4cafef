"""Foot contacts from world positions: low and (horizontally) still.

Default thresholds are for the Bandai-Namco-Research-Motiondataset-2 skeleton (centimetres, Y
up, 30 fps), measured on its walk, run, turn and in-place clips with forward kinematics of the
BVH: the floor is at y = 0; a planted ankle (``Foot_*``) sits at 11.7 cm and a planted toe joint
(``Toes_*``) at 4.25 cm, with horizontal speeds under 0.1 cm/frame (median) during stance, while
swing speeds are 5 to 20 cm/frame. The height thresholds are the rest heights plus about 2.3 cm;
the speed threshold is 1 cm/frame (30 cm/s): looser thresholds plant feet that are already
sliding at heel strike and toe-off, stricter ones make contacts flicker.

These are lengths of that skeleton. For any other (metres, inches, a child), scale them by its
leg length over :data:`LEG_LENGTH`, as :func:`ik.fix.fix_legs` does by default, so that the same
motion in other units gets the same contacts.
"""

from __future__ import annotations

import numpy as np

Array = np.ndarray

FOOT_HEIGHT = 14.0
"""cm: ankle (Foot_L/Foot_R) contact height threshold; the Bandai ankle rests at 11.7 cm."""

TOE_HEIGHT = 6.5
"""cm: toe (Toes_L/Toes_R) contact height threshold; the Bandai toe joint rests at 4.25 cm."""

CONTACT_SPEED = 2.0
"""cm/frame (at 30 fps, i.e. 60 cm/s): horizontal speed below which a low joint is in contact.
Chosen on the Bandai validation clips with generator 5.0.0 (docs/benchmarks.md, "The IK's
contacts"): a foot the generator draws gliding near the floor is planted, at little cost in
L2P."""

LEG_LENGTH = 80.0665
"""cm: hip -> knee -> foot (thigh plus shin bone) of the Bandai skeleton, the skeleton the
thresholds above are for."""


def horizontal_speed(gpos_joint: Array, up: int = 1) -> Array:
    """Speed in the ground plane, (..., F, 3) -> (..., F), in position units per frame.

    Central differences inside, one-sided at the first and last frame (as ``np.gradient``); a
    single frame has speed 0 (no motion to see).
    """
    gpos_joint = np.asarray(gpos_joint, dtype=np.float64)
    if gpos_joint.shape[-2] < 2:
        return np.zeros(gpos_joint.shape[:-1])
    flat = gpos_joint.copy()
    flat[..., up] = 0.0  # only the ground-plane motion counts
    v = np.empty_like(flat)
    v[..., 1:-1, :] = 0.5 * (flat[..., 2:, :] - flat[..., :-2, :])  # central inside
    v[..., :1, :] = flat[..., 1:2, :] - flat[..., :1, :]  # one-sided at the ends
    v[..., -1:, :] = flat[..., -1:, :] - flat[..., -2:-1, :]
    return np.sqrt(np.sum(v * v, axis=-1))


def contacts(
    gpos_joint: Array, height_threshold: float | Array, speed_threshold: float | Array = CONTACT_SPEED, up: int = 1
) -> Array:
    """Contact flags of a joint over frames.

    gpos_joint: (..., F, 3) world positions (frames on axis -2).
    height_threshold: a joint is low when its ``up`` coordinate is below this (e.g. FOOT_HEIGHT
        or TOE_HEIGHT); speed_threshold: and still when its horizontal speed (per frame, see
        :func:`horizontal_speed`) is below this. Both broadcast against (..., F), so one call can
        take per-joint thresholds shaped (..., 1).
    up: the index of the up axis (1: Y up).

    Returns bool (..., F): low and still.
    """
    gpos_joint = np.asarray(gpos_joint, dtype=np.float64)
    low = gpos_joint[..., up] < height_threshold
    return low & (horizontal_speed(gpos_joint, up) < speed_threshold)
