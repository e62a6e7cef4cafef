"""Transition quality on foreign rigs: ``dmin evaluate --rig DIR``.

Windows are cut out of the clips of a folder of BVH files (any humanoid rig, any frame rate),
and the service's own pipeline fills each gap, exactly as a client's request would be served:
the rig mapping, the resampling to the model's rate and back, the generator, the IK. The
metrics are measured on the client's skeleton at the clip's rate:

- L2P: per frame, the L2 norm over the mapped body joints of the world-position error, over the
  leg length; averaged over the gap's frames and the windows.
- foot skate: the horizontal speed of the foot joints while they are low, in model units per
  model frame (centimetres at 30 fps for the Bandai skeleton), so that it compares with the
  Bandai tables.

Gaps are given in seconds (0.5, 1, 1.5 by default): ``round(seconds * fps)`` frames of each clip.
"""

from __future__ import annotations

import argparse
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from dmin.motion import quat
from dmin.motion.bvh import read_bvh
from dmin.motion.clip import Motion
from dmin.motion.kinematics import fk
from tqdm import tqdm

log = logging.getLogger(__name__)

Array = np.ndarray

DEFAULT_GAPS = (0.5, 1.0, 1.5)
CONTEXT_SECONDS = 1.0  # of each clip on both sides of a gap
STRIDE_SECONDS = 2.0
CONTACT = 0.04  # a foot is low within this fraction of the leg length of its lowest point


@dataclass
class Window:
    clip: str
    before: Motion
    after: Motion
    truth: Motion  # the gap's frames


def windows(
    m: Motion, name: str, gap_s: float, stride_s: float = STRIDE_SECONDS, context_s: float = CONTEXT_SECONDS
) -> list[Window]:
    """Windows of one clip: ``context_s`` of context, the gap, ``context_s`` of context, every
    ``stride_s``."""
    c = int(round(context_s * m.fps))
    n = max(1, int(round(gap_s * m.fps)))
    stride = max(1, int(round(stride_s * m.fps)))
    out = []
    for s in range(c, m.num_frames - n - c + 1, stride):
        out.append(Window(name, m.slice(s - c, s), m.slice(s + n, s + n + c), m.slice(s, s + n)))
    return out


def _frames(resp: Any, m: Motion) -> tuple[Array, Array]:
    """A response's transition as lrot (n, J, 4), lpos (n, J, 3) on the clip's skeleton."""
    t = resp.transition
    lrot = np.asarray(t.rotations, dtype=np.float64)
    lpos = np.broadcast_to(m.offsets, (len(lrot), m.num_joints, 3)).copy()
    lpos[:, 0] = np.asarray(t.root_positions, dtype=np.float64)
    for name, p in t.joint_positions.items():
        lpos[:, m.names.index(name)] = np.asarray(p, dtype=np.float64)
    return lrot, lpos


def _scores(w: Window, lrot: Array, lpos: Array, body: list[int], feet: list[int], up: Array, scale: float, leg: float) -> tuple[float, float, float]:
    """(L2P, skate sum, skate count) of one window's transition."""
    _, g_pred = fk(lrot, lpos, w.truth.parents)
    _, g_true = fk(w.truth.lrot, w.truth.lpos, w.truth.parents)
    err = np.sqrt(((g_pred[:, body] - g_true[:, body]) ** 2).sum(axis=(-1, -2))) / leg
    # Foot skate in the model's units and rate: the clip's world turned Y-up and scaled.
    _, g_b = fk(w.before.lrot[-1:], w.before.lpos[-1:], w.truth.parents)
    _, g_a = fk(w.after.lrot[:1], w.after.lpos[:1], w.truth.parents)
    track = np.concatenate([g_b, g_pred, g_a])[:, feet]
    y = quat.mul_vec(up, track) * scale
    low = y[..., 1] < y[..., 1].min(axis=0) + CONTACT * leg * scale
    speed = np.linalg.norm(np.diff(y[..., [0, 2]], axis=0), axis=-1) * (w.truth.fps / 30.0)
    contact = low[1:] & low[:-1]
    return float(err.mean()), float((speed * contact).sum()), float(contact.sum())


