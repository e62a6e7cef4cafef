"""The quality benchmark: the LaFAN1 protocol (Harvey et al. 2020) on a dataset cache.

Protocol (see docs/benchmarks.md, "Quality benchmark"):

- windows of ``WINDOW`` = 65 frames every ``STRIDE`` = 40 frames from the clips of a split that
  are at least 65 frames long (start + 65 <= clip length);
- each window is canonicalised at its last frame before the gap (frame ``CONTEXT - 1``);
- for a gap of g frames the frames used are [0, 10 + g + 10): 10 context frames, the gap, 10
  context frames (the first of which is the target key);
- metrics on the g transition frames: L2Q, L2P (z-scored with training-split statistics),
  NPSS, foot skate and seam jump (:mod:`evaluation.metrics`).

A *method* is a function ``(lrot (B, F, J, 4), lpos (B, F, J, 3), gap: slice) -> (lrot (B, n, J,
4), lpos (B, n, J, 3))``; add one by putting it in the ``methods`` mapping given to
:func:`evaluate`.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, cast

import numpy as np
from dmin.evaluation import metrics
from dmin.motion import quat
from dmin.motion.canonical import canonicalize
from dmin.motion.image import CONTEXT
from dmin.motion.kinematics import fk
from tqdm import tqdm

Array = np.ndarray
Method = Callable[[Array, Array, slice], tuple[Array, Array]]

log = logging.getLogger(__name__)

WINDOW = 65
STRIDE = 40
GAPS = (5, 15, 30, 45)
TRAIN, VALIDATION, TEST, HELDOUT = 0, 1, 2, 3
GROUND_TRUTH = "ground truth"
METRICS = ("L2Q", "L2P", "NPSS", "foot_skate", "seam_jump", "key_jump")
GT_METRICS = ("foot_skate", "seam_jump", "key_jump")

# Joint-name candidates for the roles the benchmark needs (Bandai first, then common rigs).
_ROLE_NAMES: dict[str, tuple[str, ...]] = {
    "root": ("Hips", "hips", "Pelvis", "pelvis", "Hip"),
    "hip_l": ("UpperLeg_L", "LeftUpLeg", "LeftUpperLeg", "LeftHip"),
    "hip_r": ("UpperLeg_R", "RightUpLeg", "RightUpperLeg", "RightHip"),
    "foot_l": ("Foot_L", "LeftFoot", "LeftAnkle"),
    "toe_l": ("Toes_L", "LeftToeBase", "LeftToe"),
    "foot_r": ("Foot_R", "RightFoot", "RightAnkle"),
    "toe_r": ("Toes_R", "RightToeBase", "RightToe"),
    "arm": ("LowerArm_L", "LeftForeArm", "LeftLowerArm", "LeftElbow"),
}


class CacheLike(Protocol):
    """The fields of :class:`motion.dataset.Cache` the benchmark reads."""

    names: Any
    parents: Array
    lrot: Array
    lpos: Array
    clip_start: Array
    clip_len: Array
    split: Array


@dataclass(frozen=True)
class Roles:
    """Joint indices: root (trajectory joint), hips (left, right), feet (Foot_L, Toes_L, Foot_R,
    Toes_R), arm (the joint whose local rotation the Fig. 6 plot shows)."""

    root: int
    hips: tuple[int, int]
    feet: tuple[int, ...]
    arm: int


def find_roles(names: list[str] | Array) -> Roles:
    """Find the benchmark's joints by name; raises KeyError naming the missing role."""
    names = [str(n) for n in names]

    def pick(role: str) -> int:
        for cand in _ROLE_NAMES[role]:
            if cand in names:
                return names.index(cand)
        raise KeyError(f"no joint for role {role!r}; tried {', '.join(_ROLE_NAMES[role])}")

    return Roles(
        root=pick("root"),
        hips=(pick("hip_l"), pick("hip_r")),
        feet=(pick("foot_l"), pick("toe_l"), pick("foot_r"), pick("toe_r")),
        arm=pick("arm"),
    )


# --------------------------------------------------------------------------------------------
# Windows


