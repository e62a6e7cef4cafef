"""``dmin evaluate``: the quality benchmark (and the AIN evaluation) from the command line.

onnxruntime and matplotlib are imported inside :func:`run` only.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shlex
import sys
import time
from typing import Any

import numpy as np

log = logging.getLogger(__name__)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="quality benchmark (LaFAN1 protocol) on the test split",
        description="L2Q, L2P, NPSS, foot skate and seam jump per method and gap length, on 65-frame "
        "test windows every 40 frames. Baselines: zero-velocity and Interp; --model adds DMIN "
        "(and DMIN+IK with --ik); --ain evaluates the gap-length network; --keys adds the inner-key and "
        "root-path protocol (evaluation.keys).",
    )
    p.add_argument(
        "--cache", default=os.environ.get("DMIN_CACHE"), help="dataset cache .npz (default: $DMIN_CACHE)"
    )
    p.add_argument("--gaps", default="5,15,30,45", help="comma-separated gap lengths (default 5,15,30,45)")
    p.add_argument("--model", help="dmin-generator.onnx: adds the DMIN method")
    p.add_argument("--ik", action="store_true", help="with --model: also DMIN+IK (ik.fix.fix_legs)")
    p.add_argument(
        "--ik-weight", type=float, default=None,
        help="with --ik and --cache: the IK targets' weight of the predicted leg positions against the FK of the "
        "predicted rotations (default: ik.fix.PREDICTION_WEIGHT, the service's)",
    )  # fmt: skip
    p.add_argument(
        "--hermite", default="",
        help="with --cache: comma-separated tangent frames K; adds the baseline 'Hermite K' (the generator's base, "
        "motion.interp.hermite, without the network) for each",
    )  # fmt: skip
    p.add_argument("--ain", help="dmin-ain.onnx: evaluate the gap-length classifier")
    p.add_argument(
        "--ain-baseline",
        action="store_true",
        help="evaluate the gap-length heuristic alone (classes 5,25,45,65,85) when there is no --ain model",
    )
    p.add_argument("--out", help="directory for benchmark.md and benchmark.json (with --rig: a folder for rig.json, or the .json file itself)")
    p.add_argument("--plots", help="directory for the figures")
    p.add_argument("--stats", help="training-statistics .npz to read or write (default: OUT/train_stats.npz)")
    p.add_argument(
        "--max-windows",
        type=int,
        help="evaluate at most N test windows (evenly spread; per class for the AIN)",
    )
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument(
        "--keys",
        action="store_true",
        help="also the protocol with an inner key at the middle of a 30- and a 45-frame gap and with the "
        "ground-truth root path given (evaluation.keys; baselines Interp through the keys and along the "
        "path; DMIN needs a generator with the 3-channel mask)",
    )
    p.add_argument(
        "--skip-benchmark", action="store_true", help="skip the main benchmark (the AIN and --keys sections still run)"
    )
    p.add_argument(
        "--rig",
        metavar="DIR",
        help="instead: a folder of BVH clips of any rig and frame rate, through the service's pipeline "
        "(evaluation.rigs; gaps in seconds with --gaps-seconds; --model/--ain the ONNX files)",
    )
    p.add_argument("--gaps-seconds", default="0.5,1,1.5", help="with --rig: gaps in seconds")
    p.add_argument("--split", default="test", choices=("test", "validation", "train", "all"), help="which clips: with --rig any; with --cache test (default) or validation")
    p.add_argument("--max-clips", type=int, default=0, help="with --rig: at most N clips")
    p.add_argument("--no-gate", action="store_true", help="with --rig: without the still-pair blend (service.inplace)")
    p.add_argument("--blend", action="store_true",
                   help="with --cache --model --ik: also 'DMIN+IK+blend', the service's still-pair blend (service.inplace) before the IK, as a request gets it")  # fmt: skip
    p.add_argument("--no-self-check", action="store_true", help="with --rig: without the self-check (service.selfcheck)")
    p.add_argument("--context-seconds", type=float, default=1.0,
                   help="with --rig: each window's context on both sides (the self-check needs two model contexts and the gap)")  # fmt: skip
    p.set_defaults(func=run)


def _load_cache(path: str) -> Any:
    from dmin.motion.dataset import load_cache

    return load_cache(path)


def _rig_out(out: str | None) -> str | None:
    """Where ``--rig``'s results go: a path ending in .json is the file itself, anything else a
    folder for rig.json (the docs' commands name the file)."""
    if not out:
        return None
    return out if out.endswith(".json") else os.path.join(out, "rig.json")


def run(args: argparse.Namespace) -> int:
    if getattr(args, "rig", None):
        from dmin.evaluation import rigs

        return rigs.run(
            argparse.Namespace(
                rig=args.rig, split=args.split, gaps_seconds=args.gaps_seconds, generator=args.model,
                ain=args.ain, no_ik=not args.ik, max_clips=args.max_clips, no_gate=args.no_gate, out=_rig_out(args.out),
                no_self_check=args.no_self_check, context_seconds=args.context_seconds,
            )
        )  # fmt: skip
    from dmin.evaluation import ain as ain_eval
    from dmin.evaluation import benchmark as bm
    from dmin.evaluation.baselines import BASELINES, hermite_method

    if not args.cache:
        sys.stderr.write("dmin evaluate: give --cache FILE or set DMIN_CACHE\n")
        return 2
    try:
        gaps = [int(g) for g in str(args.gaps).split(",") if g.strip()]
    except ValueError:
        sys.stderr.write(f"dmin evaluate: bad --gaps {args.gaps!r}\n")
        return 2
    try:
        tangents = [float(k) for k in str(getattr(args, "hermite", "") or "").split(",") if k.strip()]
    except ValueError:
        sys.stderr.write(f"dmin evaluate: bad --hermite {args.hermite!r}\n")
        return 2
    if any(g < 1 or 2 * bm.CONTEXT + g > bm.WINDOW for g in gaps):
        sys.stderr.write(f"dmin evaluate: gaps must lie in 1..{bm.WINDOW - 2 * bm.CONTEXT}\n")
        return 2
    split = getattr(args, "split", "test")
    if split not in ("test", "validation"):
        sys.stderr.write("dmin evaluate: with --cache, --split is test or validation\n")
        return 2
    which = bm.VALIDATION if split == "validation" else bm.TEST
    if args.ik and not args.model:
        sys.stderr.write("dmin evaluate: --ik needs --model\n")
        return 2
    t0 = time.time()
    progress = not args.no_progress
    cache = _load_cache(args.cache)
    names = [str(n) for n in cache.names]
    parents = np.asarray(cache.parents)
    roles = bm.find_roles(names)
    report: dict[str, Any] = {
        # The process's own command line (the console script's argv), for reproducing a run.
        "command": shlex.join(["dmin", *sys.argv[1:]]),
        "cache": os.path.abspath(args.cache),
    }
    md_parts: list[str] = []

    stats_cache: list[bm.TrainStats] = []

    def train_stats() -> bm.TrainStats:
        """The training statistics, computed (or read) once for every section that needs them."""
        if not stats_cache:
            stats_path = args.stats or (os.path.join(args.out, "train_stats.npz") if args.out else None)
            fp = bm.cache_fingerprint(args.cache)
            stats_cache.append(bm.load_or_compute_stats(cache, roles, stats_path, fp, progress))
        return stats_cache[0]

    sessions: dict[str, Any] = {}
    if args.model or args.ain:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        providers = [
            p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in ort.get_available_providers()
        ]
        if args.model:
            sessions["model"] = ort.InferenceSession(args.model, opts, providers=providers)
        if args.ain:
            sessions["ain"] = ort.InferenceSession(args.ain, opts, providers=providers)

    if not args.skip_benchmark:
        from dmin.evaluation import models

        methods: dict[str, bm.Method] = dict(BASELINES)
        for k in tangents:
            methods[f"Hermite {k:g}"] = hermite_method(k)
        if args.model:
            layout = models.layout_of(sessions["model"])
            models.check_skeleton(layout, names, parents)
            methods["DMIN"] = models.make_generator_method(sessions["model"], layout)
            if args.ik:
                ik_method = models.make_ik_method(sessions["model"], layout, prediction_weight=getattr(args, "ik_weight", None))
                methods["DMIN+IK"] = ik_method
                report["ik_prediction_weight"] = ik_method.prediction_weight  # type: ignore[attr-defined]
                if args.blend:
                    methods["DMIN+IK+blend"] = models.make_ik_method(
                        sessions["model"], layout, prediction_weight=getattr(args, "ik_weight", None), blend_fps=1.0 / float(cache.frame_time)
                    )
        stats = train_stats()
        main, groups = bm.eval_groups(cache, which)
        windows = bm.extract_windows(cache, bm.TEST, roles, max_windows=args.max_windows, select=main.select)
        n_clips = len(np.unique(windows.clip))
        sys.stdout.write(
            f"{main.name} windows: {len(windows)} (from {n_clips} clips; {bm.WINDOW} frames every {bm.STRIDE})\n"
        )
        if len(windows) == 0:
            sys.stderr.write(f"dmin evaluate: no {main.name} window\n")
            return 1
        results = bm.evaluate(windows, gaps, methods, parents, roles, stats, args.batch_size, progress, main.joints)
        table = bm.results_table(results, list(methods))
        best = "DMIN+IK" if "DMIN+IK" in methods else "DMIN" if "DMIN" in methods else None
        report.update(
            n_windows=len(windows),
            n_clips=n_clips,
            gaps=gaps,
            methods=[bm.GROUND_TRUTH, *methods],
            results=table,
            protocol={"window": bm.WINDOW, "stride": bm.STRIDE, "context": bm.CONTEXT, "split": main.name},
            contact_height_cm={names[j]: float(h) for j, h in zip(roles.feet, stats.contact, strict=True)},
            train_windows=stats.n_windows,
        )
        md_parts.append(f"{len(windows)} {main.name} windows from {n_clips} clips.\n")
        md_parts.append(bm.markdown(table, gaps))
        if best:
            report["ratio"] = {"method": best, "base": "Interp", "ratios": bm.ratio_table(table, best)}
            md_parts.append(bm.ratio_markdown(report["ratio"]["ratios"], gaps, best))
        if "DMIN+IK" in methods:
            ik_err = models.ik_error_table(methods["DMIN+IK"].ik_errors)  # type: ignore[attr-defined]
            report["ik_target_error_cm"] = ik_err
            md_parts.append("**IK: mean foot/toe distance to its target (cm), before -> after CCD**\n")
            md_parts.append("| gap | before | after |\n| ---: | ---: | ---: |")
            md_parts.append("\n".join(f"| {g} | {v['before_cm']:.3f} | {v['after_cm']:.3f} |" for g, v in ik_err.items()) + "\n")
        if args.plots:
            _plots(args.plots, table, gaps, windows, methods, results, parents, roles, names)
        report["groups"] = {}
        for grp in groups:
            gw = bm.extract_windows(cache, bm.TEST, roles, max_windows=args.max_windows, select=grp.select)
            entry: dict[str, Any] = {"n_clips": int(grp.select.sum()), "n_windows": len(gw), "joints": [names[j] for j in grp.joints]}
            md_parts.append(f"### {grp.name}\n")
            if len(gw) == 0:
                md_parts.append(f"no window of {bm.WINDOW} frames in its {entry['n_clips']} clips\n")
                report["groups"][grp.name] = entry
                continue
            gres = bm.evaluate(gw, gaps, methods, parents, roles, stats, args.batch_size, progress, grp.joints)
            entry["results"] = bm.results_table(gres, list(methods))
            missing = [names[j] for j in range(len(names)) if j not in grp.joints]
            md_parts.append(
                f"{len(gw)} windows from {len(np.unique(gw.clip))} clips"
                + (f"; scored without {', '.join(missing)} (not in every clip)" if missing else "") + ".\n"
            )
            md_parts.append(bm.markdown(entry["results"], gaps))
            if best:
                entry["ratio"] = {"method": best, "base": "Interp", "ratios": bm.ratio_table(entry["results"], best)}
                md_parts.append(bm.ratio_markdown(entry["ratio"]["ratios"], gaps, best))
            report["groups"][grp.name] = entry

    if getattr(args, "keys", False):
        rc = _keys_section(args, cache, which, names, parents, roles, train_stats(), sessions.get("model"), report, md_parts)
        if rc:
            return rc

    if args.ain or args.ain_baseline:
        from dmin.evaluation import models
        from dmin.motion.image import AIN_CLASSES

        predictors: dict[str, ain_eval.Predictor] = {}
        classes = list(AIN_CLASSES)
        if args.ain:
            ain_sess = sessions["ain"]
            classes = models.ain_classes(ain_sess)
            ain_layout = models.layout_of(ain_sess)
            models.check_skeleton(ain_layout, names, parents)
            predictors["AIN"] = ain_eval.onnx_predictor(ain_sess, ain_layout)
        predictors["distance/speed heuristic"] = ain_eval.heuristic_predictor(parents, classes)
        main, groups = bm.eval_groups(cache, which)
        data = ain_eval.extract_ain_windows(cache, classes, roles, max_per_class=args.max_windows, select=main.select)
        sys.stdout.write(f"AIN windows: {len(data.label)}\n")
        ain_res = ain_eval.evaluate_ain(data, predictors, classes)
        report["ain"] = {"classes": classes, "results": ain_res, "groups": {}}
        md_parts.append("**AIN (gap-length classes " + ", ".join(map(str, classes)) + ")**\n")
        md_parts.append(ain_eval.ain_markdown(ain_res, classes))
        for grp in groups:
            try:
                gdata = ain_eval.extract_ain_windows(cache, classes, roles, max_per_class=args.max_windows, select=grp.select)
            except ValueError:  # no clip of the group is long enough for any class
                continue
            gres = ain_eval.evaluate_ain(gdata, predictors, classes)
            report["ain"]["groups"][grp.name] = gres
            md_parts.append(f"**AIN, {grp.name}**\n")
            md_parts.append(ain_eval.ain_markdown(gres, classes))

    md = "\n".join(md_parts)
    sys.stdout.write(md + "\n")
    report["seconds"] = round(time.time() - t0, 1)
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "benchmark.md"), "w") as f:
            f.write(md + "\n")
        with open(os.path.join(args.out, "benchmark.json"), "w") as f:
            json.dump(report, f, indent=2)
        log.info("wrote %s/benchmark.md and benchmark.json", args.out)
    return 0


