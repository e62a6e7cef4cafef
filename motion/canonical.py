"""The canonical frame: a window expressed relative to one of its frames.

The reference frame's root ground position (the trajectory joint's world position with the up
coordinate zeroed) moves to the origin, and the whole character is rotated about the up axis so
that it faces +X. Facing is ``cross(left, up)`` where ``left`` is the vector from the right to
the left hip, projected on the ground (:func:`facing`). :func:`canonicalize` is the plain
construction (:func:`dmin.motion.image.make_window`, the benchmark);
:mod:`dmin.motion.fast_image` applies the same :func:`facing` to joint positions it already has
(the service, training), so that the network always sees the same frame of reference.

Only the hierarchy's root joint (index 0) is changed: a rigid transform of joint 0 moves the
whole body.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from dmin.motion import quat
from dmin.motion.kinematics import fk

Array = np.ndarray

UP = np.array([0.0, 1.0, 0.0])


@dataclass(frozen=True)
class Rigid:
    """x' = mul_vec(rot, x) + pos; rot (..., 4), pos (..., 3)."""

    rot: Array
    pos: Array

    def inverse(self) -> Rigid:
        r = quat.inv(self.rot)
        return Rigid(r, -quat.mul_vec(r, self.pos))

    def move(self, points: Array) -> Array:
        """points (..., 3) -> x' (..., 3); rot and pos broadcast against the leading axes."""
        return quat.mul_vec(self.rot, points) + self.pos


def facing(root: Array, hip_l: Array, hip_r: Array, yaw: float | Array = 0.0) -> Rigid:
    """The transform to the canonical frame from world positions (..., 3) of the trajectory
    joint and the hips at the reference frame -> Rigid with rot (..., 4), pos (..., 3).
    ``yaw`` (radians, scalar or (...,)) turns the canonical frame further about the up axis."""
    forward = np.cross(hip_l - hip_r, UP)
    forward[..., 1] = 0.0
    # Angle that takes forward onto +X about +Y: rotating (x, z) by +a about Y maps x->x cos a + z sin a.
    angle = np.arctan2(forward[..., 2], forward[..., 0])
    if np.any(yaw):
        angle = angle + yaw
    rot = quat.from_angle_axis(angle, np.broadcast_to(UP, forward.shape))
    ground = root.copy()
    ground[..., 1] = 0.0
    return Rigid(rot, -quat.mul_vec(rot, ground))


def reference(
    lrot: Array, lpos: Array, parents: Array, frame: int, root: int, hips: tuple[int, int]
) -> Rigid:
    """The transform that takes frame ``frame`` of a window to the canonical frame.

    lrot (..., F, J, 4), lpos (..., F, J, 3) -> Rigid with rot (..., 4), pos (..., 3).
    ``root`` is the trajectory joint, ``hips`` = (left hip, right hip) joint indices.
    """
    _, gpos = fk(lrot[..., frame, :, :], lpos[..., frame, :, :], parents)
    return facing(gpos[..., root, :], gpos[..., hips[0], :], gpos[..., hips[1], :])


def apply(lrot: Array, lpos: Array, xf: Rigid) -> tuple[Array, Array]:
    """Apply a rigid transform to a window: lrot (..., F, J, 4), lpos (..., F, J, 3)."""
    lrot = lrot.copy()
    lpos = lpos.copy()
    r = xf.rot[..., None, :]
    lrot[..., 0, :] = quat.mul(r, lrot[..., 0, :])
    lpos[..., 0, :] = quat.mul_vec(r, lpos[..., 0, :]) + xf.pos[..., None, :]
    return lrot, lpos


def canonicalize(
    lrot: Array, lpos: Array, parents: Array, frame: int, root: int, hips: tuple[int, int]
) -> tuple[Array, Array, Rigid]:
    """Express a window in the canonical frame of ``frame``; returns the transform too, so that
    :func:`apply` with ``xf.inverse()`` takes generated frames back to the clip's frame."""
    xf = reference(lrot, lpos, parents, frame, root, hips)
    lrot_c, lpos_c = apply(lrot, lpos, xf)
    return lrot_c, lpos_c, xf