@dataclass
class Windows:
    """Canonicalised windows: lrot (N, F, J, 4), lpos (N, F, J, 3) float64; clip (N,) the clip
    index in the cache, start (N,) the window's first frame in its clip."""

    lrot: Array
    lpos: Array
    clip: Array
    start: Array

    def __len__(self) -> int:
        return int(self.lrot.shape[0])

    def subset(self, idx: Array) -> Windows:
        return Windows(self.lrot[idx], self.lpos[idx], self.clip[idx], self.start[idx])


def window_starts(clip_len: int, length: int = WINDOW, stride: int = STRIDE) -> list[int]:
    """Start frames of the windows of one clip: 0, stride, ... while start + length <= clip_len.

    (LaFAN1's extractor uses a strict ``<``, which drops a clip of exactly ``length`` frames;
    the Bandai clips are short, so we keep it.)
    """
    return list(range(0, int(clip_len) - length + 1, stride)) if clip_len >= length else []


def window_index(
    clip_len: Array,
    split: Array,
    which: int,
    length: int = WINDOW,
    stride: int = STRIDE,
    select: Array | None = None,
) -> tuple[Array, Array]:
    """(clip (N,), start (N,)) of every window of the clips in split ``which`` (or, with
    ``select`` (C,) bool, of the selected clips whatever their split)."""
    clips, starts = [], []
    chosen = np.asarray(split) == which if select is None else np.asarray(select, dtype=bool)
    for c in np.flatnonzero(chosen):
        for s in window_starts(int(clip_len[c]), length, stride):
            clips.append(c)
            starts.append(s)
    return np.asarray(clips, dtype=np.int64), np.asarray(starts, dtype=np.int64)


def spread(n_total: int, n_max: int | None) -> Array:
    """Indices of at most n_max items evenly spread over n_total (all of them if n_max is None):
    a quick run then still samples every part of the split, not just its first clips."""
    if n_max is None or n_max >= n_total:
        return np.arange(n_total)
    return np.unique(np.linspace(0, n_total - 1, n_max).round().astype(np.int64))


def gather_windows(
    cache: CacheLike,
    clips: Array,
    starts: Array,
    length: int,
    roles: Roles,
    frame: int = CONTEXT - 1,
) -> Windows:
    """Cut windows of ``length`` frames out of the cache and canonicalise each at ``frame``."""
    idx = (np.asarray(cache.clip_start)[clips] + starts)[:, None] + np.arange(length)[None, :]
    lrot = np.asarray(cache.lrot)[idx].astype(np.float64)
    lpos = np.asarray(cache.lpos)[idx].astype(np.float64)
    parents = np.asarray(cache.parents)
    lrot, lpos, _ = canonicalize(lrot, lpos, parents, frame, roles.root, roles.hips)
    # Unrolled per window so that context and transition frames share a hemisphere.
    lrot = quat.unroll(lrot, axis=1)
    return Windows(lrot, lpos, np.asarray(clips), np.asarray(starts))


def extract_windows(
    cache: CacheLike,
    which: int,
    roles: Roles,
    length: int = WINDOW,
    stride: int = STRIDE,
    max_windows: int | None = None,
    select: Array | None = None,
) -> Windows:
    """All (or ``max_windows`` evenly spread) canonicalised windows of split ``which`` (or of
    the clips ``select`` (C,) bool picks)."""
    clips, starts = window_index(np.asarray(cache.clip_len), np.asarray(cache.split), which, length, stride, select)
    keep = spread(len(clips), max_windows)
    return gather_windows(cache, clips[keep], starts[keep], length, roles)


@dataclass
class Group:
    """A set of clips evaluated on its own: name, select (C,) bool, joints (the model joints
    that every clip of the group really has; the metrics use only those)."""

    name: str
    select: Array
    joints: list[int]


