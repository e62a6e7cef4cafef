"""The JSON clip form: a :class:`Motion` as plain JSON types (documented in docs/clip-format.md).

::

    {"skeleton": {"joints": [{"name": str, "parent": str | null, "offset": [x, y, z],
                              "channels": [str, ...]  (optional)}, ...]},
     "fps": 30,
     "root_positions": (F, 3),            # local position of the hierarchy root (joint 0)
     "rotations": (F, J, 4),              # local unit quaternions (w, x, y, z), joints in list order
     "joint_positions": {name: (F, 3)},   # optional: non-root joints with position channels
     "end_sites": {name: [x, y, z]}}      # optional

``motion_to_clip(m) -> dict`` and ``clip_to_motion(d, limits=None) -> Motion``. Every malformed
input raises :class:`ClipError` (a ``ValueError``) whose message starts with the JSON path of
the problem, e.g. ``rotations[3][2]: expected 4 numbers, got 3``. Zero-length quaternions are
refused; other non-unit quaternions are normalised; rotations are sign-unrolled in time (the
same contract as the BVH reader). Joints may be listed in any order as long as they form one
tree; a list in which a child comes before its parent is reordered depth-first from the root.

Conversion BVH -> Motion -> clip -> Motion -> BVH is lossless (channels within 1e-4): the clip
keeps each joint's channel layout and, by default, the position channels of every non-root
joint that has them (``positions="moving"`` keeps only those that differ from the OFFSET).
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Iterator, Mapping, Sequence
from typing import Any, Literal

import numpy as np
from dmin.motion import quat
from dmin.motion.bvh import DEFAULT_LIMITS, BVHLimits, writable_name
from dmin.motion.clip import POSITION_CHANNELS, ROTATION_CHANNELS, Motion

Array = np.ndarray

__all__ = ["ClipError", "motion_to_clip", "clip_to_motion"]

_VALID_CHANNELS = set(POSITION_CHANNELS) | set(ROTATION_CHANNELS)
_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_ZERO = 1e-8


class ClipError(ValueError):
    """A malformed clip. ``path`` is the JSON path of the offending value ("" for the whole)."""

    def __init__(self, path: str, message: str) -> None:
        self.path = path
        self.message = message
        super().__init__(f"{path}: {message}" if path else message)


def motion_to_clip(m: Motion, positions: Literal["channels", "moving"] = "channels", tol: float = 1e-6) -> dict[str, Any]:
    """The JSON clip form of ``m`` (plain lists and floats, ready for ``json.dumps``).

    ``positions="channels"`` (default) writes ``joint_positions`` for every non-root joint that
    has position channels; ``"moving"`` only for those whose positions differ from the OFFSET by
    more than ``tol`` somewhere (the others read back as their OFFSET).
    """
    if positions not in ("channels", "moving"):
        raise ValueError(f"positions must be 'channels' or 'moving', not {positions!r}")
    joints: list[dict[str, Any]] = []
    for j, name in enumerate(m.names):
        p = int(m.parents[j])
        joint: dict[str, Any] = {
            "name": name,
            "parent": None if p < 0 else m.names[p],
            "offset": [float(x) for x in m.offsets[j]],
        }
        if m.channels:
            joint["channels"] = list(m.channels[j])
        joints.append(joint)
    clip: dict[str, Any] = {
        "skeleton": {"joints": joints},
        "fps": 1.0 / float(m.frame_time),
        "root_positions": np.asarray(m.lpos[:, 0], dtype=np.float64).tolist(),
        "rotations": np.asarray(m.lrot, dtype=np.float64).tolist(),
    }
    jp: dict[str, Any] = {}
    for j in range(1, m.num_joints):
        if not m.has_positions(j):
            continue
        if positions == "moving" and np.abs(m.lpos[:, j] - m.offsets[j]).max(initial=0.0) <= tol:
            continue
        jp[m.names[j]] = np.asarray(m.lpos[:, j], dtype=np.float64).tolist()
    if jp:
        clip["joint_positions"] = jp
    if m.end_sites:
        clip["end_sites"] = {m.names[j]: [float(x) for x in v] for j, v in sorted(m.end_sites.items())}
    return clip


# The clip form's fields; "trajectory" is accepted (and ignored) so that a response's transition
# plus the before clip's skeleton and fps is a clip, as docs/service.md says.
_CLIP_KEYS = frozenset(
    ("skeleton", "fps", "root_positions", "rotations", "joint_positions", "end_sites", "trajectory")
)


def clip_to_motion(d: Any, limits: BVHLimits | None = None) -> Motion:
    """Validate a JSON clip and convert it to a :class:`Motion` (float64, unit, unrolled)."""
    limits = limits or DEFAULT_LIMITS
    if not isinstance(d, Mapping):
        raise ClipError("", f"expected a JSON object, got {_kind(d)}")
    for key in ("skeleton", "fps", "root_positions", "rotations"):
        if key not in d:
            raise ClipError(key, "missing")
    unknown = sorted(str(k) for k in d if k not in _CLIP_KEYS)
    if unknown:
        # A typo ("joint_position") must not be silently ignored.
        raise ClipError(_key_path("", unknown[0]).lstrip("."), "unknown field (not in the clip form)")

    names, parent_names, offsets, channels = _skeleton(d["skeleton"], limits)
    num_joints = len(names)
    index = {n: i for i, n in enumerate(names)}
    parents = []
    for i, p in enumerate(parent_names):
        if p is None:
            parents.append(-1)
        elif p not in index:
            raise ClipError(f"skeleton.joints[{i}].parent", f"unknown joint {p!r}")
        elif p == names[i]:
            raise ClipError(f"skeleton.joints[{i}].parent", "a joint cannot be its own parent")
        else:
            parents.append(index[p])
    roots = [i for i, p in enumerate(parents) if p < 0]
    if len(roots) != 1:
        where = ", ".join(repr(names[i]) for i in roots) or "none"
        raise ClipError("skeleton.joints", f"expected exactly one root joint (parent null), found {where}")
    order = _tree_order(parents, roots[0], names)

    fps = d["fps"]
    if not _is_number(fps) or not _finite(fps) or fps <= 0:
        raise ClipError("fps", f"expected a positive number, got {_show(fps)}")

    rot = _array(d["rotations"], "rotations", (None, num_joints, 4), ("frames", "joints", "numbers"))
    num_frames = rot.shape[0]
    if num_frames == 0:
        raise ClipError("rotations", "no frames")
    if num_frames > limits.max_frames:
        raise ClipError("rotations", f"{num_frames} frames, more than the limit of {limits.max_frames}")
    # Scaled by the largest component first: the norm of (1e308, 1e308, 0, 0) overflows to
    # inf, and dividing by it would turn a valid rotation into a zero quaternion.
    scale = np.abs(rot).max(axis=-1, initial=0.0)
    unit = rot / np.where(scale > 0, scale, 1.0)[..., None]
    unit_norms = np.linalg.norm(unit, axis=-1)
    norms = unit_norms * scale
    if (norms < _ZERO).any():
        f, j = np.argwhere(norms < _ZERO)[0]
        raise ClipError(f"rotations[{f}][{j}]", "zero-length quaternion")
    rot = unit / unit_norms[..., None]

    root_pos = _array(d["root_positions"], "root_positions", (num_frames, 3), ("frames", "numbers"))
    lpos = np.repeat(offsets[None], num_frames, axis=0)
    lpos[:, roots[0]] = root_pos
    for j, name, path, value in _by_joint(d, "joint_positions", "(F, 3)", index):
        if j == roots[0]:
            raise ClipError(path, "the root's positions belong in root_positions")
        declared = channels[j]
        if declared is not None and not any(c in POSITION_CHANNELS for c in declared):
            raise ClipError(path, f"joint {name!r} has no position channels")
        lpos[:, j] = _array(value, path, (num_frames, 3), ("frames", "numbers"))

    end_sites: dict[int, Array] = {}
    for j, _, path, value in _by_joint(d, "end_sites", "[x, y, z]", index):
        end_sites[j] = _array(value, path, (3,), ("numbers",))

    layout = _layout(channels, roots[0], d.get("joint_positions") or {}, names)
    if order != list(range(num_joints)):
        inv = {old: new for new, old in enumerate(order)}
        names = [names[i] for i in order]
        parents = [-1 if parents[i] < 0 else inv[parents[i]] for i in order]
        offsets = offsets[order]
        rot = rot[:, order]
        lpos = lpos[:, order]
        layout = [layout[i] for i in order]
        end_sites = {inv[j]: v for j, v in end_sites.items()}
    return Motion(
        names=names,
        parents=np.array(parents, dtype=np.int64),
        offsets=offsets,
        lrot=quat.unroll(rot, axis=0),
        lpos=lpos,
        frame_time=1.0 / float(fps),
        channels=layout,
        end_sites=end_sites,
    )


# ----------------------------------------------------------------------------- helpers


def _kind(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, Mapping):
        return "an object"
    if isinstance(v, Sequence | np.ndarray):
        return f"a list of {len(v)}"
    if _is_number(v):
        return "a number"
    return type(v).__name__


def _show(v: Any) -> str:
    return repr(v) if _is_number(v) or isinstance(v, str) else _kind(v)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool | np.bool_)


def _finite(v: Any) -> bool:
    """math.isfinite without its OverflowError: a JSON integer of 400 digits is not a float."""
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def _by_joint(d: Mapping[str, Any], key: str, value_form: str, index: Mapping[str, int]) -> Iterator[tuple[int, str, str, Any]]:
    """(joint, name, error path, value) of each entry of the optional {joint name: value} object
    ``d[key]``; a ClipError for a non-object or an unknown joint."""
    obj = d.get(key)
    if obj is None:
        return
    if not isinstance(obj, Mapping):
        raise ClipError(key, f"expected an object {{joint name: {value_form}}}, got {_kind(obj)}")
    for name, value in obj.items():
        path = _key_path(key, name)
        if name not in index:
            raise ClipError(path, f"unknown joint {name!r}")
        yield index[name], name, path, value


def _key_path(base: str, key: Any) -> str:
    return f"{base}.{key}" if isinstance(key, str) and _IDENT.match(key) else f"{base}[{key!r}]"


def _skeleton(sk: Any, limits: BVHLimits) -> tuple[list[str], list[str | None], Array, list[tuple[str, ...] | None]]:
    if not isinstance(sk, Mapping):
        raise ClipError("skeleton", f"expected an object with 'joints', got {_kind(sk)}")
    joints = sk.get("joints")
    if joints is None:
        raise ClipError("skeleton.joints", "missing")
    if not isinstance(joints, Sequence) or isinstance(joints, str):
        raise ClipError("skeleton.joints", f"expected a list of joints, got {_kind(joints)}")
    if not joints:
        raise ClipError("skeleton.joints", "no joints")
    if len(joints) > limits.max_joints:
        raise ClipError("skeleton.joints", f"{len(joints)} joints, more than the limit of {limits.max_joints}")
    names: list[str] = []
    parents: list[str | None] = []
    offsets = np.zeros((len(joints), 3))
    channels: list[tuple[str, ...] | None] = []
    seen: dict[str, int] = {}
    for i, jd in enumerate(joints):
        path = f"skeleton.joints[{i}]"
        if not isinstance(jd, Mapping):
            raise ClipError(path, f"expected an object, got {_kind(jd)}")
        name = jd.get("name")
        if not isinstance(name, str) or not name.strip():
            raise ClipError(f"{path}.name", f"expected a non-empty string, got {_show(name)}")
        if not writable_name(name):
            raise ClipError(
                f"{path}.name",
                f"{name!r} cannot be a BVH joint name: printable characters, single spaces, none at "
                "the ends, no braces, not a BVH keyword (ROOT, JOINT, End, OFFSET, CHANNELS, MOTION)",
            )
        if name in seen:
            raise ClipError(f"{path}.name", f"duplicate joint name {name!r} (also joints[{seen[name]}])")
        seen[name] = i
        if "parent" not in jd:
            raise ClipError(f"{path}.parent", "missing (use null for the root)")
        parent = jd["parent"]
        if parent is not None and not isinstance(parent, str):
            raise ClipError(f"{path}.parent", f"expected a joint name or null, got {_show(parent)}")
        if "offset" not in jd:
            raise ClipError(f"{path}.offset", "missing")
        offsets[i] = _array(jd["offset"], f"{path}.offset", (3,), ("numbers",))
        ch = jd.get("channels")
        if ch is not None:
            cpath = f"{path}.channels"
            if not isinstance(ch, Sequence) or isinstance(ch, str):
                raise ClipError(cpath, f"expected a list of channel names, got {_kind(ch)}")
            for k, c in enumerate(ch):
                if not isinstance(c, str) or c not in _VALID_CHANNELS:
                    raise ClipError(f"{cpath}[{k}]", f"unknown channel name {_show(c)}")
            if len(set(ch)) != len(ch):
                raise ClipError(cpath, "a channel appears twice")
            ch = tuple(ch)
        names.append(name)
        parents.append(parent)
        channels.append(ch)
    return names, parents, offsets, channels


def _tree_order(parents: list[int], root: int, names: list[str]) -> list[int]:
    """The input order if every parent precedes its children, else depth-first from the root;
    joints not reachable from the root are on a cycle."""
    if all(p < i for i, p in enumerate(parents)):
        return list(range(len(parents)))
    children: list[list[int]] = [[] for _ in parents]
    for i, p in enumerate(parents):
        if p >= 0:
            children[p].append(i)
    order: list[int] = []
    stack = [root]
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children[j]))
    if len(order) != len(parents):
        lost = sorted(set(range(len(parents))) - set(order))
        raise ClipError("skeleton.joints", "the parents form a cycle: " + ", ".join(repr(names[i]) for i in lost))
    return order


def _array(value: Any, path: str, shape: tuple[int | None, ...], what: tuple[str, ...]) -> Array:
    """A finite float64 array of ``shape`` (None = any length) from nested lists, or a ClipError
    naming the first bad element."""
    arr: Array | None = None
    if isinstance(value, list | tuple) and not value and len(shape) > 1 and shape[0] in (None, 0):
        # np.array([]) is 1-D; an empty list of frames is a (0, ...) array, refused by the caller.
        return np.zeros((0, *(s or 0 for s in shape[1:])))
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "iuf":
            arr = value.astype(np.float64)
    elif isinstance(value, list | tuple):
        try:
            arr = np.array(value, dtype=np.float64)
        except (ValueError, TypeError, OverflowError):
            arr = None
        # np.array turns "1.5" and true into numbers; JSON clips must use real numbers.
        if arr is not None and arr.ndim == len(shape):
            flat: Any = value
            for _ in range(len(shape) - 1):
                flat = itertools.chain.from_iterable(flat)
            if set(map(type, flat)) & {str, bytes, bool, np.bool_, np.str_}:
                arr = None
    if (
        arr is not None
        and arr.ndim == len(shape)
        and all(s is None or s == n for s, n in zip(shape, arr.shape, strict=True))
        and np.isfinite(arr).all()
    ):
        return arr
    _diagnose(value, path, shape, what)
    # _diagnose finds the bad element for anything JSON can hold; this is the safety net.
    dims = " x ".join("F" if s is None else str(s) for s in shape)
    raise ClipError(path, f"expected a {dims} array of finite numbers")


def _diagnose(value: Any, path: str, shape: tuple[int | None, ...], what: tuple[str, ...]) -> None:
    n = shape[0]
    if len(shape) == 1:
        if not isinstance(value, Sequence | np.ndarray) or isinstance(value, str) or (n is not None and len(value) != n):
            raise ClipError(path, f"expected {n} {what[0]}, got {_kind(value)}")
        for k, v in enumerate(value):
            if not _is_number(v):
                raise ClipError(f"{path}[{k}]", f"expected a number, got {_show(v)}")
            if not _finite(v):
                raise ClipError(f"{path}[{k}]", f"{v} is not finite (NaN and infinity are not allowed)")
        return
    if not isinstance(value, Sequence | np.ndarray) or isinstance(value, str):
        raise ClipError(path, f"expected a list of {what[0]}, got {_kind(value)}")
    if n is not None and len(value) != n:
        raise ClipError(path, f"expected {n} {what[0]}, got {len(value)}")
    for k, v in enumerate(value):
        _diagnose(v, f"{path}[{k}]", shape[1:], what[1:])


def _layout(channels: list[tuple[str, ...] | None], root: int, jp: Mapping[str, Any], names: list[str]) -> list[tuple[str, ...]]:
    """Each joint's BVH channels: as given, else 6 (positions + ZXY) for the root and joints
    with joint_positions, 3 (ZXY) for the others."""
    pos = ("Xposition", "Yposition", "Zposition")
    rot = ("Zrotation", "Xrotation", "Yrotation")
    out = []
    for j, ch in enumerate(channels):
        if ch is not None:
            out.append(ch)
        else:
            out.append(pos + rot if j == root or names[j] in jp else rot)
    return out
