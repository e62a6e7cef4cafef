"""Training windows cut from the dataset cache, built with the same numpy code as the service.

A window is ``context`` frames, a gap of n frames and ``context`` frames, canonicalised at the
last frame before the gap (:func:`motion.image.make_window`). The sampler draws clips in
proportion to the number of windows they hold, so long takes are not under-sampled.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from dmin.motion import quat
from dmin.motion.canonical import canonicalize
from dmin.motion.image import Layout, encode, place
from dmin.motion.kinematics import fk

Array = np.ndarray


@dataclass
class Batch:
    """motion (B, T, D) canvas with the gap unknown, target (B, T, D) the ground truth canvas,
    mask (B, T, 2), ref_lpos (B, J, 3), gaps (B,) int."""

    motion: Array
    target: Array
    mask: Array
    ref_lpos: Array
    gaps: Array


def gap_lengths(rng: np.random.Generator, size: int, max_gap: int, short: int = 45, p_short: float = 0.8) -> Array:
    """Gap lengths for training: mostly 1..short (where the benchmark and most requests are),
    the rest up to max_gap so that one model covers every gap."""
    n_short = rng.integers(1, short + 1, size=size)
    n_long = rng.integers(short + 1, max_gap + 1, size=size)
    return np.where(rng.random(size) < p_short, n_short, n_long)


def cut_window(lrot: Array, lpos: Array, start: int, n: int, layout: Layout) -> tuple[Array, Array, Array, Array]:
    """Frames [start, start + 2C + n) of a clip -> (motion canvas, target canvas, mask, ref_lpos)."""
    c = layout.context
    stop = start + 2 * c + n
    lr, lp, _ = canonicalize(lrot[start:stop], lpos[start:stop], np.asarray(layout.parents), c - 1, layout.root, layout.hips)
    img = encode(lr, lp, layout, ref=c - 1)
    canvas, mask, (s, e) = place(img[:c], img[c + n :], n, layout.canvas)
    target = canvas.copy()
    target[s:e] = img[c : c + n]
    return canvas, target, mask, lp[c - 1]


def fast_window(lrot: Array, lpos: Array, gpos: Array, start: int, n: int, layout: Layout) -> tuple[Array, Array, Array, Array]:
    """:func:`cut_window` without per-window FK, for the training loop.

    Canonicalising only moves joint 0 rigidly, so the image of a window is the clip's
    precomputed world positions (gpos (N, J, 3)) and local rotations under one rotation about
    the up axis. Must equal cut_window (tested).
    """
    c = layout.context
    stop = start + 2 * c + n
    r = start + c - 1
    g_ref = gpos[r].astype(np.float64)
    left = g_ref[layout.hips[0]] - g_ref[layout.hips[1]]
    fwd = np.array([-left[2], 0.0, left[0]])  # cross(left, up) on the ground plane
    rot = quat.from_angle_axis(np.arctan2(fwd[2], fwd[0]), np.array([0.0, 1.0, 0.0]))
    ground = g_ref[layout.root].copy()
    ground[1] = 0.0
    q = lrot[start:stop].astype(np.float64)
    q[:, 0] = quat.mul(rot, q[:, 0])
    q = q * np.where(q[c - 1 : c, :, :1] < 0.0, -1.0, 1.0)
    # make_window unrolls the after-context straight from the last frame before the gap (the
    # gap frames are unknown there); do the same so that training sees the service's signs.
    flip = np.sum(q[c + n] * q[c - 1], axis=-1) < 0.0
    q[c + n :, flip] *= -1.0
    cols = [layout.root, *layout.leg_joints]
    pos = quat.mul_vec(rot, gpos[start:stop][:, cols].astype(np.float64) - ground)
    L = stop - start
    img = np.concatenate([q.reshape(L, -1), pos.reshape(L, -1)], axis=-1).astype(np.float32)
    canvas, mask, (s, e) = place(img[:c], img[c + n :], n, layout.canvas)
    target = canvas.copy()
    target[s:e] = img[c : c + n]
    ref_lpos = lpos[r].astype(np.float64).copy()
    ref_lpos[0] = quat.mul_vec(rot, ref_lpos[0] - ground)
    return canvas, target, mask, ref_lpos


class WindowSampler:
    """Random windows from a set of clips.

    lrot (N, J, 4), lpos (N, J, 3): all frames; starts, lengths (C,): the clips to draw from.
    World positions of all frames are computed once so that a window costs no FK.
    """

    def __init__(self, lrot: Array, lpos: Array, starts: Array, lengths: Array, layout: Layout, seed: int = 0) -> None:
        self.lrot, self.lpos = lrot, lpos
        self.starts, self.lengths = np.asarray(starts), np.asarray(lengths)
        self.layout = layout
        self.rng = np.random.default_rng(seed)
        self.gpos = np.empty(lpos.shape, dtype=np.float32)
        for a in range(0, len(lrot), 65536):
            self.gpos[a : a + 65536] = fk(lrot[a : a + 65536].astype(np.float64), lpos[a : a + 65536].astype(np.float64), layout.parents)[1]

    def draw(self, n: int) -> tuple[int, int]:
        """A clip start frame (absolute) for a window of gap n."""
        need = 2 * self.layout.context + n
        room = np.maximum(self.lengths - need + 1, 0)
        if room.sum() == 0:
            raise ValueError(f"no clip is long enough for a gap of {n}")
        i = self.rng.choice(len(room), p=room / room.sum())
        return int(self.starts[i] + self.rng.integers(0, room[i])), need

    @property
    def max_gap(self) -> int:
        """The longest gap these clips can hold (the layout's maximum on real data)."""
        return int(min(self.layout.max_gap, self.lengths.max() - 2 * self.layout.context))

    def sample(self, batch: int, gaps: Array | None = None) -> Batch:
        if gaps is None:
            top = self.max_gap
            gaps = gap_lengths(self.rng, batch, top, short=min(45, top))
        items = []
        for n in gaps:
            s, need = self.draw(int(n))
            items.append(fast_window(self.lrot, self.lpos, self.gpos, s, int(n), self.layout))
        motion, target, mask, ref = (np.stack(x) for x in zip(*items, strict=True))
        return Batch(motion, target, mask, ref, np.asarray(gaps))


def fixed_windows(sampler: WindowSampler, count: int, gaps: tuple[int, ...] = (5, 15, 30, 45)) -> Batch:
    """A deterministic validation set: ``count`` windows spread over ``gaps``."""
    per = np.repeat(np.asarray(gaps), int(np.ceil(count / len(gaps))))[:count]
    return sampler.sample(len(per), gaps=per)


def normalisation(sampler: WindowSampler, windows: int = 2048, eps_quat: float = 0.05, eps_pos: float = 2.0) -> tuple[Array, Array]:
    """Per-column mean and std (D,) of target canvases, floored so that nearly constant columns
    (the hierarchy root's rotation, for one) are not blown up."""
    b = sampler.sample(windows)
    x = b.target.reshape(-1, b.target.shape[-1]).astype(np.float64)
    mean, std = x.mean(0), x.std(0)
    q = 4 * sampler.layout.num_joints
    std[:q] = np.maximum(std[:q], eps_quat)
    std[q:] = np.maximum(std[q:], eps_pos)
    return mean.astype(np.float32), std.astype(np.float32)