def _keys_section(
    args: argparse.Namespace,
    cache: Any,
    which: int,
    names: list[str],
    parents: np.ndarray,
    roles: Any,
    stats: Any,
    session: Any,
    report: dict[str, Any],
    md_parts: list[str],
) -> int:
    """The --keys protocol on the main set of split ``which``: report["keys"] and its Markdown."""
    from dmin.evaluation import benchmark as bm
    from dmin.evaluation import keys, models

    dmin: dict[str, keys.KeyMethod] = {}
    unavailable: dict[str, str] = {}
    if session is not None:
        layout = models.layout_of(session)
        models.check_skeleton(layout, names, parents)
        why = keys.not_applicable(session)
        if why:
            unavailable = {m: why for m in (["DMIN", "DMIN+IK"] if args.ik else ["DMIN"])}
        else:
            dmin = keys.make_dmin_methods(session, layout, ik=args.ik, prediction_weight=getattr(args, "ik_weight", None))
    main, _ = bm.eval_groups(cache, which)
    # The main benchmark's windows (65 frames hold the longest gap of the protocol, 45).
    windows = bm.extract_windows(cache, bm.TEST, roles, max_windows=args.max_windows, select=main.select)
    if len(windows) == 0:
        sys.stderr.write(f"dmin evaluate: no {main.name} window for --keys\n")
        return 1
    section = keys.evaluate_keys(
        windows, parents, roles, stats, dmin, unavailable, keys.KEY_GAPS, args.batch_size, not args.no_progress, main.joints
    )
    report["keys"] = section
    md_parts.append(keys.markdown(section))
    return 0


