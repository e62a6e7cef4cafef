"""Inner keys and a root path of one request, in the clip's own skeleton and frames.

:func:`read` checks a request's ``keys`` and ``root_path`` against the clips (422s naming the
key or the point) and returns them as arrays: each key a full local pose of the clip's
skeleton, the path as trajectory-joint world positions. The pipeline puts them into the
generator's canvas (known rows, :func:`dmin.motion.image.add_keys`; a root path,
:func:`~dmin.motion.image.add_root_path`), makes the generated root follow the path before the
IK (:func:`follow_path`), and pins the answer to the keys in the clip's skeleton (:func:`pin`).
:func:`through_keys` is the interpolation through the keys: method ``slerp``, and the clip
joints that no model joint drives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from dmin.motion import quat
from dmin.motion.bvh import NUMBER
from dmin.motion.clip import Motion
from dmin.motion.interp import interpolate_keys
from dmin.motion.kinematics import fk, subset_parents, with_ancestors
from dmin.service.bvhcodec import Skeleton, to_motions
from dmin.service.errors import APIError
from dmin.service.schemas import InterpolateRequest, Key

Array = np.ndarray

UNIT_TOL = 1e-3  # |q| may differ from 1 by this much (rounded output of another tool)
MAX_COORDINATE = 1e9  # as the clip readers


@dataclass
class Conditions:
    """frames (K,) 1-based transition frames of the keys, sorted; lrot (K, J, 4), lpos (K, J, 3)
    their poses; path_frames (P,) 1-based, path (P, 3) trajectory-joint world positions,
    weight in [0, 1]."""

    frames: Array
    lrot: Array
    lpos: Array
    path_frames: Array
    path: Array
    weight: float

    @property
    def has_keys(self) -> bool:
        return len(self.frames) > 0

    @property
    def has_path(self) -> bool:
        return len(self.path_frames) > 0 and self.weight > 0.0


def _bad(code: str, message: str, details: dict) -> APIError:
    return APIError(422, code, message, details)


def read(req: InterpolateRequest, before: Motion, skeleton: Skeleton | None, n: int | None) -> Conditions | None:
    """The request's keys and root path (None: neither), checked against the before clip's
    skeleton and the transition length ``n`` (clip frames; keys need it given)."""
    if not req.keys and req.root_path is None:
        return None
    if n is None or req.frames is None:
        raise _bad("frames_required", "keys and root_path need frames: the transition length they count in", {})
    seen: dict[int, int] = {}
    poses = []
    for i, key in enumerate(req.keys or []):
        if not 1 <= key.frame <= n:
            raise _bad("invalid_key", f"keys[{i}]: frame {key.frame} is outside the transition's 1..{n}", {"key": i, "frame": key.frame, "n": n})
        if key.frame in seen:
            raise _bad("invalid_key", f"keys[{i}]: frame {key.frame} has a key already (keys[{seen[key.frame]}])", {"key": i, "frame": key.frame})
        seen[key.frame] = i
        poses.append((key.frame, *_pose(i, key, before, skeleton)))
    poses.sort(key=lambda p: p[0])
    j = before.num_joints
    frames = np.array([p[0] for p in poses], dtype=np.int64)
    lrot = np.stack([p[1] for p in poses]) if poses else np.zeros((0, j, 4))
    lpos = np.stack([p[2] for p in poses]) if poses else np.zeros((0, j, 3))
    path_frames, path, weight = np.zeros(0, dtype=np.int64), np.zeros((0, 3)), 0.0
    if req.root_path is not None:
        used: set[int] = set()
        pts = []
        for i, pt in enumerate(req.root_path.points):
            if not 1 <= pt.frame <= n:
                raise _bad("invalid_root_path", f"root_path.points[{i}]: frame {pt.frame} is outside the transition's 1..{n}", {"point": i, "frame": pt.frame, "n": n})
            if pt.frame in used:
                raise _bad("invalid_root_path", f"root_path.points[{i}]: frame {pt.frame} has a point already", {"point": i, "frame": pt.frame})
            used.add(pt.frame)
            pts.append((pt.frame, _vector(pt.position, f"root_path.points[{i}].position", "invalid_root_path", {"point": i})))
        pts.sort(key=lambda p: p[0])
        path_frames = np.array([p[0] for p in pts], dtype=np.int64)
        path = np.stack([p[1] for p in pts])
        weight = float(req.root_path.weight)
    return Conditions(frames, lrot, lpos, path_frames, path, weight)


def _vector(v: list[float], where: str, code: str, details: dict) -> Array:
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise _bad(code, f"{where}: expected 3 finite numbers", {**details, "length": len(v)})
    a = np.asarray(v, dtype=np.float64)
    if np.abs(a).max() > MAX_COORDINATE:
        raise _bad("coordinates_out_of_range", f"{where}: a coordinate above {MAX_COORDINATE:g}", details)
    return a


def _pose(i: int, key: Key, before: Motion, skeleton: Skeleton | None) -> tuple[Array, Array]:
    """One key's local pose (J, 4), (J, 3) in the before clip's skeleton."""
    where = f"keys[{i}]"
    if (key.bvh is None) == (key.rotations is None):
        raise _bad("invalid_key", f"{where}: give the pose as bvh (a frame line) or as rotations, one of them", {"key": i})
    if key.bvh is not None:
        if skeleton is None:
            raise _bad("invalid_key", f"{where}: a bvh frame line needs a BVH before clip; give rotations", {"key": i})
        toks = key.bvh.split()
        if len(toks) != skeleton.num_channels:
            raise _bad("invalid_key", f"{where}: the frame line has {len(toks)} values; the skeleton has {skeleton.num_channels} channels", {"key": i, "values": len(toks), "channels": skeleton.num_channels})
        bad = next((k for k, t in enumerate(toks) if not NUMBER.match(t)), None)
        if bad is not None:
            raise _bad("invalid_key", f"{where}: value {bad + 1} of the frame line is not a number", {"key": i, "value": bad + 1})
        values = np.array([float(t) for t in toks])
        if not np.isfinite(values).all() or np.abs(values).max() > MAX_COORDINATE:
            raise _bad("coordinates_out_of_range", f"{where}: a value of the frame line is out of range", {"key": i})
        m = to_motions(skeleton, values[None, None], [before.frame_time])[0]
        return m.lrot[0], m.lpos[0]
    j = before.num_joints
    rot = key.rotations or []
    if len(rot) != j or any(len(q) != 4 for q in rot):
        raise _bad("invalid_key", f"{where}: rotations must be ({j}, 4), one quaternion per joint of the clip", {"key": i, "joints": j})
    q = np.asarray(rot, dtype=np.float64)
    if not np.isfinite(q).all():
        raise _bad("invalid_key", f"{where}: rotations hold a non-finite number", {"key": i})
    norm = np.linalg.norm(q, axis=-1)
    off = int(np.argmax(np.abs(norm - 1.0)))
    if abs(norm[off] - 1.0) > UNIT_TOL:
        raise _bad("invalid_key", f"{where}: the quaternion of {before.names[off]!r} is not unit (|q| = {norm[off]:.6g})", {"key": i, "joint": before.names[off], "norm": float(norm[off])})
    lpos = before.lpos[-1].copy()
    if key.root_position is None:
        raise _bad("invalid_key", f"{where}: rotations need root_position", {"key": i})
    lpos[0] = _vector(key.root_position, f"{where}.root_position", "invalid_key", {"key": i})
    index = {n: k for k, n in enumerate(before.names)}
    for name, v in (key.joint_positions or {}).items():
        if name not in index or not before.has_positions(index[name]):
            raise _bad("invalid_key", f"{where}: joint_positions names {name[:64]!r}, not a joint with position channels", {"key": i})
        lpos[index[name]] = _vector(v, f"{where}.joint_positions", "invalid_key", {"key": i})
    return q / norm[:, None], lpos


def model_rows(frames: Array, n_clip: int, n_model: int) -> Array:
    """Clip transition frames (K,) 1-based -> the nearest model frames (K,) 1-based (the same
    frames at the model's rate when the rates agree)."""
    if n_clip == n_model:
        return frames.copy()
    return np.clip(np.rint(frames * (n_model + 1) / (n_clip + 1)).astype(np.int64), 1, n_model)


def through_keys(key0: tuple[Array, Array], key1: tuple[Array, Array], cond: Conditions | None, n: int) -> tuple[Array, Array]:
    """Local transforms (n, J, 4), (n, J, 3) at transition frames 1..n: SLERP/LERP from the
    last before-frame key0 through every inner key to the first after-frame key1 ((J, 4),
    (J, 3) each), piecewise."""
    t = np.arange(1, n + 1, dtype=np.float64)
    if cond is None or not cond.has_keys:
        return interpolate_keys(key0, key1, t / (n + 1))
    at = np.concatenate([[0.0], cond.frames.astype(np.float64), [n + 1.0]])
    rots = np.concatenate([key0[0][None], cond.lrot, key1[0][None]])
    poss = np.concatenate([key0[1][None], cond.lpos, key1[1][None]])
    seg = np.clip(np.searchsorted(at, t, side="right") - 1, 0, len(at) - 2)
    u = (t - at[seg]) / (at[seg + 1] - at[seg])
    return interpolate_keys((rots[seg], poss[seg]), (rots[seg + 1], poss[seg + 1]), u)


def follow_path(lrot: Array, lpos: Array, parents: Array, joint: int, carrier: int, frames: Array, path: Array, weight: float) -> Array:
    """The local positions lpos (n, J, 3) with joint ``joint``'s world position moved ``weight``
    of the way onto ``path`` (P, 3) at the 1-based transition frames ``frames`` (P,), through
    the local position of ``carrier`` (the joint or an ancestor of it with position channels).
    Frames between path points move by the interpolated correction, fading to zero at the
    seams, so that the root stays smooth. lrot (n, J, 4)."""
    n = len(lrot)
    chain = with_ancestors(parents, [joint])  # root first, joint last
    grot, gpos = fk(lrot[:, chain], lpos[:, chain], subset_parents(parents, chain))
    p = gpos[:, -1]
    delta = np.zeros((n, 3))
    at = frames - 1
    delta[at] = weight * (path - p[at])
    if len(at) < n:
        # The frames without a point take the correction interpolated between the points
        # around them, fading to nothing at the key frames on both sides (index -1 and n):
        # no step next to a point or at a seam.
        free = np.setdiff1d(np.arange(n), at)
        xs = np.concatenate([[-1], at, [n]])
        for axis in range(3):
            delta[free, axis] = np.interp(free, xs, np.concatenate([[0.0], delta[at, axis], [0.0]]))
    par = int(parents[carrier])
    out = lpos.copy()
    out[:, carrier] += delta if par < 0 else quat.inv_mul_vec(grot[:, chain.index(par)], delta)
    return out


def pin(lrot: Array, lpos: Array, cond: Conditions | None) -> None:
    """The transition (n, J, 4), (n, J, 3) in the clip's skeleton, set exactly to every key, in
    place."""
    if cond is None or not cond.has_keys:
        return
    lrot[cond.frames - 1] = cond.lrot
    lpos[cond.frames - 1] = cond.lpos
