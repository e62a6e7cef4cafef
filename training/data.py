"""Training windows cut from the dataset cache, built by the service's window builder.

A window is ``context`` frames, a gap of n frames and ``context`` frames, canonicalised at the
last frame before the gap (:func:`cut_windows`). The sampler draws clips in proportion to the
number of windows they hold, so long takes are not under-sampled; with source weights, it first
draws a source with its given probability, then a clip of that source in proportion to its
windows. Each window carries its clip's ``present`` mask (which joints are real,
:mod:`motion.dataset`), so that the losses can skip the joints a rig mapping invented.
Augmentations (:mod:`training.augment`, each off by default) act on a window's raw frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from dmin.motion.canonical import apply
from dmin.motion.fast_image import canonical_rows
from dmin.motion.image import MASK_CHANNELS, Layout, add_keys, add_root_path, place
from dmin.motion.kinematics import fk
from dmin.training.augment import Mirror, span, speed_window

Array = np.ndarray


@dataclass
class Augment:
    """Training-time augmentation switches (all off by default).

    mirror: left/right mirroring of half the windows (joint pairs swapped);
    speed_min, speed_max: each window plays its clip at a speed drawn uniformly from this range
    (resampled with SLERP), 1.0-1.0 = off;
    yaw_deg: a heading jitter, uniform in +-yaw_deg, applied after canonicalisation. A yaw of
    the whole clip before it would change nothing: canonicalisation turns every window to
    face +X at its last context frame (tested), so the jitter is the one root rotation that
    the network can see; the service never sends such a window, so it is a regulariser only.
    """

    mirror: bool = False
    speed_min: float = 1.0
    speed_max: float = 1.0
    yaw_deg: float = 0.0

    @property
    def speed(self) -> bool:
        return self.speed_min != 1.0 or self.speed_max != 1.0


@dataclass
class Conditioning:
    """Random inner keys and root paths on training windows, so that one model serves plain
    transitions, transitions through keys and transitions along a path (:mod:`motion.image`'s
    mask columns 1 and 2).

    keys: probabilities of 0, 1, 2, 3 inner keys (ground-truth rows inside the gap, at random
    frames); root_path: the probability that a window's root position is given, for all its gap
    rows (half of those windows) or a random part of them. All zeros: plain windows only."""

    keys: tuple[float, ...] = (0.5, 0.25, 0.15, 0.1)
    root_path: float = 0.25

    @property
    def on(self) -> bool:
        return any(p > 0 for p in self.keys[1:]) or self.root_path > 0


def condition(rng: np.random.Generator, canvas: Array, target: Array, mask: Array, gap: tuple[int, int], layout: Layout, cond: Conditioning) -> None:
    """Give one window (canvas, target (T, D), mask (T, 3), gap (start, stop)) its random inner
    keys and root path, in place (see :class:`Conditioning`)."""
    s, e = gap
    n = e - s
    p = np.asarray(cond.keys, dtype=np.float64)
    k = min(int(rng.choice(len(p), p=p / p.sum())), n - 1)
    if k > 0:
        rows = s + np.sort(rng.choice(n, size=k, replace=False))
        add_keys(canvas, mask, rows, target[rows])
    if rng.random() < cond.root_path:
        free = np.flatnonzero(mask[s:e, 0] > 0.5) + s
        rows = free if rng.random() < 0.5 else free[rng.random(len(free)) < rng.uniform(0.2, 0.8)]
        c = 4 * layout.num_joints
        add_root_path(canvas, mask, rows, target[rows, c : c + 3], layout)


@dataclass
class Batch:
    """motion (B, T, D) canvas with the gap unknown, target (B, T, D) the ground truth canvas,
    mask (B, T, 3), ref_lpos (B, J, 3), gaps (B,) int, present (B, J) 1.0 for the joints the
    clip really has, cols (B, D) the same per image column (:func:`column_mask`)."""

    motion: Array
    target: Array
    mask: Array
    ref_lpos: Array
    gaps: Array
    present: Array
    cols: Array


def column_mask(present: Array, layout: Layout) -> Array:
    """Which image columns are real: present (..., J) -> (..., D) float32. A joint's four
    quaternion columns follow the joint; the root position is always real; a leg joint's
    position columns follow the leg joint (a clip without toes has no toe positions)."""
    p = np.asarray(present, dtype=np.float32)
    lead = p.shape[:-1]
    q = np.repeat(p, 4, axis=-1)
    root = np.ones((*lead, 3), dtype=np.float32)
    legs = np.repeat(p[..., layout.leg_joints], 3, axis=-1)
    return np.concatenate([q, root, legs], axis=-1)


def gap_lengths(rng: np.random.Generator, size: int, max_gap: int, short: int = 45, p_short: float = 0.8) -> Array:
    """Gap lengths for training: mostly 1..short (where the benchmark and most requests are),
    the rest up to max_gap so that one model covers every gap."""
    n_short = rng.integers(1, short + 1, size=size)
    n_long = rng.integers(short + 1, max_gap + 1, size=size)
    return np.where(rng.random(size) < p_short, n_short, n_long)


def cut_windows(
    lrot: Array, lpos: Array, gpos: Array, ns: Array, layout: Layout, yaws: Array | None = None
) -> tuple[Array, Array, Array, Array]:
    """A batch of windows at once: window i is frames [0, 2C + ns[i]) of row i.

    lrot (B, F, J, 4), lpos (B, F, J, 3), gpos (B, F, J, 3): local rotations, local and world
    positions, F >= 2C + max(ns) (frames past a window's end are ignored); ns (B,) the gaps;
    yaws (B,) radians (the heading jitter; default none) -> (motion canvases (B, T, D), target
    canvases (B, T, D), masks (B, T, 3), ref_lpos (B, J, 3)). Each canvas is the service's
    (:func:`dmin.motion.fast_image.canonical_rows`, equal to
    :func:`dmin.motion.image.make_window`); the target's gap rows are the real frames in that
    window's frame. The batch is canonicalised in one call: per window, the calls' overhead
    is most of the sampler's work.
    """
    c = layout.context
    ns = np.asarray(ns, dtype=np.int64)
    g = gpos[:, :, layout.image_joints].astype(np.float64)
    yaw = 0.0 if yaws is None else np.asarray(yaws, dtype=np.float64)
    img, xf = canonical_rows(lrot, g, layout, c - 1, gap=(c, c + ns), yaw=yaw)
    B = len(ns)
    canvas = np.empty((B, layout.canvas, img.shape[-1]), dtype=np.float32)
    mask = np.empty((B, layout.canvas, MASK_CHANNELS), dtype=np.float32)
    target = np.empty_like(canvas)
    for i, n in enumerate(ns):
        canvas[i], mask[i], (s, e) = place(img[i, :c], img[i, c + n : 2 * c + n], int(n), layout.canvas)
        target[i] = canvas[i]
        target[i, s:e] = img[i, c : c + n]
    ref_lpos = apply(lrot[:, c - 1 : c], lpos[:, c - 1 : c].astype(np.float64), xf)[1][:, 0]
    return canvas, target, mask, ref_lpos


def cut_window(
    lrot: Array, lpos: Array, gpos: Array, start: int, n: int, layout: Layout, yaw: float = 0.0
) -> tuple[Array, Array, Array, Array]:
    """One window, frames [start, start + 2C + n) of lrot (N, J, 4), lpos (N, J, 3), gpos
    (N, J, 3) -> (motion canvas (T, D), target canvas (T, D), mask (T, 3), ref_lpos (J, 3)):
    :func:`cut_windows` of one."""
    stop = start + 2 * layout.context + n
    out = cut_windows(lrot[None, start:stop], lpos[None, start:stop], gpos[None, start:stop], np.array([n]), layout, np.array([yaw]))
    return out[0][0], out[1][0], out[2][0], out[3][0]


class WindowSampler:
    """Random windows from a set of clips.

    lrot (N, J, 4), lpos (N, J, 3): all frames; starts, lengths (C,): the clips to draw from;
    present (C, J) bool: their real joints (default all); source (C,) int and source_weights
    (S,): the probability of drawing from each source (default: clips in proportion to their
    windows, whatever their source). World positions of all frames are computed once so that
    a window costs no FK (a speed-augmented window costs one).
    """

    def __init__(
        self,
        lrot: Array,
        lpos: Array,
        starts: Array,
        lengths: Array,
        layout: Layout,
        seed: int = 0,
        present: Array | None = None,
        source: Array | None = None,
        source_weights: Array | None = None,
        augment: Augment | None = None,
        conditioning: Conditioning | None = None,
    ) -> None:
        self.lrot, self.lpos = lrot, lpos
        self.conditioning = conditioning
        self.starts, self.lengths = np.asarray(starts), np.asarray(lengths)
        self.layout = layout
        self.rng = np.random.default_rng(seed)
        C, J = len(self.starts), layout.num_joints
        self.present = np.ones((C, J), dtype=bool) if present is None else np.asarray(present, dtype=bool).reshape(C, J)
        self.source = np.zeros(C, dtype=np.int64) if source is None else np.asarray(source, dtype=np.int64)
        self.source_weights = None if source_weights is None else np.asarray(source_weights, dtype=np.float64)
        self.augment = augment or Augment()
        self._cdfs: dict[int, tuple[Array, Array]] = {}
        self.gpos = np.empty(lpos.shape, dtype=np.float32)
        for a in range(0, len(lrot), 65536):
            self.gpos[a : a + 65536] = fk(lrot[a : a + 65536].astype(np.float64), lpos[a : a + 65536].astype(np.float64), layout.parents)[1]
        self.mirror: Mirror | None = None
        if self.augment.mirror:
            frames = np.concatenate([lrot[s : s + n] for s, n in zip(self.starts, self.lengths, strict=True)])
            sample = frames[:: max(1, len(frames) // 4096)]
            self.mirror = Mirror.fit(layout.names, layout.parents, np.asarray(layout.offsets), sample, layout.root)

    def _cdf(self, length: int) -> tuple[Array, Array]:
        """(room (C,): start frames of each clip for ``length`` frames, the cumulative
        probability (C,) of drawing each clip), memoised per length."""
        hit = self._cdfs.get(length)
        if hit is not None:
            return hit
        room = np.maximum(self.lengths - length + 1, 0)
        if room.sum() == 0:
            raise ValueError(f"no clip is long enough for {length} frames")
        if self.source_weights is None:
            p = room / room.sum()
        else:
            per = np.bincount(self.source, weights=room, minlength=len(self.source_weights))
            w = np.where(per > 0, self.source_weights, 0.0)
            if w.sum() <= 0:
                raise ValueError(f"no weighted source has a clip of {length} frames")
            p = room / np.maximum(per[self.source], 1.0) * (w / w.sum())[self.source]
            p = p / p.sum()
        # What Generator.choice(C, p=p) computes on every call; the draw below is its own.
        cdf = p.cumsum()
        cdf /= cdf[-1]
        self._cdfs[length] = (room, cdf)
        return room, cdf

    def _pick(self, length: int) -> tuple[int, int]:
        """(clip index, absolute start frame) of ``length`` frames of a random clip."""
        room, cdf = self._cdf(length)
        # The same draw as self.rng.choice(len(room), p=p), without re-checking p every time.
        i = int(cdf.searchsorted(self.rng.random(), side="right"))
        return i, int(self.starts[i] + self.rng.integers(0, room[i]))

    def draw(self, n: int) -> tuple[int, int]:
        """A clip start frame (absolute) for a window of gap n (no augmentation)."""
        need = 2 * self.layout.context + n
        try:
            return self._pick(need)[1], need
        except ValueError:
            raise ValueError(f"no clip is long enough for a gap of {n}") from None

    @property
    def max_gap(self) -> int:
        """The longest gap these clips can hold (the layout's maximum on real data)."""
        top = self.lengths.max()
        if self.augment.speed:
            # The fastest speed needs the most clip frames per window frame.
            top = int((top - 1) / max(self.augment.speed_max, 1.0)) + 1
        return int(min(self.layout.max_gap, top - 2 * self.layout.context))

    def frames(self, n: int) -> tuple[Array, Array, Array, int, Array]:
        """Raw frames of one (augmented) window of gap n: (lrot, lpos, gpos, start, present (J,)),
        the window being frames [start, start + 2C + n) of the arrays."""
        aug = self.augment
        need = 2 * self.layout.context + n
        speed = float(self.rng.uniform(aug.speed_min, aug.speed_max)) if aug.speed else 1.0
        if speed != 1.0 and span(need, speed) > self.lengths.max():
            speed = 1.0
        i, s = self._pick(span(need, speed) if speed != 1.0 else need)
        present = self.present[i]
        lrot, lpos, gpos, start = self.lrot, self.lpos, self.gpos, s
        if speed != 1.0:
            m = span(need, speed)
            lrot, lpos, gpos = speed_window(lrot[s : s + m], lpos[s : s + m], self.layout.parents, need, speed)
            start = 0
        if self.mirror is not None and self.rng.random() < 0.5:
            r, p, g = self.mirror.apply(lrot[start : start + need], lpos[start : start + need], gpos[start : start + need])
            assert g is not None
            lrot, lpos, gpos, start = r, p, g, 0
            present = present[self.mirror.swap]
        return lrot, lpos, gpos, start, present

    def windows(self, gaps: Array, chunk: int = 256) -> tuple[Array, Array, Array, Array, Array]:
        """Training windows of gaps (B,): (canvases (B, T, D), targets (B, T, D), masks
        (B, T, 3), ref_lpos (B, J, 3), present (B, J)). The random draws are made window by
        window (its frames, then its heading); the windows are then cut ``chunk`` at a time,
        which bounds the memory of the normalisation's thousands of windows."""
        gaps = np.asarray(gaps)
        parts = [self._cut(gaps[a : a + chunk]) for a in range(0, len(gaps), chunk)]
        if len(parts) == 1:
            return parts[0]
        canvas, target, mask, ref_lpos, present = (np.concatenate(x) for x in zip(*parts, strict=True))
        return canvas, target, mask, ref_lpos, present

    def _cut(self, gaps: Array) -> tuple[Array, Array, Array, Array, Array]:
        """:meth:`windows` of one chunk: the draws, then one :func:`cut_windows`."""
        aug, c = self.augment, self.layout.context
        B, J = len(gaps), self.layout.num_joints
        F = 2 * c + int(np.max(gaps))
        lrot = np.empty((B, F, J, 4), dtype=np.float64)
        lpos = np.empty((B, F, J, 3), dtype=np.float64)
        gpos = np.empty((B, F, J, 3), dtype=np.float64)
        present = np.empty((B, J), dtype=bool)
        yaws = np.zeros(B)
        for i, n in enumerate(gaps):
            r, p, g, start, present[i] = self.frames(int(n))
            need = 2 * c + int(n)
            for dst, src in ((lrot, r), (lpos, p), (gpos, g)):
                dst[i, :need] = src[start : start + need]
                dst[i, need:] = src[start + need - 1]  # past the window: ignored, kept finite
            if aug.yaw_deg > 0:
                yaws[i] = np.deg2rad(self.rng.uniform(-aug.yaw_deg, aug.yaw_deg))
        return (*cut_windows(lrot, lpos, gpos, np.asarray(gaps), self.layout, yaws), present)

    def window(self, n: int) -> tuple[Array, Array, Array, Array, Array]:
        """One training window of gap n: (canvas, target, mask, ref_lpos, present (J,))."""
        canvas, target, mask, ref_lpos, present = self.windows(np.array([n]))
        return canvas[0], target[0], mask[0], ref_lpos[0], present[0]

    def sample(self, batch: int, gaps: Array | None = None, plain: bool = False) -> Batch:
        """``batch`` windows (gaps drawn unless given), conditioned (:class:`Conditioning`)
        unless ``plain``."""
        if gaps is None:
            top = self.max_gap
            gaps = gap_lengths(self.rng, batch, top, short=min(45, top))
        motion, target, mask, ref, present = self.windows(np.asarray(gaps))
        cond = self.conditioning
        if cond is not None and cond.on and not plain:
            for i, n in enumerate(gaps):
                s = int(np.flatnonzero(mask[i, :, 0] > 0.5)[0])
                condition(self.rng, motion[i], target[i], mask[i], (s, s + int(n)), self.layout, cond)
        present = present.astype(np.float32)
        return Batch(motion, target, mask, ref, np.asarray(gaps), present, column_mask(present, self.layout))


def fixed_windows(sampler: WindowSampler, count: int, gaps: tuple[int, ...] = (5, 15, 30, 45)) -> Batch:
    """A deterministic validation set: ``count`` plain windows spread over ``gaps``."""
    per = np.repeat(np.asarray(gaps), int(np.ceil(count / len(gaps))))[:count]
    return sampler.sample(len(per), gaps=per, plain=True)


def normalisation(sampler: WindowSampler, windows: int = 2048, eps_quat: float = 0.05, eps_pos: float = 2.0) -> tuple[Array, Array]:
    """Per-column mean and std (D,) of target canvases over the windows whose clips have the
    column's joint, floored so that nearly constant columns (the hierarchy root's rotation,
    for one) are not blown up."""
    b = sampler.sample(windows)
    x = b.target.astype(np.float64)
    # Only the real joints' columns count: a rig mapping's stand-in joints (toes held at rest)
    # would shrink the std of those columns and blow up their normalised values.
    w = np.broadcast_to(b.cols[:, None, :], x.shape).reshape(-1, x.shape[-1]).astype(np.float64)
    x = x.reshape(-1, x.shape[-1])
    n = np.maximum(w.sum(0), 1.0)
    mean = (w * x).sum(0) / n
    std = np.sqrt((w * (x - mean) ** 2).sum(0) / n)
    q = 4 * sampler.layout.num_joints
    std[:q] = np.maximum(std[:q], eps_quat)
    std[q:] = np.maximum(std[q:], eps_pos)
    return mean.astype(np.float32), std.astype(np.float32)