def eval_groups(cache: Any, which: int = TEST) -> tuple[Group, list[Group]]:
    """The main test set and the generalisation groups of a cache.

    Main: the clips of split ``which`` (TEST, or VALIDATION to choose a setting without looking
    at the test clips) of the cache's first source (all of them for a one-source cache). Groups:
    that split's clips of every other source (``test:NAME``, ``validation:NAME``), then every
    held-out group (``held-out:content:C``, ``held-out:source:S``)."""
    split = np.asarray(cache.split)
    C, J = len(split), len(cache.names)
    source = list(getattr(cache, "source", None) or ["default"] * C)
    heldout = list(getattr(cache, "heldout", None) or [""] * C)
    present = np.asarray(getattr(cache, "present", np.ones((C, J), dtype=bool)), dtype=bool).reshape(C, J)
    sources = list(dict.fromkeys(source))

    def group(name: str, sel: Array) -> Group:
        have = present[sel].all(axis=0) if sel.any() else np.ones(J, dtype=bool)
        return Group(name, sel, [int(j) for j in np.flatnonzero(have)])

    src = np.asarray(source, dtype=object)
    label = "validation" if which == VALIDATION else "test"
    main = group(label, (split == which) & (src == sources[0]))
    groups = [group(f"{label}:{s}", (split == which) & (src == s)) for s in sources[1:]]
    hel = np.asarray(heldout, dtype=object)
    for g in dict.fromkeys(h for h in heldout if h):
        groups.append(group(f"held-out:{g}", (split == HELDOUT) & (hel == g)))
    return main, groups


# --------------------------------------------------------------------------------------------
# Training statistics (L2P normalisation, contact heights)

# Contact heights are set from the data: each foot joint's ground level is the 5th percentile
# of its height over all training-window frames (feet are planted most of the time, so that
# percentile is the planted height, not a lifted one), and a joint is "in contact" within
# CONTACT_MARGIN cm above it. 2.5 cm is about the frame-to-frame height noise of a planted
# marker plus the heel/toe roll; the thresholds used are written to benchmark.json.
CONTACT_PERCENTILE = 5.0
CONTACT_MARGIN = 2.5


@dataclass
class TrainStats:
    """pos_mean, pos_std (J, 3): per (joint, xyz) statistics of global positions over all frames
    of the training split's canonicalised windows; contact (K,) contact heights (cm) of the
    ``roles.feet`` joints; n_windows the number of training windows used."""

    pos_mean: Array
    pos_std: Array
    contact: Array
    n_windows: int
    fingerprint: str = ""

    def save(self, path: str) -> None:
        np.savez(
            path,
            pos_mean=self.pos_mean,
            pos_std=self.pos_std,
            contact=self.contact,
            n_windows=self.n_windows,
            fingerprint=self.fingerprint,
        )

    @classmethod
    def load(cls, path: str) -> TrainStats:
        with np.load(path) as z:
            return cls(z["pos_mean"], z["pos_std"], z["contact"], int(z["n_windows"]), str(z["fingerprint"]))


def _batches(n: int, size: int) -> Iterator[slice]:
    for i in range(0, n, size):
        yield slice(i, min(i + size, n))


def compute_train_stats(
    cache: CacheLike, roles: Roles, batch_size: int = 512, progress: bool = True, fingerprint: str = ""
) -> TrainStats:
    """Statistics of the training split's windows (same extraction and canonicalisation as the
    test windows, all 65 frames of each window)."""
    clips, starts = window_index(np.asarray(cache.clip_len), np.asarray(cache.split), TRAIN)
    if len(clips) == 0:
        raise ValueError("the cache has no training windows")
    parents = np.asarray(cache.parents)
    s1 = s2 = None
    count = 0
    heights = []
    for sl in tqdm(list(_batches(len(clips), batch_size)), desc="train stats", disable=not progress):
        w = gather_windows(cache, clips[sl], starts[sl], WINDOW, roles)
        _, gpos = fk(w.lrot, w.lpos, parents)
        flat = gpos.reshape(-1, *gpos.shape[2:])
        s1 = flat.sum(0) if s1 is None else s1 + flat.sum(0)
        s2 = (flat**2).sum(0) if s2 is None else s2 + (flat**2).sum(0)
        count += len(flat)
        heights.append(flat[:, list(roles.feet), 1].astype(np.float32))
    mean = cast(np.ndarray, s1) / count  # set by the loop over the (non-empty) batches
    std = np.sqrt(np.maximum(cast(np.ndarray, s2) / count - mean**2, 0.0))
    h = np.concatenate(heights, axis=0)
    contact = np.percentile(h, CONTACT_PERCENTILE, axis=0) + CONTACT_MARGIN
    return TrainStats(mean, std, contact, len(clips), fingerprint)


