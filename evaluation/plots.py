"""Benchmark figures (matplotlib, imported inside each function with the Agg backend):

- ``metrics.png``: each metric against gap length, one line per method;
- ``rotation_curves.png``: the (w, x, y, z) curves of one arm joint's local rotation over a
  transition for ground truth and the methods (the paper's Fig. 6);
- ``poses.png``: side-view stick figures of a transition, one strip per method (Fig. 5).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np
from dmin.evaluation.benchmark import CONTEXT, GROUND_TRUTH, GT_METRICS, METRICS, Roles
from dmin.motion.kinematics import fk

Array = np.ndarray


def _plt():  # matplotlib's pyplot module
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_metrics(table: Mapping[str, Mapping[str, Mapping[str, float]]], gaps: list[int], path: str) -> str:
    """table {method: {str(gap): {metric: value}}} -> a figure with one panel per metric."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(METRICS), figsize=(4 * len(METRICS), 3.5))
    # One colour per method across all panels (ground truth is missing from some panels, so the
    # default colour cycle would shift).
    colors = {m: ("k" if m == GROUND_TRUTH else f"C{i}") for i, m in enumerate(table)}
    for ax, metric in zip(axes, METRICS, strict=True):
        for method, by_gap in table.items():
            if method == GROUND_TRUTH and metric not in GT_METRICS:
                continue
            ys = [by_gap.get(str(g), {}).get(metric, np.nan) for g in gaps]
            ax.plot(
                gaps,
                ys,
                marker="o",
                label=method,
                color=colors[method],
                linestyle="--" if method == GROUND_TRUTH else "-",
            )
        ax.set_title(metric)
        ax.set_xlabel("gap (frames)")
        ax.set_xticks(gaps)
        ax.grid(alpha=0.3)
    return _save(plt, fig, axes, path)


def plot_rotation_curves(
    frames: Mapping[str, Array], joint: int, joint_name: str, gap: int, path: str
) -> str:
    """frames {method: lrot (F, J, 4)} of one window (ground truth first) -> the local rotation
    components of ``joint`` over the window, gap frames shaded."""
    plt = _plt()
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.5), sharex=True)
    s, e = CONTEXT, CONTEXT + gap
    for k, comp in enumerate("wxyz"):
        ax = axes[k]
        ax.axvspan(s - 0.5, e - 0.5, color="0.9")
        for method, lrot in frames.items():
            ax.plot(
                np.arange(len(lrot)),
                lrot[:, joint, k],
                label=method,
                linewidth=2 if method == GROUND_TRUTH else 1.2,
                color="k" if method == GROUND_TRUTH else None,
            )
        ax.set_title(f"{joint_name} local {comp}")
        ax.set_xlabel("frame")
        ax.grid(alpha=0.3)
    return _save(plt, fig, axes, path)


def _save(plt: Any, fig: Any, axes: Any, path: str) -> str:
    """A legend on the first panel, then the figure written to ``path`` and closed."""
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _subtree(parents: Array, root: int) -> list[int]:
    """``root`` and its descendants (parents precede children)."""
    keep = {root}
    for j, p in enumerate(parents):
        if p in keep:
            keep.add(j)
    return sorted(keep)


def plot_pose_strip(
    frames: Mapping[str, tuple[Array, Array]],
    parents: Array,
    gap: int,
    path: str,
    root: int = 0,
    every: int = 3,
) -> str:
    """frames {method: (lrot (F, J, 4), lpos (F, J, 3))} of one canonical window -> one row of
    side-view stick figures per method (x forward, y up), every ``every``-th frame, context poses
    dark and generated poses red, each pose shifted right by its frame index so that the strip
    reads in time even when the character stands still. Only the ``root`` joint's subtree is drawn
    (a static hierarchy root such as Bandai's joint_Root would add a bone to the floor)."""
    plt = _plt()
    rows = len(frames)
    fig, axes = plt.subplots(rows, 1, figsize=(16, 2.6 * rows), squeeze=False)
    s, e = CONTEXT, CONTEXT + gap
    drawn = set(_subtree(parents, root))
    for ax, (method, (lrot, lpos)) in zip(axes[:, 0], frames.items(), strict=True):
        _, g = fk(lrot, lpos, parents)
        shift = 0.0
        picks = sorted(set(range(0, len(g), every)) | {s - 1, e})
        span = 35.0  # cm between poses: about a body depth, so that side views do not overlap much
        for t in picks:
            gen = s <= t < e
            color = "tab:red" if gen and method != GROUND_TRUTH else "0.15"
            x = g[t, :, 0] - g[t, root, 0] + shift
            for j, p in enumerate(parents):
                if p >= 0 and p in drawn and j in drawn:
                    ax.plot([x[p], x[j]], [g[t, p, 1], g[t, j, 1]], color=color, linewidth=1.2)
            shift += span
        ax.set_aspect("equal")
        ax.set_title(
            f"{method} (gap {gap}; red: generated frames)"
            if method != GROUND_TRUTH
            else f"{method} (gap {gap})"
        )
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def example_window(l2q_by_method: Mapping[str, Array], method: str = "Interp") -> int:
    """The window to draw: the one where ``method`` is at its 90th-percentile L2Q, a clear but
    not pathological transition."""
    v = np.asarray(l2q_by_method[method])
    order = np.argsort(v)
    return int(order[int(0.9 * (len(v) - 1))])


def write_plots(
    out_dir: str,
    table: Mapping[str, Mapping[str, Mapping[str, float]]],
    gaps: list[int],
    examples: Mapping[str, tuple[Array, Array]],
    parents: Array,
    roles: Roles,
    joint_names: list[str],
    example_gap: int,
) -> list[str]:
    """All three figures into ``out_dir``; examples {method: (lrot, lpos)} of one window of
    10 + example_gap + 10 frames, ground truth first."""
    os.makedirs(out_dir, exist_ok=True)
    paths = [plot_metrics(table, gaps, os.path.join(out_dir, "metrics.png"))]
    if examples:
        paths.append(
            plot_rotation_curves(
                # DMIN+IK only changes the legs: its arm curve would hide DMIN's.
                {m: r for m, (r, _) in examples.items() if m != "DMIN+IK"},
                roles.arm,
                joint_names[roles.arm],
                example_gap,
                os.path.join(out_dir, "rotation_curves.png"),
            )
        )
        paths.append(
            plot_pose_strip(
                examples, parents, example_gap, os.path.join(out_dir, "poses.png"), root=roles.root
            )
        )
    return paths
