"""``dmin render clip.bvh -o preview.gif``: ground truth, Interp and DMIN side by side.

A gap is cut out of the clip (``--start``, ``--gap``), the service's pipeline fills it twice
(method "slerp", the Interp baseline, and method "dmin", the generator with IK unless
``--no-ik``), and the three versions of the window around it play as 3D skeletons in one GIF,
as in the paper's Figure 5. Context frames are grey; the transition frames are blue (ground
truth), green (Interp) and orange (DMIN), with the ground truth drawn faintly behind the two
methods so that their error shows. matplotlib (Agg) with its Pillow writer; imported lazily.
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from dmin.motion.image import CONTEXT
from dmin.motion.kinematics import ancestors

log = logging.getLogger(__name__)

Array = np.ndarray

COLORS = {"context": "#8a94a6", "truth": "#3b82f6", "interp": "#22a06b", "dmin": "#ff7a1a", "ghost": "#3b82f6"}
TITLES = {"truth": "Ground truth", "interp": "Interp (SLERP)", "dmin": "DMIN"}
SHOWN_CONTEXT = CONTEXT  # what the model sees


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("render", help="GIF of ground truth, Interp and DMIN for a gap cut out of a clip",
                       description="Cut GAP frames out of CLIP from START, fill them with the Interp baseline and with "
                                   "DMIN (the service's pipeline, offline), and write a GIF with the three side by side.")
    p.add_argument("clip", type=Path, help="BVH clip (the model's skeleton and frame rate)")
    p.add_argument("-o", "--out", type=Path, required=True, help="output GIF")
    p.add_argument("--start", type=int, default=None, help="first frame of the gap, 0-based (default: centred)")
    p.add_argument("--gap", type=int, default=30, help="frames cut out and generated (default 30)")
    p.add_argument("--model", type=Path, default=None,
                   help="generator ONNX (default: the service's, DMIN_GENERATOR_PATH or the bundled one); "
                        "the AIN is the dmin-ain.onnx beside it, else the service's")
    p.add_argument("--no-ik", dest="ik", action="store_false", help="DMIN without the CCD leg fix")
    p.add_argument("--context", type=int, default=SHOWN_CONTEXT, help=f"context frames shown on each side (default {SHOWN_CONTEXT})")
    p.add_argument("--fps", type=float, default=None, help="GIF frame rate (default: the clip's)")
    p.add_argument("--size", type=float, nargs=2, default=(9.0, 3.6), metavar=("W", "H"), help="inches at 100 dpi")
    p.set_defaults(func=_render_cmd)


@dataclass
class RenderData:
    """World positions (F, J, 3) of the shown window for each version, and where the gap is."""

    names: list[str]
    parents: Array
    positions: dict[str, Array]
    gap: tuple[int, int]  # [first, last) of the transition within the window
    first_frame: int  # the window's first frame in the clip
    frame_time: float
    ik_applied: bool


def _models(model: Path | None) -> tuple[Path, Path]:
    from dmin.service.settings import Settings

    s = Settings()
    if model is None:
        return s.generator_path, s.ain_path
    ain = model.with_name("dmin-ain.onnx")
    return model, ain if ain.is_file() else s.ain_path


def _transition(resp: object, m: object) -> tuple[Array, Array]:
    """The answer's transition as (n, J, 4) rotations and (n, J, 3) positions of clip ``m``."""
    tr = resp.transition  # type: ignore[attr-defined]
    lrot = np.asarray(tr.rotations, dtype=np.float64)
    lpos = np.repeat(np.asarray(m.offsets, dtype=np.float64)[None], len(lrot), axis=0)  # type: ignore[attr-defined]
    lpos[:, 0] = tr.root_positions
    for name, p in tr.joint_positions.items():
        lpos[:, m.names.index(name)] = p  # type: ignore[attr-defined]
    return lrot, lpos