def cache_fingerprint(path: str) -> str:
    """Identifies a cache file (path, size, mtime), so that cached statistics of another cache
    are never reused."""
    st = os.stat(path)
    return f"{os.path.realpath(path)}:{st.st_size}:{int(st.st_mtime)}"


def load_or_compute_stats(
    cache: CacheLike, roles: Roles, stats_path: str | None, fingerprint: str, progress: bool = True
) -> TrainStats:
    """Read statistics from ``stats_path`` if they were made from this cache, else compute them
    (and write them there when a path is given)."""
    if stats_path and os.path.exists(stats_path):
        st = TrainStats.load(stats_path)
        if st.fingerprint == fingerprint and st.pos_mean.shape[0] == len(cache.names):
            log.info("training statistics from %s (%d windows)", stats_path, st.n_windows)
            return st
        log.info("%s was made from another cache; recomputing", stats_path)
    st = compute_train_stats(cache, roles, progress=progress, fingerprint=fingerprint)
    if stats_path:
        os.makedirs(os.path.dirname(os.path.abspath(stats_path)), exist_ok=True)
        st.save(stats_path)
        log.info("training statistics written to %s", stats_path)
    return st


# --------------------------------------------------------------------------------------------
# Evaluation


def hide_gap(lrot: Array, lpos: Array, gap: slice) -> tuple[Array, Array]:
    """Copies with the gap frames overwritten by the last frame before it, so that a method
    cannot read the ground truth it is asked to reproduce (and ONNX models see finite values)."""
    lrot = lrot.copy()
    lpos = lpos.copy()
    lrot[:, gap] = lrot[:, gap.start - 1 : gap.start]
    lpos[:, gap] = lpos[:, gap.start - 1 : gap.start]
    return lrot, lpos


@dataclass
class _Acc:
    """Running sums of one (method, gap) cell."""

    sums: dict[str, float] = field(default_factory=dict)
    counts: dict[str, float] = field(default_factory=dict)
    per_window_l2q: list[Array] = field(default_factory=list)

    def add(self, name: str, value: float, count: float) -> None:
        self.sums[name] = self.sums.get(name, 0.0) + float(value)
        self.counts[name] = self.counts.get(name, 0.0) + float(count)

    def result(self) -> dict[str, float]:
        return {k: (self.sums[k] / self.counts[k] if self.counts[k] > 0 else float("nan")) for k in self.sums}


@dataclass
class GapResult:
    """Results of one gap length: metrics[method][metric] -> value; l2q[method] (N,) per-window
    L2Q (for picking example windows)."""

    gap: int
    n_windows: int
    metrics: dict[str, dict[str, float]]
    l2q: dict[str, Array]