def evaluate_folder(
    pipeline: Any,
    files: list[Path],
    gaps_s: tuple[float, ...] = DEFAULT_GAPS,
    ik: bool = True,
    batch: int = 16,
    context_s: float = CONTEXT_SECONDS,
) -> dict[str, dict[str, dict[str, float]]]:
    """{gap seconds: {method: {l2p, skate, windows, checked, slerp, base}}} over the clips of
    ``files``, for the service pipeline's 'dmin' (with IK as given) and 'slerp'; ``checked``,
    ``slerp`` and ``base``: how many of the windows the self-check ran on, and how many it
    answered with the interpolation and with the base (service.selfcheck: with contexts longer
    than the gap and two model contexts)."""
    from dmin.motion import rig
    from dmin.service import rigs
    from dmin.service.schemas import InterpolateRequest

    assert pipeline.engine is not None, "the evaluation needs a model"
    model = rigs.model_of(pipeline.engine.layout)
    clips = [(f.stem, read_bvh(f)) for f in files]
    # One rig per clip (its windows share it): the mapping once, the fit per window's key frame.
    maps = {name: rig.map_rig(m.names, m.parents, model) for name, m in clips}
    out: dict[str, dict[str, dict[str, float]]] = {}
    for gap in gaps_s:
        ws = [w for name, m in clips for w in windows(m, name, gap, context_s=context_s)]
        row: dict[str, dict[str, float]] = {}
        for method in ("dmin", "slerp"):
            l2p, skate, steps, checked, fell_back, based = [], 0.0, 0.0, 0, 0, 0
            for k in tqdm(range(0, len(ws), batch), desc=f"{gap:g} s {method}", leave=False):
                chunk = ws[k : k + batch]
                reqs = [
                    InterpolateRequest.model_construct(
                        before=w.before, after=w.after, frames=len(w.truth.lrot), method=method,
                        ik=ik, output="json", include_context=False, joint_map=None, up="auto",
                    )  # fmt: skip
                    for w in chunk
                ]
                for w, resp in zip(chunk, pipeline.interpolate_batch(reqs), strict=True):
                    if isinstance(resp, Exception):
                        raise resp
                    m = w.truth
                    rm = maps[w.clip]
                    pos_ok = m.position_mask()
                    key = w.before
                    rt = rig.Retarget.fit(rm, model, m.parents, key.lrot[-1], key.lpos[-1], m.end_sites, pos_ok)
                    body = [int(c) for c in rm.clip_of if c >= 0]
                    feet = [rm.roles[r] for r in ("foot_l", "foot_r", "toes_l", "toes_r") if r in rm.roles]
                    leg = model.leg_length / rt.scale
                    lrot, lpos = _frames(resp, m)
                    e, s, c = _scores(w, lrot, lpos, body, feet, rt.up, rt.scale, leg)
                    if resp.self_check is not None:
                        checked += 1
                        fell_back += resp.self_check.method == "slerp"
                        based += resp.self_check.method == "base"
                    l2p.append(e)
                    skate += s
                    steps += c
            row[method] = {
                "l2p": float(np.mean(l2p)) if l2p else float("nan"),
                "skate": skate / max(steps, 1.0),
                "windows": float(len(l2p)),
                "checked": float(checked),
                "slerp": float(fell_back),
                "base": float(based),
            }
        row["ratio"] = {k: row["dmin"][k] / max(row["slerp"][k], 1e-12) for k in ("l2p", "skate")}
        out[f"{gap:g}"] = row
        log.info("gap %.3g s: %s", gap, row)
    return out


def markdown(results: dict[str, dict[str, dict[str, float]]]) -> str:
    lines = ["| gap (s) | windows | checked (slerp, base) | L2P Interp | L2P DMIN+IK | ratio | skate Interp | skate DMIN+IK |",
             "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]  # fmt: skip
    for gap, row in results.items():
        d, s = row["dmin"], row["slerp"]
        lines.append(
            f"| {gap} | {int(d['windows'])} | {int(d.get('checked', 0))} ({int(d.get('slerp', 0))}, {int(d.get('base', 0))}) | {s['l2p']:.3f} | "
            f"{d['l2p']:.3f} | {row['ratio']['l2p']:.3f} | {s['skate']:.3f} | {d['skate']:.3f} |"
        )
    return "\n".join(lines)


def test_files(folder: Path, split: int) -> list[Path]:
    """The clips of ``folder`` in ``split`` (the data set's own split rule, motion.dataset)."""
    from dmin.motion import dataset

    files = sorted(folder.glob("*.bvh"))
    keep = []
    for f in files:
        key = dataset.clip_key(f.stem)
        if key is not None and key.split == split:
            keep.append(f)
    return keep


def run(args: argparse.Namespace) -> int:
    from dmin.motion import dataset
    from dmin.service.engine import Engine
    from dmin.service.pipeline import Pipeline
    from dmin.service.settings import Settings

    s = Settings()
    gen = Path(args.generator or s.generator_path)
    ain = Path(args.ain or s.ain_path)
    folder = Path(args.rig)
    splits = {"test": dataset.TEST, "validation": dataset.VALIDATION, "train": dataset.TRAIN}
    files = sorted(folder.glob("*.bvh")) if args.split == "all" else test_files(folder, splits[args.split])
    if args.max_clips:
        files = files[: args.max_clips]
    gaps = tuple(float(g) for g in args.gaps_seconds.split(","))
    with Engine(gen, ain) as engine:
        pipeline = Pipeline(engine, inplace=not getattr(args, "no_gate", False), self_check=not getattr(args, "no_self_check", False))
        results = evaluate_folder(pipeline, files, gaps, ik=not args.no_ik, context_s=getattr(args, "context_seconds", CONTEXT_SECONDS))
    text = markdown(results)
    log.info("%s (%d clips)\n%s", folder, len(files), text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"folder": folder.name, "clips": [f.stem for f in files], "results": results}, indent=1))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate-rig",
        help="transition quality on a folder of BVH clips of any rig and frame rate (DMIN+IK vs Interp)",
    )
    p.add_argument("--rig", required=True, help="folder of .bvh files (one data set: its own rig and rate)")
    p.add_argument("--split", default="test", choices=("test", "validation", "train", "all"),
                   help="which clips, by the data set's split rule (motion.dataset.clip_key)")  # fmt: skip
    p.add_argument("--gaps-seconds", default=",".join(f"{g:g}" for g in DEFAULT_GAPS))
    p.add_argument("--generator", default=None, help="generator ONNX (default: the service's)")
    p.add_argument("--ain", default=None, help="AIN ONNX (default: the service's)")
    p.add_argument("--no-ik", action="store_true")
    p.add_argument("--no-gate", action="store_true", help="without the still-pair blend (service.inplace)")
    p.add_argument("--no-self-check", action="store_true", help="without the self-check (service.selfcheck)")
    p.add_argument("--context-seconds", type=float, default=CONTEXT_SECONDS,
                   help="context of each window on both sides; the self-check runs where it holds two model contexts and the gap")  # fmt: skip
    p.add_argument("--max-clips", type=int, default=0)
    p.add_argument("--out", default=None, help="JSON file for the results")
    p.set_defaults(func=run)