def render_data(clip: Path, start: int | None, gap: int, model: Path | None = None, ik: bool = True,
                context: int = SHOWN_CONTEXT) -> RenderData:
    from dmin.motion.bvh import read_bvh
    from dmin.motion.clipjson import motion_to_clip
    from dmin.motion.kinematics import fk
    from dmin.service.clips import ClipLimits
    from dmin.service.engine import Engine
    from dmin.service.pipeline import Pipeline
    from dmin.service.schemas import InterpolateRequest

    m = read_bvh(clip)
    f = m.num_frames
    if gap < 1:
        raise ValueError("--gap must be at least 1")
    if start is None:
        start = max(1, (f - gap) // 2)
    if start < 1 or start + gap >= f:
        raise ValueError(f"a gap of {gap} from frame {start} leaves no frame before or after it in a clip of {f} frames")
    gen, ain = _models(model)
    with Engine(gen, ain) as engine:
        # each method as itself: the self-check would answer 'dmin' with the interpolation where it wins
        pipeline = Pipeline(engine, ClipLimits(max_frames=max(f, 2)), self_check=False)
        before, after = motion_to_clip(m.slice(0, start)), motion_to_clip(m.slice(start + gap, f))
        lo, hi = max(0, start - context), min(f, start + gap + context)
        truth = fk(m.lrot[lo:hi], m.lpos[lo:hi], m.parents)[1]
        positions = {"truth": truth}
        ik_applied = False
        for method in ("interp", "dmin"):
            req = InterpolateRequest(before=before, after=after, frames=gap, method="slerp" if method == "interp" else "dmin",
                                     ik=ik)
            resp = pipeline.interpolate(req)
            ik_applied |= bool(resp.ik_applied)
            lrot, lpos = _transition(resp, m)
            # The context frames are the clip's own; only the gap differs between the three.
            full_r = np.concatenate([m.lrot[lo:start], lrot, m.lrot[start + gap : hi]])
            full_p = np.concatenate([m.lpos[lo:start], lpos, m.lpos[start + gap : hi]])
            positions[method] = fk(full_r, full_p, m.parents)[1]
    return RenderData(list(m.names), np.asarray(m.parents), positions, (start - lo, start - lo + gap), lo,
                      m.frame_time, ik_applied)


def _body(parents: Array, positions: Array) -> tuple[list[tuple[int, int]], list[int]]:
    """Bones to draw, and the joints above the trajectory joint (Bandai's joint_Root at the
    origin) that are left out, with their link down to it."""
    moving = np.ptp(positions, axis=0).max(axis=-1) > 1e-6
    traj = int(np.flatnonzero(moving)[0]) if moving.any() else 0
    hidden = set(ancestors(parents, traj)[1:])
    bones = [(int(p), c) for c, p in enumerate(parents) if p >= 0 and c not in hidden and int(p) not in hidden]
    return bones, sorted(hidden)


def write_gif(data: RenderData, out: Path, fps: float | None = None, size: tuple[float, float] = (9.0, 3.6),
              title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    # BVH is Y up; matplotlib's 3D axes are Z up: (x, y, z) -> (x, -z, y) keeps the handedness.
    def axes_of(p: Array) -> Array:
        return np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)

    pos = {k: axes_of(v) for k, v in data.positions.items()}
    bones, _ = _body(data.parents, data.positions["truth"])
    idx = np.array(bones)
    allp = np.concatenate([p[:, idx.ravel()] for p in pos.values()]).reshape(-1, 3)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    height = float(hi[2] - lo[2])
    pad = 0.08 * height
    lo, hi = lo - pad, hi + pad
    lo[2] = min(lo[2], 0.0)
    span = hi - lo

    n = len(pos["truth"])
    g0, g1 = data.gap
    fig = plt.figure(figsize=size, dpi=100)
    fig.patch.set_facecolor("white")
    panels = []
    for k, key in enumerate(("truth", "interp", "dmin")):
        ax = fig.add_subplot(1, 3, k + 1, projection="3d", computed_zorder=False)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(tuple(span), zoom=1.3)
        ax.view_init(elev=12, azim=-60)
        ax.set_axis_off()
        label = TITLES[key] + (" + IK" if key == "dmin" and data.ik_applied else "")
        ax.set_title(label, fontsize=10, color=COLORS[key], pad=0)
        # The root's path on the ground, the transition part in the panel's colour.
        traj = pos[key][:, idx[0, 1]]
        ax.plot(traj[:, 0], traj[:, 1], np.full(n, lo[2]), color=COLORS["context"], lw=0.8, alpha=0.6)
        ax.plot(traj[g0:g1, 0], traj[g0:g1, 1], np.full(g1 - g0, lo[2]), color=COLORS[key], lw=1.2)
        first = np.stack([pos[key][0][idx[:, 0]], pos[key][0][idx[:, 1]]], axis=1)
        ghost = None
        if key != "truth":
            ghost = Line3DCollection(first, colors=COLORS["ghost"], linewidths=1.0, alpha=0.35)
            ax.add_collection3d(ghost, autolim=False)
        body = Line3DCollection(first, linewidths=2.2, capstyle="round")
        ax.add_collection3d(body, autolim=False)
        panels.append((key, body, ghost))
    caption = fig.text(0.5, 0.03, "", ha="center", fontsize=9, color="#444")
    if title:
        fig.text(0.5, 0.965, title, ha="center", fontsize=9, color="#222")
    fig.subplots_adjust(left=0, right=1, bottom=0.06, top=0.86, wspace=0)

    def draw(fr: int) -> list:
        inside = g0 <= fr < g1
        for key, body, ghost in panels:
            p = pos[key][fr]
            body.set_segments(np.stack([p[idx[:, 0]], p[idx[:, 1]]], axis=1))
            body.set_color(COLORS[key] if inside else COLORS["context"])
            if ghost is not None:
                t = pos["truth"][fr]
                ghost.set_segments(np.stack([t[idx[:, 0]], t[idx[:, 1]]], axis=1))
                ghost.set_visible(inside)
        where = f"transition {fr - g0 + 1}/{g1 - g0}" if inside else ("before" if fr < g0 else "after")
        caption.set_text(f"frame {data.first_frame + fr} \u00b7 {where}")
        return []

    fps = fps or 1.0 / data.frame_time
    anim = FuncAnimation(fig, draw, frames=n, interval=1000.0 / fps, blit=False)
    out.parent.mkdir(parents=True, exist_ok=True)
    anim.save(str(out), writer=PillowWriter(fps=fps))  # type: ignore[arg-type]  # stubs say int; a float works
    plt.close(fig)
    return out


def _render_cmd(args: argparse.Namespace) -> int:
    import sys

    from dmin.service.engine import ModelLoadError
    from dmin.service.errors import APIError

    try:
        import matplotlib  # noqa: F401 - only checking that it is there
    except ModuleNotFoundError:
        sys.stderr.write("dmin render: needs matplotlib (pip install matplotlib, or the dev extra)\n")
        return 2
    t0 = time.perf_counter()
    try:
        data = render_data(args.clip, args.start, args.gap, args.model, args.ik, args.context)
    except APIError as exc:  # the pipeline refused the clip (skeleton, frame rate, gap length)
        sys.stderr.write(f"dmin render: {exc.message}\n")
        return 2
    except (ValueError, OSError, ModelLoadError) as exc:
        sys.stderr.write(f"dmin render: {exc}\n")
        return 2
    start = data.first_frame + data.gap[0]
    title = f"{args.clip.name}: frames {start}\u2013{start + args.gap - 1} cut out and generated"
    write_gif(data, args.out, args.fps, tuple(args.size), title)
    log.info("%s: %d frames (gap %d at frame %d) in %.1f s", args.out, len(data.positions["truth"]), args.gap, start,
             time.perf_counter() - t0)
    return 0