def _plots(out_dir, table, gaps, windows, methods, results, parents, roles, names) -> None:
    """Figures; the example transition is drawn at the longest gap evaluated."""
    from dmin.evaluation import benchmark as bm
    from dmin.evaluation import plots

    g = max(gaps)
    res = results[g]
    w = plots.example_window(res.l2q, "Interp" if "Interp" in res.l2q else next(iter(res.l2q)))
    length = 2 * bm.CONTEXT + g
    gt_r = windows.lrot[w : w + 1, :length]
    gt_p = windows.lpos[w : w + 1, :length]
    sl = slice(bm.CONTEXT, bm.CONTEXT + g)
    in_r, in_p = bm.hide_gap(gt_r, gt_p, sl)
    examples = {bm.GROUND_TRUTH: (gt_r[0], gt_p[0])}
    for name in ("Interp", "DMIN", "DMIN+IK"):
        if name in methods:
            fr, fp = methods[name](in_r, in_p, sl)
            examples[name] = (
                np.concatenate([gt_r[0, : sl.start], fr[0], gt_r[0, sl.stop :]]),
                np.concatenate([gt_p[0, : sl.start], fp[0], gt_p[0, sl.stop :]]),
            )
    paths = plots.write_plots(out_dir, table, gaps, examples, parents, roles, names, g)
    log.info("plots: %s", ", ".join(paths))
