"""The keys-and-path protocol (issue 15): in-betweening with an inner key or a given root path.

Windows and metrics are the quality benchmark's (:mod:`evaluation.benchmark`: 65-frame test
windows every 40 frames, canonicalised at the last frame before the gap, L2Q, L2P, NPSS, foot
skate and seam jump on the transition frames), at gaps of :data:`KEY_GAPS` frames, under two
conditions, each taken from the ground truth:

- ``key``: one inner key, the ground-truth pose at the middle frame of the gap
  (:func:`key_frame`);
- ``path``: the ground-truth world position of the root joint at every gap frame.

Methods (:data:`KeyMethod`) take what is given as a fourth argument, a :class:`Given`; the gap
frames they see are hidden as in the plain benchmark. Baselines: plain Interp (which ignores
what is given), Interp through the keys (piecewise SLERP/LERP, :func:`interp_through_keys`)
and Interp along the path (:func:`interp_along_path`). DMIN and DMIN+IK
(:func:`make_dmin_methods`) put the keys and the path into the generator's canvas
(``motion.image.add_keys`` / ``add_root_path``), so they need a generator with a 3-channel mask;
for an older model they are reported as not applicable (:func:`not_applicable`).

Every method answers under the same hard conditions: it passes exactly through the key, and its
root lies on the given path, as the service's answer does (keys pinned, path followed at full
weight). How far the network's own root is from the path before that is reported apart
(``path_error_cm``).

Bars (:data:`BARS`): with the key, L2P of DMIN+IK <= 0.6 x Interp through the keys; with the
path, L2P <= 0.5 x Interp along the path and foot skate <= 1.3 x the ground truth's.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from dmin.evaluation import benchmark as bm
from dmin.evaluation.baselines import interp
from dmin.motion import quat
from dmin.motion.kinematics import fk

Array = np.ndarray
KeyMethod = Callable[[Array, Array, slice, "Given"], tuple[Array, Array]]

log = logging.getLogger(__name__)

KEY_GAPS = (30, 45)
CONDITIONS = ("key", "path")
_TITLES = {
    "key": "Inner key at the middle of the gap (ground-truth pose)",
    "path": "Root path given (ground-truth root position at every gap frame)",
}
INTERP_KEYS = "Interp (keys)"
INTERP_PATH = "Interp (path)"


@dataclass(frozen=True)
class Bar:
    """``method``'s ``metric`` must be at most ``limit`` x ``base``'s under ``condition``."""

    condition: str
    metric: str
    base: str
    limit: float


BARS = (
    Bar("key", "L2P", INTERP_KEYS, 0.6),
    Bar("path", "L2P", INTERP_PATH, 0.5),
    Bar("path", "foot_skate", bm.GROUND_TRUTH, 1.3),
)


def key_frame(gap: int, start: int = bm.CONTEXT) -> int:
    """The window frame of the inner key of a gap of ``gap`` frames starting at ``start``: the
    middle transition frame, 1-based frame (gap + 1) // 2 of the transition (an even gap has
    one frame more after the key than before it)."""
    return start + (gap - 1) // 2


@dataclass(frozen=True)
class Given:
    """What a conditioned method is told besides the contexts, for a batch of B windows.

    frames (K,) window frames of the inner keys (inside the gap, sorted; K may be 0); lrot
    (B, K, J, 4), lpos (B, K, J, 3) their poses; path (B, n, 3) or None: the world position of
    joint ``joint`` at every one of the n gap frames, in the windows' frame; parents (J,) the
    skeleton (to place that joint).
    """

    frames: Array
    lrot: Array
    lpos: Array
    path: Array | None
    joint: int
    parents: Array


def joint_world(lrot: Array, lpos: Array, parents: Array, joint: int) -> Array:
    """World position (..., F, 3) of one joint: lrot (..., F, J, 4), lpos (..., F, J, 3)."""
    _, gpos = fk(lrot, lpos, parents)
    return gpos[..., joint, :]


def given_for(condition: str, parents: Array, joint: int) -> Callable[[Array, Array, slice], Given]:
    """The :class:`Given` of a condition as a function of the ground-truth batch (lrot
    (B, F, J, 4), lpos (B, F, J, 3)) and the gap: the hook of ``benchmark.evaluate_gap``."""
    if condition not in CONDITIONS:
        raise ValueError(f"unknown condition {condition!r}; one of {', '.join(CONDITIONS)}")
    parents = np.asarray(parents)

    def given(lrot: Array, lpos: Array, gap: slice) -> Given:
        b, j = lrot.shape[0], lrot.shape[2]
        if condition == "key":
            k = np.array([key_frame(gap.stop - gap.start, gap.start)])
            return Given(k, lrot[:, k].copy(), lpos[:, k].copy(), None, joint, parents)
        path = joint_world(lrot[:, gap], lpos[:, gap], parents, joint)
        none = np.zeros(0, dtype=np.int64)
        return Given(none, np.zeros((b, 0, j, 4)), np.zeros((b, 0, j, 3)), path, joint, parents)

    return given


def on_path(lrot: Array, lpos: Array, parents: Array, joint: int, path: Array) -> Array:
    """Local positions lpos (..., n, J, 3) with ``joint``'s world position moved onto ``path``
    (..., n, 3), through that joint's own local position (its ancestors stay as they are).
    lrot (..., n, J, 4)."""
    out = np.array(lpos, dtype=np.float64, copy=True)
    par = int(parents[joint])
    if par < 0:
        out[..., joint, :] = path
        return out
    grot, gpos = fk(lrot, lpos, parents)
    out[..., joint, :] = quat.inv_mul_vec(grot[..., par, :], path - gpos[..., par, :])
    return out


def pin_keys(lrot: Array, lpos: Array, gap: slice, given: Given) -> None:
    """Set the gap frames lrot (B, n, J, 4), lpos (B, n, J, 3) at the key frames exactly to the
    keys, in place (each key's quaternions in the hemisphere of the frame they replace)."""
    if len(given.frames) == 0:
        return
    k = np.asarray(given.frames) - gap.start
    lrot[:, k] = quat.align(given.lrot, lrot[:, k])
    lpos[:, k] = given.lpos


# --------------------------------------------------------------------------------------------
# Baselines


def plain(method: bm.Method) -> KeyMethod:
    """A benchmark method that ignores what is given (plain Interp, for reference)."""

    def run(lrot: Array, lpos: Array, gap: slice, given: Given) -> tuple[Array, Array]:
        return method(lrot, lpos, gap)

    return run


def interp_through_keys(lrot: Array, lpos: Array, gap: slice, given: Given) -> tuple[Array, Array]:
    """Piecewise Interp: :func:`evaluation.baselines.interp` over each run of gap frames between
    the last context frame, the inner keys and the first frame after the gap; the key frames are
    the keys. lrot (B, F, J, 4), lpos (B, F, J, 3) -> (B, n, J, 4), (B, n, J, 3)."""
    s, e = gap.start, gap.stop
    frames = [int(f) for f in given.frames]
    if any(not s <= f < e for f in frames) or frames != sorted(set(frames)):
        raise ValueError(f"keys at frames {frames} must be distinct, sorted and inside the gap {s}..{e - 1}")
    lrot = np.array(lrot, dtype=np.float64, copy=True)
    lpos = np.array(lpos, dtype=np.float64, copy=True)
    lrot[:, frames] = given.lrot
    lpos[:, frames] = given.lpos
    out_r = lrot[:, s:e].copy()
    out_p = lpos[:, s:e].copy()
    bounds = [s - 1, *frames, e]
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        if b - a > 1:  # two adjacent keys leave no frame between them
            r, p = interp(lrot, lpos, slice(a + 1, b))
            out_r[:, a + 1 - s : b - s] = r
            out_p[:, a + 1 - s : b - s] = p
    return out_r, out_p


def interp_along_path(lrot: Array, lpos: Array, gap: slice, given: Given) -> tuple[Array, Array]:
    """Interp through the keys (plain Interp without keys) with the root joint then put on the
    given path. lrot (B, F, J, 4), lpos (B, F, J, 3) -> (B, n, J, 4), (B, n, J, 3)."""
    r, p = interp_through_keys(lrot, lpos, gap, given)
    if given.path is not None:
        p = on_path(r, p, given.parents, given.joint, given.path)
    return r, p


# --------------------------------------------------------------------------------------------
# DMIN with keys and a path


def mask_channels(session: Any) -> int:
    """The generator's mask channels (its ``mask`` input's last axis); a symbolic size counts as
    2, as the service's engine reads it."""
    width = session.get_inputs()[1].shape[-1]
    return int(width) if isinstance(width, int) else 2


def not_applicable(session: Any) -> str | None:
    """Why DMIN cannot run this protocol with this model (None: it can)."""
    m = mask_channels(session)
    if m < 3:
        return (
            f"the generator's mask has {m} channels: it was exported before inner keys and root "
            "paths (motion.image: 3 channels) and cannot take them"
        )
    return None


def key_images(
    window: Any, last_lrot: Array, last_lpos: Array, key_lrot: Array, key_lpos: Array, layout: Any
) -> Array:
    """Image rows (K, D) of keys key_lrot (K, J, 4), key_lpos (K, J, 3) given in the clip's
    frame, in ``window``'s canonical frame, encoded after the last context frame last_lrot
    (J, 4), last_lpos (J, 3) so that each key's quaternions continue that row's hemisphere."""
    from dmin.motion.canonical import apply
    from dmin.motion.image import encode

    r = np.concatenate([last_lrot[None], key_lrot], axis=0)
    p = np.concatenate([last_lpos[None], key_lpos], axis=0)
    r, p = apply(r, p, window.xf)
    return encode(r, p, layout, ref=0)[1:]


def make_dmin_methods(
    session: Any, layout: Any, ik: bool = False, batch_size: int = 64, before_frames: int = 2,
    prediction_weight: float | None = None,
) -> dict[str, KeyMethod]:
    """{"DMIN": ..., "DMIN+IK": ... (with ``ik``)}: the generator with the keys and the path in
    its canvas, in one forward pass per window as a service request would run it.

    Each window goes through ``motion.image.make_window``, ``add_root_path``, ``add_keys`` and
    ``read_transition``; then the root is put on the path (the network's own distance to it is
    kept in ``method.path_errors``); DMIN+IK re-solves the legs with ``ik.fix.fix_legs`` toward
    the generated foot and toe positions as ``evaluation.models.make_ik_method`` does; last, the
    key frames are set to the keys. Raises ValueError for a model without the 3-channel mask.
    """
    from dmin.evaluation.models import run_windows
    from dmin.motion.image import add_keys, add_root_path, make_window

    why = not_applicable(session)
    if why:
        raise ValueError(why)
    parents = np.asarray(layout.parents)

    def generate(
        lrot: Array, lpos: Array, gap: slice, given: Given, path_errors: dict[int, list[tuple[float, int]]]
    ) -> tuple[Array, Array, Array]:
        c = layout.context
        s, e = gap.start, gap.stop
        n = e - s
        if s < c or lrot.shape[1] - e < c:
            raise ValueError(f"the generator needs {c} context frames on each side of the gap")
        if given.path is not None and given.joint != layout.root:
            raise ValueError(f"the path is of joint {given.joint}; the model's root joint is {layout.root}")
        offsets = np.asarray(given.frames, dtype=np.int64) - s
        wins = []
        for b in range(len(lrot)):
            w = make_window(
                lrot[b, s - c : s], lpos[b, s - c : s], lrot[b, e : e + c], lpos[b, e : e + c], n, layout
            )
            if given.path is not None:
                root = quat.mul_vec(w.xf.rot, given.path[b]) + w.xf.pos
                add_root_path(w.canvas, w.mask, w.gap[0] + np.arange(n), root, layout)
            if len(offsets):
                imgs = key_images(w, lrot[b, s - 1], lpos[b, s - 1], given.lrot[b], given.lpos[b], layout)
                add_keys(w.canvas, w.mask, w.gap[0] + offsets, imgs)
            wins.append(w)
        r, p, legs = run_windows(session, wins, layout, lrot[:, s - 1], batch_size)
        if given.path is not None:
            d = np.linalg.norm(joint_world(r, p, parents, given.joint) - given.path, axis=-1)
            path_errors.setdefault(n, []).append((float(d.sum()), int(d.size)))
            p = on_path(r, p, parents, given.joint, given.path)
        return r, p, legs

    def dmin(lrot: Array, lpos: Array, gap: slice, given: Given) -> tuple[Array, Array]:
        r, p, _ = generate(lrot, lpos, gap, given, dmin.path_errors)  # type: ignore[attr-defined]
        pin_keys(r, p, gap, given)
        return r, p

    dmin.path_errors = {}  # type: ignore[attr-defined]  # per gap: [(sum of cm, frames)]
    methods: dict[str, KeyMethod] = {"DMIN": dmin}
    if not ik:
        return methods
    from dmin.ik import fix  # the CCD IK package; imported here so the protocol runs without it

    chains = fix.LegChains.coerce(layout.legs)
    weight = fix.PREDICTION_WEIGHT if prediction_weight is None else prediction_weight

    def dmin_ik(lrot: Array, lpos: Array, gap: slice, given: Given) -> tuple[Array, Array]:
        s, e = gap.start, gap.stop
        r, p, legs = generate(lrot, lpos, gap, given, dmin_ik.path_errors)  # type: ignore[attr-defined]
        k = before_frames
        before = fix.joint_positions(lrot[:, s - k : s], lpos[:, s - k : s], parents, chains.joints)
        after = fix.joint_positions(lrot[:, e : e + k], lpos[:, e : e + k], parents, chains.joints)
        # The legs are the image's leg columns (chains.joints order, the windows' frame): the IK
        # keeps the feet where the network put them after the root moved onto the path.
        r_new, _ = fix.fix_legs(r, p, parents, chains, legs, before, after, prediction_weight=weight)
        r_new = np.array(r_new, dtype=np.float64, copy=True)
        pin_keys(r_new, p, gap, given)
        return r_new, p

    dmin_ik.path_errors = {}  # type: ignore[attr-defined]
    methods["DMIN+IK"] = dmin_ik
    return methods


# --------------------------------------------------------------------------------------------
# The protocol


def baselines_for(condition: str) -> dict[str, KeyMethod]:
    """The baselines of a condition: plain Interp and the conditioned Interp."""
    conditioned = interp_through_keys if condition == "key" else interp_along_path
    return {"Interp": plain(interp), INTERP_KEYS if condition == "key" else INTERP_PATH: conditioned}


def evaluate_keys(
    windows: bm.Windows,
    parents: Array,
    roles: bm.Roles,
    stats: bm.TrainStats,
    models: Mapping[str, KeyMethod] | None = None,
    unavailable: Mapping[str, str] | None = None,
    gaps: tuple[int, ...] | list[int] = KEY_GAPS,
    batch_size: int = 256,
    progress: bool = True,
    joints: list[int] | None = None,
) -> dict[str, Any]:
    """Run both conditions over the windows (N, F >= 2 * CONTEXT + max(gaps), J, ...).

    ``models``: the model methods (:func:`make_dmin_methods`), scored beside the baselines under
    both conditions; ``unavailable``: {method: why} for model methods that cannot run (reported,
    never scored). Returns the JSON section: protocol, per condition {methods, results (as
    ``benchmark.results_table``), path_error_cm (the network's own root distance to the path,
    per method and gap)}, not_applicable, bars (:func:`check_bars`).
    """
    models = dict(models or {})
    out: dict[str, Any] = {
        "protocol": {
            "gaps": list(gaps),
            "key_frame": {str(g): key_frame(g, 0) + 1 for g in gaps},  # 1-based transition frame
            "path_joint": int(roles.root),
            "windows": len(windows),
            "conditions": dict(_TITLES),
        },
        "not_applicable": dict(unavailable or {}),
    }
    for cond in CONDITIONS:
        methods = {**baselines_for(cond), **models}
        for m in models.values():
            getattr(m, "path_errors", {}).clear()
        res = bm.evaluate(
            windows,
            gaps,
            methods,
            parents,
            roles,
            stats,
            batch_size,
            progress,
            joints,
            given_for(cond, parents, roles.root),
        )
        entry: dict[str, Any] = {
            "methods": [bm.GROUND_TRUTH, *methods],
            "results": bm.results_table(res, list(methods)),
        }
        if cond == "path":
            entry["path_error_cm"] = {
                name: {
                    str(g): sum(v[0] for v in rows) / max(sum(v[1] for v in rows), 1)
                    for g, rows in sorted(errs.items())
                }
                for name, m in models.items()
                if (errs := getattr(m, "path_errors", {}))
            }
        out[cond] = entry
    out["bars"] = check_bars(out, gaps)
    return out


def _subject(section: Mapping[str, Any]) -> str | None:
    """The method the bars are checked for: DMIN+IK, else DMIN, scored or not applicable."""
    for name in ("DMIN+IK", "DMIN"):
        if name in section["key"]["results"] or name in section.get("not_applicable", {}):
            return name
    return None


def check_bars(
    section: Mapping[str, Any], gaps: tuple[int, ...] | list[int] = KEY_GAPS
) -> list[dict[str, Any]]:
    """Each bar at each gap: {condition, metric, method, base, limit, gap, value, base_value,
    ratio, passed}; passed is None (and value None) where the method was not scored (no model,
    or not applicable)."""
    method = _subject(section)
    rows = []
    for bar in BARS:
        table = section[bar.condition]["results"]
        for g in gaps:
            cell = table.get(method, {}).get(str(g), {}) if method else {}
            v = cell.get(bar.metric)
            base = table.get(bar.base, {}).get(str(g), {}).get(bar.metric)
            ok = v is not None and base is not None and np.isfinite(v) and np.isfinite(base) and base > 0
            ratio = float(v / base) if ok else None
            rows.append(
                {
                    "condition": bar.condition,
                    "metric": bar.metric,
                    "method": method,
                    "base": bar.base,
                    "limit": bar.limit,
                    "gap": g,
                    "value": v,
                    "base_value": base,
                    "ratio": ratio,
                    "passed": None if ratio is None else bool(ratio <= bar.limit),
                }
            )
    return rows


def markdown(section: Mapping[str, Any]) -> str:
    """The section as Markdown: one benchmark table set per condition, the network's distance to
    the path, what was not applicable, and the bars."""
    gaps = list(section["protocol"]["gaps"])
    lines = [
        "## Inner keys and a root path",
        "",
        f"{section['protocol']['windows']} test windows; the key at transition frame "
        + ", ".join(f"{v} of {g}" for g, v in section["protocol"]["key_frame"].items())
        + ". Every method passes through the key and keeps its root on the path.",
        "",
    ]
    for what, why in section["not_applicable"].items():
        lines += [f"{what}: not applicable ({why}).", ""]
    for cond in CONDITIONS:
        lines += [f"### {_TITLES[cond]}", "", bm.markdown(section[cond]["results"], gaps)]
        for name, by_gap in section[cond].get("path_error_cm", {}).items():
            off = ", ".join(f"gap {g}: {v:.2f} cm" for g, v in by_gap.items())
            lines += [
                f"{name}: the network's own root, before it is put on the path, is off it by {off} (mean).",
                "",
            ]
    lines += [
        "### Bars",
        "",
        "| condition | metric | method / base | limit | " + " | ".join(f"gap {g}" for g in gaps) + " |",
    ]
    lines.append("| --- | --- | --- | ---: |" + " ---: |" * len(gaps))
    for bar in BARS:
        rows = [
            r
            for r in section["bars"]
            if r["condition"] == bar.condition and r["metric"] == bar.metric and r["base"] == bar.base
        ]
        method = rows[0]["method"] if rows else None
        cells = []
        for g in gaps:
            r = next((x for x in rows if x["gap"] == g), None)
            if r is None or r["ratio"] is None:
                cells.append("n/a" if method in section["not_applicable"] else "-")
            else:
                cells.append(f"{r['ratio']:.3f} " + ("pass" if r["passed"] else "**FAIL**"))
        lines.append(
            f"| {bar.condition} | {bar.metric} | {method or '-'} / {bar.base} | {bar.limit:g} | "
            + " | ".join(cells)
            + " |"
        )
    lines.append("")
    return "\n".join(lines)