def evaluate_gap(
    windows: Windows,
    gap: int,
    methods: Mapping[str, Method],
    parents: Array,
    roles: Roles,
    stats: TrainStats,
    batch_size: int = 256,
    progress: bool = True,
    joints: list[int] | None = None,
    given: Callable[[Array, Array, slice], object] | None = None,
) -> GapResult:
    """Score every method on one gap length over all windows; ``joints`` (default all): the
    joints the metrics look at (a group of clips without toes is not scored on the stand-in
    toes a rig mapping gave them). ``given`` (a conditioned protocol, :mod:`evaluation.keys`):
    a function of the ground-truth batch (lrot (B, F, J, 4), lpos (B, F, J, 3)) and the gap
    whose result every method then receives as a fourth argument (the inner keys, a root path);
    the gap frames a method sees stay hidden either way."""
    s, e = CONTEXT, CONTEXT + gap
    length = e + CONTEXT
    if windows.lrot.shape[1] < length:
        raise ValueError(f"windows of {windows.lrot.shape[1]} frames are too short for a gap of {gap}")
    gap_sl = slice(s, e)
    J = windows.lrot.shape[2]
    jl = list(range(J)) if joints is None else list(joints)
    keep = [k for k, f in enumerate(roles.feet) if f in jl]
    feet = [roles.feet[k] for k in keep]
    contact = np.asarray(stats.contact)[keep]
    mean, std = stats.pos_mean[jl], stats.pos_std[jl]
    accs: dict[str, _Acc] = {GROUND_TRUTH: _Acc(), **{m: _Acc() for m in methods}}
    for sl in tqdm(list(_batches(len(windows), batch_size)), desc=f"gap {gap}", disable=not progress):
        gt_r = windows.lrot[sl, :length]
        gt_p = windows.lpos[sl, :length]
        gt_grot, gt_gpos = fk(gt_r, gt_p, parents)
        b = len(gt_r)
        acc = accs[GROUND_TRUTH]
        if feet:
            sk, cnt = metrics.foot_skate(gt_gpos[:, s - 1 : e + 1], feet, contact)
            acc.add("foot_skate", sk.sum(), cnt.sum())
        acc.add("seam_jump", metrics.seam_jump(gt_gpos[:, :, jl], s, e).sum(), b)
        in_r, in_p = hide_gap(gt_r, gt_p, gap_sl)
        extra = () if given is None else (given(gt_r, gt_p, gap_sl),)
        # Inner keys (a conditioned protocol) have a seam of their own: key_jump.
        key_frames = np.asarray(getattr(extra[0], "frames", [])) if extra else np.zeros(0)
        if len(key_frames):
            acc.add("key_jump", metrics.key_jump(gt_gpos[:, :, jl], key_frames).sum(), b)
        for name, method in methods.items():
            fill_r, fill_p = method(in_r, in_p, gap_sl, *extra)
            if fill_r.shape != (b, gap, *gt_r.shape[2:]) or fill_p.shape != (b, gap, *gt_p.shape[2:]):
                raise ValueError(
                    f"method {name!r} returned {fill_r.shape}, {fill_p.shape} for a gap of {gap}"
                )
            pr_r = np.concatenate([gt_r[:, :s], fill_r, gt_r[:, e:]], axis=1)
            pr_p = np.concatenate([gt_p[:, :s], fill_p, gt_p[:, e:]], axis=1)
            pr_grot, pr_gpos = fk(pr_r, pr_p, parents)
            # Sign handling on whole windows: the shared contexts anchor both tracks.
            q_pr, q_gt = metrics.prepare_quats(pr_grot[:, :, jl], gt_grot[:, :, jl])
            q_pr, q_gt = q_pr[:, gap_sl], q_gt[:, gap_sl]
            acc = accs[name]
            w_l2q = metrics.l2q(q_pr, q_gt)
            acc.per_window_l2q.append(w_l2q)
            acc.add("L2Q", w_l2q.sum(), b)
            acc.add(
                "L2P",
                metrics.l2p(pr_gpos[:, gap_sl][:, :, jl], gt_gpos[:, gap_sl][:, :, jl], mean, std).sum(),
                b,
            )
            emd, wt = metrics.npss_terms(q_gt.reshape(b, gap, -1), q_pr.reshape(b, gap, -1))
            acc.add("NPSS", np.sum(emd * wt), np.sum(wt))
            if feet:
                sk, cnt = metrics.foot_skate(pr_gpos[:, s - 1 : e + 1], feet, contact)
                acc.add("foot_skate", sk.sum(), cnt.sum())
            acc.add("seam_jump", metrics.seam_jump(pr_gpos[:, :, jl], s, e).sum(), b)
            if len(key_frames):
                acc.add("key_jump", metrics.key_jump(pr_gpos[:, :, jl], key_frames).sum(), b)
    return GapResult(
        gap=gap,
        n_windows=len(windows),
        metrics={k: a.result() for k, a in accs.items()},
        l2q={k: np.concatenate(a.per_window_l2q) for k, a in accs.items() if a.per_window_l2q},
    )


