"""The in-memory clip: a skeleton plus per-frame local transforms, as arrays.

A :class:`Motion` is what the BVH reader returns, what the JSON clip form converts to and from,
and what the service, the benchmark and training all work on. Rotations are unit quaternions
(w, x, y, z) in the joint's parent frame; positions are in the BVH's units (centimetres for the
Bandai data), Y up.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np

Array = np.ndarray

ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
FPS_RTOL = 1e-3
"""Relative tolerance for "the same frame rate": frame times are written with few digits."""


@dataclass
class Motion:
    """A clip.

    names: (J,) joint names, parents first.
    parents: (J,) int, parent index, -1 for the root.
    offsets: (J, 3) the skeleton's OFFSETs.
    lrot: (F, J, 4) local rotations, unit quaternions (w, x, y, z).
    lpos: (F, J, 3) local positions: a joint's position channels where it has them (they replace
        its OFFSET, as Blender reads BVH), its OFFSET otherwise.
    frame_time: seconds per frame.
    channels: (J,) the BVH channel names of each joint, in file order (kept so that a written BVH
        has the input's layout); joints without any are ``()``.
    end_sites: {joint index: (3,) offset} of the End Sites.
    """

    names: list[str]
    parents: Array
    offsets: Array
    lrot: Array
    lpos: Array
    frame_time: float
    channels: list[tuple[str, ...]] = field(default_factory=list)
    end_sites: dict[int, Array] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.lrot.shape[0])

    @property
    def num_joints(self) -> int:
        return len(self.names)

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def has_positions(self, j: int) -> bool:
        return any(c in POSITION_CHANNELS for c in self.channels[j]) if self.channels else j == 0

    def position_mask(self) -> Array:
        """(J,) bool, read-only: :meth:`has_positions` of every joint (memoised per channel
        layout: a request's clips share their skeleton's)."""
        return _position_mask(tuple(self.channels), self.num_joints)

    def slice(self, start: int, stop: int) -> Motion:
        """Frames [start, stop) as a new Motion sharing the skeleton."""
        return replace(self, lrot=self.lrot[start:stop].copy(), lpos=self.lpos[start:stop].copy())

    def with_frames(self, lrot: Array, lpos: Array) -> Motion:
        """The same skeleton and layout with other frames."""
        return replace(self, lrot=np.asarray(lrot, dtype=np.float64), lpos=np.asarray(lpos, dtype=np.float64))


@lru_cache(maxsize=256)
def _position_mask(channels: tuple[tuple[str, ...], ...], joints: int) -> Array:
    if channels:
        mask = np.array([any(c in POSITION_CHANNELS for c in ch) for ch in channels], dtype=bool)
    else:
        mask = np.arange(joints) == 0
    mask.setflags(write=False)
    return mask