def evaluate(
    windows: Windows,
    gaps: list[int] | tuple[int, ...],
    methods: Mapping[str, Callable[..., tuple[Array, Array]]],
    parents: Array,
    roles: Roles,
    stats: TrainStats,
    batch_size: int = 256,
    progress: bool = True,
    joints: list[int] | None = None,
    given: Callable[[Array, Array, slice], object] | None = None,
) -> dict[int, GapResult]:
    """:func:`evaluate_gap` for every gap length."""
    return {
        g: evaluate_gap(windows, g, methods, parents, roles, stats, batch_size, progress, joints, given) for g in gaps
    }


# --------------------------------------------------------------------------------------------
# Reporting

_METRIC_TITLES = {
    "L2Q": "L2Q (global quaternions)",
    "L2P": "L2P (global positions, z-scored)",
    "NPSS": "NPSS (global quaternions)",
    "foot_skate": "Foot skate (cm/frame, contact frames of Foot/Toes)",
    "seam_jump": "Seam jump (cm/frame^2, mean of both seams)",
    "key_jump": "Jump at the inner key (cm/frame^2)",
}


def results_table(
    results: Mapping[int, GapResult], methods: list[str]
) -> dict[str, dict[str, dict[str, float]]]:
    """results -> {method: {str(gap): {metric: value}}} (the JSON form)."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for m in [GROUND_TRUTH, *methods]:
        out[m] = {str(g): dict(r.metrics[m]) for g, r in results.items()}
    return out


def markdown(table: Mapping[str, Mapping[str, Mapping[str, float]]], gaps: list[int]) -> str:
    """One Markdown table per metric: rows are methods, columns gap lengths."""
    lines: list[str] = []
    for metric in METRICS:
        if not any(metric in cell for by_gap in table.values() for cell in by_gap.values()):
            continue  # a metric of another protocol (key_jump without inner keys)
        lines.append(f"**{_METRIC_TITLES[metric]}**")
        lines.append("")
        lines.append("| method | " + " | ".join(f"gap {g}" for g in gaps) + " |")
        lines.append("| --- |" + " ---: |" * len(gaps))
        for method, by_gap in table.items():
            if method == GROUND_TRUTH and metric not in GT_METRICS:
                continue
            cells = []
            for g in gaps:
                v = by_gap.get(str(g), {}).get(metric)
                cells.append(
                    "-" if v is None or not np.isfinite(v) else f"{v:.4f}" if metric != "NPSS" else f"{v:.5f}"
                )
            lines.append(f"| {method} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


RATIO_METRICS = ("L2Q", "L2P", "NPSS", "foot_skate")


def ratio_table(
    table: Mapping[str, Mapping[str, Mapping[str, float]]], method: str, base: str = "Interp"
) -> dict[str, dict[str, float]]:
    """{metric: {str(gap): method / base}} for the metrics of :data:`RATIO_METRICS`: below 1
    where ``method`` beats ``base`` (the "never worse than SLERP" target is <= 1 everywhere)."""
    out: dict[str, dict[str, float]] = {}
    for metric in RATIO_METRICS:
        row = {}
        for g, cell in table.get(method, {}).items():
            a, b = cell.get(metric), table.get(base, {}).get(g, {}).get(metric)
            row[g] = float(a / b) if a is not None and b and np.isfinite(a) and np.isfinite(b) else float("nan")
        out[metric] = row
    return out


def ratio_markdown(ratios: Mapping[str, Mapping[str, float]], gaps: list[int], method: str, base: str = "Interp") -> str:
    """The ratio table, one row per metric; a ratio above 1 (worse than ``base``) is bold."""
    lines = [f"**{method} / {base}** (below 1: better than {base})", ""]
    lines.append("| metric | " + " | ".join(f"gap {g}" for g in gaps) + " |")
    lines.append("| --- |" + " ---: |" * len(gaps))
    for metric, row in ratios.items():
        cells = []
        for g in gaps:
            v = row.get(str(g), float("nan"))
            cells.append("-" if not np.isfinite(v) else f"**{v:.3f}**" if v > 1.0 else f"{v:.3f}")
        lines.append(f"| {metric} | " + " | ".join(cells) + " |")
    lines.append("")
    return "\n".join(lines)
