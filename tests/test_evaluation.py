"""Evaluation: baselines, metrics, window extraction and the benchmark on synthetic data."""

from __future__ import annotations

import argparse
import json
import sys
import types
from types import SimpleNamespace

import numpy as np
import pytest
from dmin.evaluation import ain, baselines, benchmark, metrics
from dmin.motion import quat
from dmin.motion.kinematics import fk

# A 3-joint chain: joint 0 carries the trajectory (moving position channels), joints 1 and 2
# hang off it left and right (they stand in for the hips in the canonical frame).
PARENTS = np.array([-1, 0, 0])
OFFSETS = np.array([[0.0, 90.0, 0.0], [10.0, 0.0, 0.0], [-10.0, 0.0, 0.0]])
ROLES = benchmark.Roles(root=0, hips=(1, 2), feet=(1, 2), arm=1)


def linear_motion(frames: int, phase: float = 0.0, speed: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Root position linear in time; every joint rotates at a constant rate about a fixed axis.
    SLERP/LERP between any two frames reproduce this motion exactly.

    -> lrot (F, 3, 4), lpos (F, 3, 3)."""
    t = np.arange(frames, dtype=np.float64)
    axes = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.3, 0.2, 1.0]])
    rates = np.array([0.02, 0.03, -0.025])  # radians/frame: < pi over any 65-frame span
    lrot = quat.from_angle_axis(rates[None, :] * t[:, None] + phase, np.broadcast_to(axes, (frames, 3, 3)))
    lpos = np.broadcast_to(OFFSETS, (frames, 3, 3)).copy()
    lpos[:, 0, 0] += speed * t
    lpos[:, 0, 2] += 0.5 * speed * t
    return lrot, lpos


def fake_cache(lengths: list[int], splits: list[int]) -> SimpleNamespace:
    """A dataset-cache look-alike holding ``linear_motion`` clips."""
    rs, ps = [], []
    for k, n in enumerate(lengths):
        r, p = linear_motion(n, phase=0.1 * k)
        rs.append(r)
        ps.append(p)
    clip_len = np.asarray(lengths, dtype=np.int64)
    return SimpleNamespace(
        names=["Root", "A", "B"],
        parents=PARENTS,
        offsets=OFFSETS,
        lrot=np.concatenate(rs).astype(np.float32),
        lpos=np.concatenate(ps).astype(np.float32),
        clip_start=np.concatenate([[0], np.cumsum(clip_len)[:-1]]).astype(np.int64),
        clip_len=clip_len,
        split=np.asarray(splits, dtype=np.int8),
    )


def unit_stats(j: int = 3, contact: float = 1.0) -> benchmark.TrainStats:
    return benchmark.TrainStats(np.zeros((j, 3)), np.ones((j, 3)), np.full(2, contact), 1)


# ---------------------------------------------------------------------------------- baselines


def test_zero_velocity_holds_last_context_frame() -> None:
    r, p = linear_motion(30)
    fr, fp = baselines.zero_velocity(r[None], p[None], slice(10, 15))
    assert fr.shape == (1, 5, 3, 4) and fp.shape == (1, 5, 3, 3)
    np.testing.assert_allclose(fr[0], np.repeat(r[9:10], 5, axis=0))
    np.testing.assert_allclose(fp[0], np.repeat(p[9:10], 5, axis=0))


def test_interp_reproduces_linear_motion() -> None:
    r, p = linear_motion(40)
    batch_r = np.stack([r, -r])  # the sign of the keys must not matter
    batch_p = np.stack([p, p])
    fr, fp = baselines.interp(batch_r, batch_p, slice(10, 30))
    assert fr.shape == (2, 20, 3, 4)
    np.testing.assert_allclose(fp[0], p[10:30], atol=1e-9)
    for b, sign in ((0, 1.0), (1, -1.0)):
        np.testing.assert_allclose(fr[b], sign * r[10:30], atol=1e-9)


def test_interp_weights_evenly_spaced() -> None:
    np.testing.assert_allclose(baselines.interp_weights(3), [0.25, 0.5, 0.75])


def test_gap_must_have_keys() -> None:
    r, p = linear_motion(10)
    with pytest.raises(ValueError):
        baselines.interp(r[None], p[None], slice(0, 5))
    with pytest.raises(ValueError):
        baselines.interp(r[None], p[None], slice(5, 10))


# ------------------------------------------------------------------------------------ metrics


def test_l2q_hand_checked_and_sign_invariant() -> None:
    gt = quat.eye((1, 2, 2))
    pred = gt.copy()
    pred[0, 1, 0] = [0.0, 1.0, 0.0, 0.0]  # frame 1, joint 0: |(-1, 1, 0, 0)| = sqrt(2)
    p, g = metrics.prepare_quats(pred, gt)
    np.testing.assert_allclose(metrics.l2q(p, g), [np.sqrt(2) / 2])
    # A whole track with the opposite sign is the same rotation: no error.
    p, g = metrics.prepare_quats(-gt, gt)
    np.testing.assert_allclose(metrics.l2q(p, g), [0.0])


def test_l2p_normalisation() -> None:
    gt = np.zeros((1, 2, 2, 3))
    pred = gt.copy()
    pred[0, :, 1, 2] = 4.0  # 4 cm off in z of joint 1, whose z std is 2 -> 2 std
    mean = np.full((2, 3), 7.0)  # the mean cancels in a difference
    std = np.ones((2, 3))
    std[1, 2] = 2.0
    np.testing.assert_allclose(metrics.l2p(pred, gt, mean, std), [2.0])
    np.testing.assert_allclose(metrics.zscore(np.full((2, 3), 9.0), mean, std)[1], [2.0, 2.0, 1.0])


def test_npss_zero_for_identical_positive_otherwise() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, 20, 8))
    assert metrics.npss(x, x) == pytest.approx(0.0, abs=1e-12)
    y = x + 0.5 * rng.normal(size=x.shape)
    assert metrics.npss(x, y) > 0.01
    # A smoother prediction (the low-pass shape of interpolation) moves power to low frequencies.
    t = np.linspace(0, 1, 20)
    gt = np.sin(2 * np.pi * 3 * t)[None, :, None] + 0.0 * x[:1, :, :1]
    pr = np.sin(2 * np.pi * 1 * t)[None, :, None]
    assert metrics.npss(gt, pr) > 0.1


def test_npss_matches_reference_formula_and_ignores_silent_features() -> None:
    rng = np.random.default_rng(1)
    gt = rng.normal(size=(4, 15, 5))
    pr = rng.normal(size=(4, 15, 5))
    # The LaFAN1 formula, written out directly.
    gp = np.real(np.fft.fft(gt, axis=1)) ** 2
    pp = np.real(np.fft.fft(pr, axis=1)) ** 2
    gtot, ptot = gp.sum(1), pp.sum(1)
    emd = np.abs(np.cumsum(pp / ptot[:, None], 1) - np.cumsum(gp / gtot[:, None], 1)).sum(1)
    ref = np.average(emd, weights=gtot)
    assert metrics.npss(gt, pr) == pytest.approx(ref)
    # An all-zero feature (weight 0) must not turn the result into NaN.
    gt0 = np.concatenate([gt, np.zeros((4, 15, 1))], axis=2)
    pr0 = np.concatenate([pr, np.zeros((4, 15, 1))], axis=2)
    assert metrics.npss(gt0, pr0) == pytest.approx(ref)
    # Batch accumulation equals one big batch.
    e1, w1 = metrics.npss_terms(gt[:2], pr[:2])
    e2, w2 = metrics.npss_terms(gt[2:], pr[2:])
    acc = (np.sum(e1 * w1) + np.sum(e2 * w2)) / (w1.sum() + w2.sum())
    assert acc == pytest.approx(ref)


def test_foot_skate() -> None:
    g = np.zeros((1, 6, 2, 3))
    g[..., 1] = 0.5  # both joints at contact height
    s, c = metrics.foot_skate(g, [0, 1], np.array([1.0, 1.0]))
    assert s[0] == 0.0 and c[0] == 10  # stationary feet: no skate, 5 steps x 2 joints
    g[0, :, 0, 0] = 2.0 * np.arange(6)  # joint 0 slides 2 cm/frame in x
    g[0, :, 0, 1] = 0.5 + 10.0 * np.arange(6)  # ... but lifts off: only steps fully below count
    g[0, :, 1, 2] = 1.5 * np.arange(6)  # joint 1 slides 1.5 cm/frame in z on the ground
    g[0, :, 1, 1] += 1.0 * np.arange(6)  # vertical motion is not skate (joint 1 stays < 1 cm? no)
    s, c = metrics.foot_skate(g, [0, 1], np.array([1.0, 1.0]))
    # joint 1 heights 0.5, 1.5, ... -> only frame 0 is below 1 cm, no full contact step;
    # joint 0 heights 0.5, 10.5, ... -> none either.
    assert c[0] == 0 and s[0] == 0.0
    g[0, :, 1, 1] = 0.2
    s, c = metrics.foot_skate(g, [0, 1], np.array([1.0, 1.0]))
    assert c[0] == 5 and s[0] / c[0] == pytest.approx(1.5)


def test_seam_jump() -> None:
    t = np.arange(12, dtype=np.float64)
    g = np.zeros((1, 12, 2, 3))
    g[0, :, :, 0] = 3.0 * t[:, None]  # constant velocity: no jump
    assert metrics.seam_jump(g, 4, 8)[0] == pytest.approx(0.0)
    h = g.copy()
    h[0, 4:8] = h[0, 3]  # hold: seam A jump = |0 - 3| = 3, seam B = |3 - (g[8] - g[3] = 15)| = 12
    assert metrics.seam_jump(h, 4, 8)[0] == pytest.approx(0.5 * (3.0 + 12.0))


# ------------------------------------------------------------------------------------ windows


@pytest.mark.parametrize(
    ("n", "expected"), [(64, []), (65, [0]), (104, [0]), (105, [0, 40]), (145, [0, 40, 80])]
)
def test_window_starts(n: int, expected: list[int]) -> None:
    assert benchmark.window_starts(n) == expected


def test_window_index_and_extraction() -> None:
    cache = fake_cache([70, 150, 64, 105, 90], [2, 2, 2, 0, 1])
    clips, starts = benchmark.window_index(cache.clip_len, cache.split, benchmark.TEST)
    assert clips.tolist() == [0, 1, 1, 1] and starts.tolist() == [0, 0, 40, 80]
    w = benchmark.extract_windows(cache, benchmark.TEST, ROLES)
    assert len(w) == 4 and w.lrot.shape == (4, 65, 3, 4)
    # Canonical frame: at frame 9 the root sits on the origin (ground) and faces +X.
    _, g = fk(w.lrot, w.lpos, PARENTS)
    np.testing.assert_allclose(g[:, 9, 0, [0, 2]], 0.0, atol=1e-5)
    left = g[:, 9, 1] - g[:, 9, 2]
    fwd = np.cross(left, [0.0, 1.0, 0.0])
    np.testing.assert_allclose(fwd[:, 2], 0.0, atol=1e-5)
    assert np.all(fwd[:, 0] > 0)
    assert len(benchmark.extract_windows(cache, benchmark.TEST, ROLES, max_windows=2)) == 2


def test_spread() -> None:
    assert benchmark.spread(10, None).tolist() == list(range(10))
    assert benchmark.spread(10, 3).tolist() == [0, 4, 9]


def test_find_roles_bandai_names() -> None:
    names = [
        "joint_Root",
        "Hips",
        "Spine",
        "Chest",
        "Neck",
        "Head",
        "Shoulder_L",
        "UpperArm_L",
        "LowerArm_L",
        "Hand_L",
        "Shoulder_R",
        "UpperArm_R",
        "LowerArm_R",
        "Hand_R",
        "UpperLeg_L",
        "LowerLeg_L",
        "Foot_L",
        "Toes_L",
        "UpperLeg_R",
        "LowerLeg_R",
        "Foot_R",
        "Toes_R",
    ]
    r = benchmark.find_roles(names)
    assert r.root == 1 and r.hips == (14, 18) and r.feet == (16, 17, 20, 21) and r.arm == 8
    with pytest.raises(KeyError):
        benchmark.find_roles(["a", "b"])


# ---------------------------------------------------------------------------------- benchmark


def test_interp_scores_zero_on_linear_motion_zero_velocity_does_not() -> None:
    cache = fake_cache([65, 105, 80], [2, 2, 2])
    w = benchmark.extract_windows(cache, benchmark.TEST, ROLES)
    res = benchmark.evaluate(
        w, [5, 30, 45], baselines.BASELINES, PARENTS, ROLES, unit_stats(), batch_size=2, progress=False
    )
    for g, r in res.items():
        assert r.n_windows == 4
        m = r.metrics
        assert m["Interp"]["L2Q"] < 1e-5 and m["Interp"]["L2P"] < 1e-4, g
        assert m["Interp"]["NPSS"] < 1e-5
        # Rotating joints accelerate along arcs; the exact fill has the ground truth's seams.
        assert m["Interp"]["seam_jump"] == pytest.approx(m[benchmark.GROUND_TRUTH]["seam_jump"], abs=1e-4)
        assert m["zero-velocity"]["L2Q"] > 0.01 and m["zero-velocity"]["L2P"] > 0.1
        assert m["zero-velocity"]["seam_jump"] > 1.0
        assert len(r.l2q["Interp"]) == 4
    # Longer gaps hurt the hold more.
    assert res[45].metrics["zero-velocity"]["L2P"] > res[5].metrics["zero-velocity"]["L2P"]


def test_methods_cannot_see_the_gap() -> None:
    cache = fake_cache([65], [2])
    w = benchmark.extract_windows(cache, benchmark.TEST, ROLES)
    seen = {}

    def peek(lrot, lpos, gap):
        seen["gap"] = lrot[:, gap].copy()
        return lrot[:, gap], lpos[:, gap]  # "copy the ground truth": must score like a hold

    res = benchmark.evaluate_gap(
        w, 15, {"peek": peek, **baselines.BASELINES}, PARENTS, ROLES, unit_stats(), progress=False
    )
    np.testing.assert_allclose(seen["gap"], np.repeat(w.lrot[:, 9:10], 15, axis=1))
    assert res.metrics["peek"]["L2Q"] == pytest.approx(res.metrics["zero-velocity"]["L2Q"])


def test_train_stats_and_cache(tmp_path) -> None:
    cache = fake_cache([65, 105, 70], [0, 0, 2])
    st = benchmark.compute_train_stats(cache, ROLES, batch_size=2, progress=False, fingerprint="x")
    assert st.n_windows == 3
    w = benchmark.extract_windows(cache, benchmark.TRAIN, ROLES)
    _, g = fk(w.lrot, w.lpos, PARENTS)
    flat = g.reshape(-1, 3, 3)
    np.testing.assert_allclose(st.pos_mean, flat.mean(0), atol=1e-6)
    np.testing.assert_allclose(st.pos_std, flat.std(0), atol=1e-6)
    np.testing.assert_allclose(
        st.contact,
        np.percentile(flat[:, [1, 2], 1], benchmark.CONTACT_PERCENTILE, axis=0) + benchmark.CONTACT_MARGIN,
    )
    path = str(tmp_path / "stats.npz")
    st.save(path)
    again = benchmark.load_or_compute_stats(cache, ROLES, path, "x", progress=False)
    np.testing.assert_allclose(again.pos_mean, st.pos_mean)
    # Another cache's fingerprint forces a recompute (and rewrite).
    other = benchmark.load_or_compute_stats(cache, ROLES, path, "y", progress=False)
    assert other.fingerprint == "y" and benchmark.TrainStats.load(path).fingerprint == "y"


def test_markdown_table() -> None:
    table = {
        benchmark.GROUND_TRUTH: {"5": {"foot_skate": 0.1, "seam_jump": 0.2}},
        "Interp": {"5": dict(L2Q=0.1, L2P=0.2, NPSS=0.003, foot_skate=0.4, seam_jump=0.5)},
    }
    md = benchmark.markdown(table, [5])
    assert "| Interp | 0.1000 |" in md
    assert md.count("| ground truth |") == 2  # only foot skate and seam jump


# ------------------------------------------------------------------------------------------ AIN


def test_ain_heuristic_exact_on_constant_translation() -> None:
    # Pure translation at 2 cm/frame: distance over speed counts the frame steps exactly.
    frames = 20 + 25
    r = quat.eye((1, frames, 3))
    p = np.broadcast_to(OFFSETS, (1, frames, 3, 3)).copy()
    p[0, :, 0, 0] = 2.0 * np.arange(frames)
    ctx = np.r_[0:10, 35:45]
    est = ain.heuristic_frames(r[:, ctx], p[:, ctx], PARENTS)
    assert est[0] == pytest.approx(25.0)
    assert ain.snap(np.array([24.0, 0.0, 200.0, 14.9, 15.1]), [5, 25, 45]).tolist() == [1, 0, 2, 0, 1]


def test_ain_windows_and_score() -> None:
    cache = fake_cache([45, 130], [2, 2])
    data = ain.extract_ain_windows(cache, [5, 25, 85], ROLES)
    # class 5 (30 frames): clip 0 at 0; clip 1 at 0, 40, 80 -> 4; class 25 (45): 1 + 3 = 4;
    # class 85 (105 frames): clip 1 only, at 0 -> 1.
    assert data.label.tolist() == [0] * 4 + [1] * 4 + [2]
    assert data.lrot.shape == (9, 20, 3, 4)
    res = ain.evaluate_ain(data, {"heuristic": ain.heuristic_predictor(PARENTS, [5, 25, 85])}, [5, 25, 85])
    assert res["heuristic"]["n"] == 9
    s = ain.score(np.array([0, 1, 1]), np.array([0, 1, 2]), [5, 25, 85])
    assert s["accuracy"] == pytest.approx(2 / 3)
    assert s["mae_frames"] == pytest.approx(60 / 3)
    assert s["confusion"] == [[1, 0, 0], [0, 1, 0], [0, 1, 0]]
    assert "| 85 | 0 | 1 | 0 |" in ain.ain_markdown({"x": s}, [5, 25, 85])


# ------------------------------------------------------------------------------------------ CLI


def _bandai_like_cache(n_clips: int = 6) -> SimpleNamespace:
    """A 22-joint Bandai-named skeleton walking linearly, for the CLI and ONNX paths."""
    names = [
        "joint_Root",
        "Hips",
        "Spine",
        "Chest",
        "Neck",
        "Head",
        "Shoulder_L",
        "UpperArm_L",
        "LowerArm_L",
        "Hand_L",
        "Shoulder_R",
        "UpperArm_R",
        "LowerArm_R",
        "Hand_R",
        "UpperLeg_L",
        "LowerLeg_L",
        "Foot_L",
        "Toes_L",
        "UpperLeg_R",
        "LowerLeg_R",
        "Foot_R",
        "Toes_R",
    ]
    parents = np.array([-1, 0, 1, 2, 3, 4, 3, 6, 7, 8, 3, 10, 11, 12, 1, 14, 15, 16, 1, 18, 19, 20])
    off = np.zeros((22, 3))
    off[1] = [0, 90, 0]
    off[2:6] = [0, 12, 0]
    off[[6, 10]] = [[8, 10, 0], [-8, 10, 0]]
    off[[7, 8, 9]] = [12, 0, 0]
    off[[11, 12, 13]] = [-12, 0, 0]
    off[[14, 18]] = [[9, -5, 0], [-9, -5, 0]]
    off[[15, 16, 19, 20]] = [0, -40, 0]
    off[[17, 21]] = [0, -6, 12]
    rng = np.random.default_rng(3)
    rs, ps, lens = [], [], []
    for _ in range(n_clips):
        n = int(rng.integers(65, 160))
        t = np.arange(n)[:, None]
        axis = rng.normal(size=(1, 22, 3))
        lrot = quat.from_angle_axis(
            0.01 * rng.normal(size=(1, 22)) * t + 0.2 * rng.normal(size=(1, 22)),
            np.broadcast_to(axis, (n, 22, 3)),
        )
        lpos = np.broadcast_to(off, (n, 22, 3)).copy()
        lpos[:, 1, 0] += 2.0 * t[:, 0]
        rs.append(lrot)
        ps.append(lpos)
        lens.append(n)
    clip_len = np.asarray(lens)
    return SimpleNamespace(
        names=names,
        parents=parents,
        offsets=off,
        lrot=np.concatenate(rs).astype(np.float32),
        lpos=np.concatenate(ps).astype(np.float32),
        clip_start=np.concatenate([[0], np.cumsum(clip_len)[:-1]]),
        clip_len=clip_len,
        split=np.array([0, 0, 0, 2, 2, 2][:n_clips], dtype=np.int8),
    )


def _args(**kw) -> argparse.Namespace:
    base = dict(
        cache=None,
        gaps="5,15",
        model=None,
        ik=False,
        ain=None,
        out=None,
        plots=None,
        stats=None,
        max_windows=None,
        batch_size=64,
        no_progress=True,
        skip_benchmark=False,
        ain_baseline=False,
        split="test",
        ik_weight=None,
        blend=False,
    )
    base.update(kw)
    return argparse.Namespace(**base)


def test_cli_baselines(tmp_path, monkeypatch, capsys) -> None:
    from dmin.evaluation import cli

    cache = _bandai_like_cache()
    cache_file = tmp_path / "cache.npz"
    cache_file.write_bytes(b"stand-in")  # only its fingerprint is read
    monkeypatch.setattr(cli, "_load_cache", lambda path: cache)
    out = tmp_path / "out"
    rc = cli.run(_args(cache=str(cache_file), out=str(out), plots=str(tmp_path / "plots")))
    assert rc == 0
    report = json.loads((out / "benchmark.json").read_text())
    assert report["n_windows"] > 0
    assert set(report["results"]) == {"ground truth", "zero-velocity", "Interp"}
    assert report["results"]["Interp"]["5"]["L2Q"] < report["results"]["zero-velocity"]["5"]["L2Q"]
    assert (out / "benchmark.md").exists() and (out / "train_stats.npz").exists()
    assert {p.name for p in (tmp_path / "plots").iterdir()} == {
        "metrics.png",
        "rotation_curves.png",
        "poses.png",
    }
    assert "test windows:" in capsys.readouterr().out


def test_cli_ain_baseline_only(tmp_path, monkeypatch) -> None:
    from dmin.evaluation import cli

    cache = _bandai_like_cache()
    monkeypatch.setattr(cli, "_load_cache", lambda path: cache)
    out = tmp_path / "out"
    assert cli.run(_args(cache="unused", out=str(out), skip_benchmark=True, ain_baseline=True)) == 0
    rep = json.loads((out / "benchmark.json").read_text())
    assert "results" not in rep and rep["ain"]["classes"] == [5, 25, 45, 65, 85]
    assert set(rep["ain"]["results"]) == {"distance/speed heuristic"}


def test_cli_requires_cache(monkeypatch) -> None:
    from dmin.evaluation import cli

    monkeypatch.delenv("DMIN_CACHE", raising=False)
    assert cli.run(_args()) == 2


def _stand_in_cache(tmp_path, monkeypatch, cache) -> str:
    """A cache file on disk (its fingerprint is read) that the CLI loads as ``cache``."""
    from dmin.evaluation import cli

    monkeypatch.setattr(cli, "_load_cache", lambda path: cache)
    cache_file = tmp_path / "cache.npz"
    cache_file.write_bytes(b"stand-in")
    return str(cache_file)


def test_cli_cache_splits(tmp_path, monkeypatch, capsys) -> None:
    from dmin.evaluation import cli

    cache = _multi_source_cache()
    cache.split = np.array([0, 1, 0, 2, 2, 1, 3, 3], dtype=np.int8)
    cache_file = _stand_in_cache(tmp_path, monkeypatch, cache)
    assert cli.run(_args(cache=cache_file, split="train")) == 2
    assert "--split is test or validation" in capsys.readouterr().err
    out = tmp_path / "out"
    assert cli.run(_args(cache=cache_file, split="validation", out=str(out))) == 0
    rep = json.loads((out / "benchmark.json").read_text())
    assert rep["protocol"]["split"] == "validation" and set(rep["groups"]) == {"validation:idle", "held-out:content:wave-left-hand"}
    assert (out / "benchmark.md").read_text().startswith(f"{rep['n_windows']} validation windows")


def _identity_onnx(
    path, layout, inputs: list[str], output: str, meta: dict[str, str], classes: int = 0
) -> None:
    """A stand-in model: the generator returns its input; the AIN returns a constant."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    d = layout.width
    inits = []
    if output == "motion_out":
        ins = [
            helper.make_tensor_value_info("motion", TensorProto.FLOAT, ["B", layout.canvas, d]),
            helper.make_tensor_value_info("mask", TensorProto.FLOAT, ["B", layout.canvas, 2]),
        ]
        nodes = [helper.make_node("Identity", ["motion"], ["motion_out"])]
        outs = [helper.make_tensor_value_info("motion_out", TensorProto.FLOAT, ["B", layout.canvas, d])]
    else:
        ins = [helper.make_tensor_value_info("context", TensorProto.FLOAT, ["B", 20, d])]
        w = helper.make_tensor(
            "w", TensorProto.FLOAT, [d, classes], np.zeros((d, classes), np.float32).ravel()
        )
        b = helper.make_tensor("b", TensorProto.FLOAT, [classes], np.arange(classes, dtype=np.float32))
        nodes = [
            helper.make_node("ReduceMean", ["context"], ["m"], axes=[1], keepdims=0),
            helper.make_node("Gemm", ["m", "w", "b"], ["logits"]),
            helper.make_node("Softmax", ["logits"], ["probabilities"], axis=1),
        ]
        outs = [helper.make_tensor_value_info("probabilities", TensorProto.FLOAT, ["B", classes])]
        inits = [w, b]
    graph = helper.make_graph(nodes, "g", ins, outs, initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    for k, v in meta.items():
        model.metadata_props.add(key=k, value=v)
    onnx.save(model, str(path))


def _identity_generator_on(cache, tmp_path, monkeypatch, layout_cls, cli):
    """The stand-in generator of ``cache``'s skeleton and a stand-in cache file that
    ``cli._load_cache`` answers with ``cache``: -> (cache file, generator file)."""
    layout = layout_cls.from_skeleton(cache.names, cache.parents, cache.offsets)
    gen = tmp_path / "gen.onnx"
    _identity_onnx(gen, layout, ["motion", "mask"], "motion_out", {"dmin.layout": layout.to_json()})
    cache_file = tmp_path / "cache.npz"
    cache_file.write_bytes(b"stand-in")
    monkeypatch.setattr(cli, "_load_cache", lambda path: cache)
    return cache_file, gen


def test_cli_onnx_generator_and_ain(tmp_path, monkeypatch) -> None:
    pytest.importorskip("onnxruntime")
    image = pytest.importorskip("dmin.motion.image")
    from dmin.evaluation import cli

    cache = _bandai_like_cache()
    layout = image.Layout.from_skeleton(cache.names, cache.parents, cache.offsets)
    gen = tmp_path / "gen.onnx"
    _identity_onnx(gen, layout, ["motion", "mask"], "motion_out", {"dmin.layout": layout.to_json()})
    ainf = tmp_path / "ain.onnx"
    _identity_onnx(
        ainf,
        layout,
        ["context"],
        "probabilities",
        {"dmin.layout": layout.to_json(), "dmin.classes": "[5, 25, 45]"},
        classes=3,
    )
    cache_file = tmp_path / "cache.npz"
    cache_file.write_bytes(b"stand-in")
    monkeypatch.setattr(cli, "_load_cache", lambda path: cache)
    out = tmp_path / "out"
    # A stand-in IK that records its calls and changes nothing: DMIN+IK must then equal DMIN.

    calls = []

    import dmin.ik
    import dmin.ik.fix as real_fix

    def fix_legs(lrot, lpos, parents, legs, targets, before, after, prediction_weight):
        calls.append((lrot.shape, targets.shape, legs.chains, before.shape, after.shape, prediction_weight))
        return lrot, {}

    stub = types.ModuleType("dmin.ik.fix")
    stub.fix_legs = fix_legs
    stub.LegChains = real_fix.LegChains
    stub.PREDICTION_WEIGHT = real_fix.PREDICTION_WEIGHT
    stub.joint_positions = real_fix.joint_positions
    monkeypatch.setitem(sys.modules, "dmin.ik.fix", stub)
    monkeypatch.setattr(dmin.ik, "fix", stub, raising=False)
    rc = cli.run(
        _args(
            cache=str(cache_file),
            out=str(out),
            model=str(gen),
            ik=True,
            ain=str(ainf),
            plots=str(tmp_path / "p"),
        )
    )
    assert rc == 0
    rep = json.loads((out / "benchmark.json").read_text())
    shape, targets, chains, before, after, weight = calls[0]
    assert weight == real_fix.PREDICTION_WEIGHT and rep["ik_prediction_weight"] == weight
    b = shape[0]
    assert shape[1:] == (5, 22, 4) and targets == (b, 5, 8, 3) and chains == tuple(layout.legs)
    assert before == (b, 2, 8, 3) and after == (b, 2, 8, 3)
    assert rep["results"]["DMIN+IK"]["15"]["L2Q"] == pytest.approx(rep["results"]["DMIN"]["15"]["L2Q"])
    # The identity "generator" leaves the canvas placeholder (the last frame before the gap)
    # in the gap: it must score exactly like the zero-velocity hold.
    for g in ("5", "15"):
        for m in ("L2Q", "L2P", "NPSS", "seam_jump"):
            assert rep["results"]["DMIN"][g][m] == pytest.approx(
                rep["results"]["zero-velocity"][g][m], rel=1e-4, abs=1e-5
            )
    a = rep["ain"]
    assert a["classes"] == [5, 25, 45]
    # The constant AIN always says the last class.
    conf = np.array(a["results"]["AIN"]["confusion"])
    assert conf[:, :2].sum() == 0 and conf[:, 2].sum() == a["results"]["AIN"]["n"]
    assert "distance/speed heuristic" in a["results"]


def test_blend_on_the_benchmark_path_is_the_services() -> None:
    """``--blend`` (models._blend): a still pair's generated window becomes the model's base
    between the keys (the Hermite curve of its tangent frames), its IK share 0; a moving pair's
    stays as generated, to the bit, share 1."""
    image = pytest.importorskip("dmin.motion.image")
    from dmin.evaluation import models
    from dmin.motion.fk_levels import joint_positions
    from dmin.motion.interp import hermite

    cache = _bandai_like_cache(1)
    layout = image.Layout.from_skeleton(cache.names, cache.parents, cache.offsets)
    rng = np.random.default_rng(0)
    f, j, s, e = 40, 22, 15, 25
    pose = quat.normalize(rng.normal(size=(j, 4)))
    lrot = np.broadcast_to(pose, (2, f, j, 4)).copy()
    lpos = np.broadcast_to(cache.offsets, (2, f, j, 3)).copy()
    # Window 1 walks (3 cm a frame at 30 fps) and turns every joint quickly; window 0 stands.
    t = np.arange(f, dtype=np.float64)
    lpos[1, :, 1, 0] += 3.0 * t
    lrot[1] = quat.mul(quat.from_angle_axis(0.05 * t[:, None] * np.ones((f, j)), np.broadcast_to([0.0, 1.0, 0.0], (f, j, 3))), pose)
    n = e - s
    r = quat.normalize(lrot[:, s:e] + 0.1 * rng.normal(size=(2, n, j, 4)))
    p = lpos[:, s:e] + rng.normal(size=(2, n, j, 3))
    legs = rng.normal(size=(2, n, 8, 3))
    given = r.copy()
    c = layout.context
    wins = [image.make_window(lrot[b, s - c : s], lpos[b, s - c : s], lrot[b, e : e + c], lpos[b, e : e + c], e - s, layout) for b in range(2)]
    out_r, out_p, out_legs, share = models._blend(lrot, lpos, slice(s, e), wins, r, p, legs, layout, 30.0, 30.0)
    assert share[0] == 0.0 and share[1] == 1.0
    edge = np.r_[s - 2 : s, e : e + 2]
    base_r, base_p = hermite((lrot[0, edge], lpos[0, edge]), n, 30.0)
    np.testing.assert_allclose(np.abs(quat.dot(out_r[0], base_r)), 1.0, atol=1e-9)
    np.testing.assert_allclose(out_p[0], base_p, atol=1e-9)
    np.testing.assert_allclose(out_legs[0], joint_positions(out_r[0], out_p[0], list(layout.parents), list(layout.leg_joints)), atol=1e-9)
    assert np.array_equal(out_r[1], r[1]) and np.array_equal(out_p[1], p[1]) and np.array_equal(out_legs[1], legs[1])
    assert np.array_equal(r, given)  # the inputs are not written to


def test_cli_blend_adds_the_services_method(tmp_path, monkeypatch) -> None:
    """`dmin evaluate --model M --ik --blend` scores "DMIN+IK+blend" beside "DMIN+IK"."""
    pytest.importorskip("onnxruntime")
    image = pytest.importorskip("dmin.motion.image")
    from dmin.evaluation import cli

    cache = _bandai_like_cache()
    cache.frame_time = 1.0 / 30.0
    cache_file, gen = _identity_generator_on(cache, tmp_path, monkeypatch, image.Layout, cli)
    out = tmp_path / "out"
    assert cli.run(_args(cache=str(cache_file), out=str(out), model=str(gen), ik=True, blend=True)) == 0
    rep = json.loads((out / "benchmark.json").read_text())
    for g in ("5", "15"):
        assert np.isfinite(rep["results"]["DMIN+IK+blend"][g]["L2P"])
        assert set(rep["results"]["DMIN+IK+blend"][g]) == set(rep["results"]["DMIN+IK"][g])


def _multi_source_cache() -> SimpleNamespace:
    """Eight clips: bandai train 0-2, bandai test 3-4, one test clip of a source without toes,
    two clips of a held-out content."""
    c = _bandai_like_cache(8)
    c.split = np.array([0, 0, 0, 2, 2, 2, 3, 3], dtype=np.int8)
    c.source = ["bandai"] * 5 + ["idle"] + ["bandai"] * 2
    c.heldout = [""] * 6 + ["content:wave-left-hand"] * 2
    c.present = np.ones((8, 22), dtype=bool)
    c.present[5, [17, 21]] = False
    return c


def test_eval_groups() -> None:
    main, groups = benchmark.eval_groups(_bandai_like_cache())
    assert main.select.tolist() == [False] * 3 + [True] * 3 and groups == [] and main.joints == list(range(22))
    main, groups = benchmark.eval_groups(_multi_source_cache())
    assert np.flatnonzero(main.select).tolist() == [3, 4]
    assert [g.name for g in groups] == ["test:idle", "held-out:content:wave-left-hand"]
    assert np.flatnonzero(groups[0].select).tolist() == [5] and 17 not in groups[0].joints and len(groups[0].joints) == 20
    assert np.flatnonzero(groups[1].select).tolist() == [6, 7] and len(groups[1].joints) == 22


def test_eval_groups_on_the_validation_split() -> None:
    c = _multi_source_cache()
    c.split = np.array([0, 1, 0, 2, 2, 1, 3, 3], dtype=np.int8)
    main, groups = benchmark.eval_groups(c, benchmark.VALIDATION)
    assert main.name == "validation" and np.flatnonzero(main.select).tolist() == [1]
    assert [g.name for g in groups] == ["validation:idle", "held-out:content:wave-left-hand"]
    assert np.flatnonzero(groups[0].select).tolist() == [5]
    # The held-out groups are the same whichever split the main set comes from.
    assert np.flatnonzero(groups[1].select).tolist() == [6, 7]


def test_evaluate_on_a_subset_of_joints() -> None:
    c = _bandai_like_cache()
    roles = benchmark.find_roles(c.names)
    w = benchmark.extract_windows(c, benchmark.TEST, roles)
    st = benchmark.compute_train_stats(c, roles, progress=False)
    methods = {"Interp": baselines.BASELINES["Interp"]}
    full = benchmark.evaluate_gap(w, 15, methods, c.parents, roles, st, progress=False)
    same = benchmark.evaluate_gap(w, 15, methods, c.parents, roles, st, progress=False, joints=list(range(22)))
    assert full.metrics == same.metrics
    no_toes = [j for j in range(22) if j not in (17, 21)]
    sub = benchmark.evaluate_gap(w, 15, methods, c.parents, roles, st, progress=False, joints=no_toes)
    assert sub.metrics["Interp"]["L2P"] != full.metrics["Interp"]["L2P"]
    assert np.isfinite(sub.metrics["Interp"]["L2Q"])


def test_ratio_table() -> None:
    table = {"Interp": {"5": {"L2Q": 2.0, "L2P": 4.0, "NPSS": 1.0, "foot_skate": 1.0}},
             "DMIN+IK": {"5": {"L2Q": 1.0, "L2P": 1.0, "NPSS": 0.5, "foot_skate": 1.5}}}  # fmt: skip
    r = benchmark.ratio_table(table, "DMIN+IK")
    assert r == {"L2Q": {"5": 0.5}, "L2P": {"5": 0.25}, "NPSS": {"5": 0.5}, "foot_skate": {"5": 1.5}}
    md = benchmark.ratio_markdown(r, [5], "DMIN+IK")
    assert "| foot_skate | **1.500** |" in md and "| L2P | 0.250 |" in md


def test_cli_reports_every_group(tmp_path, monkeypatch) -> None:
    pytest.importorskip("onnxruntime")
    image = pytest.importorskip("dmin.motion.image")
    from dmin.evaluation import cli

    cache = _multi_source_cache()
    cache_file, gen = _identity_generator_on(cache, tmp_path, monkeypatch, image.Layout, cli)
    out = tmp_path / "out"
    assert cli.run(_args(cache=str(cache_file), out=str(out), model=str(gen), ain_baseline=True)) == 0
    rep = json.loads((out / "benchmark.json").read_text())
    assert rep["n_clips"] == 2
    assert set(rep["groups"]) == {"test:idle", "held-out:content:wave-left-hand"}
    idle = rep["groups"]["test:idle"]
    assert idle["n_clips"] == 1 and idle["n_windows"] > 0 and "Toes_L" not in idle["joints"]
    for grp in [rep, *rep["groups"].values()]:
        res = grp["results"] if "results" in grp else None
        assert res is not None
        ratios = grp["ratio"]["ratios"]
        assert grp["ratio"]["method"] == "DMIN"
        # The identity generator is the zero-velocity hold: its ratio to Interp is theirs.
        for g in ("5", "15"):
            want = res["zero-velocity"][g]["L2P"] / res["Interp"][g]["L2P"]
            assert ratios["L2P"][g] == pytest.approx(want)
    assert set(rep["ain"]["groups"]) == {"test:idle", "held-out:content:wave-left-hand"}
    md = (out / "benchmark.md").read_text()
    assert "### test:idle" in md and "scored without Toes_L, Toes_R" in md and "**DMIN / Interp**" in md


def test_hermite_baseline_is_the_base_per_window() -> None:
    """``hermite_method(k)``: each window's gap filled by motion.interp.hermite from its two
    frames on each side; k = 0 is Interp."""
    from dmin.motion.interp import hermite

    rng = np.random.default_rng(3)
    lrot = quat.normalize(rng.normal(size=(3, 12, 4, 4)))
    lpos = rng.normal(size=(3, 12, 4, 3))
    gap = slice(4, 9)
    r, p = baselines.hermite_method(15.0)(lrot, lpos, gap)
    assert r.shape == (3, 5, 4, 4) and p.shape == (3, 5, 4, 3)
    for b in range(3):
        er, ep = hermite((lrot[b, [2, 3, 9, 10]], lpos[b, [2, 3, 9, 10]]), 5, 15.0)
        np.testing.assert_array_equal(r[b], er)
        np.testing.assert_array_equal(p[b], ep)
    r0, p0 = baselines.hermite_method(0.0)(lrot, lpos, gap)
    ir, ip = baselines.interp(lrot, lpos, gap)
    np.testing.assert_allclose(np.abs(quat.dot(r0, ir)), 1.0, atol=1e-12)
    np.testing.assert_allclose(p0, ip, atol=1e-12)
    with pytest.raises(ValueError, match="two frames"):
        baselines.hermite_method(15.0)(lrot, lpos, slice(1, 5))


def test_cli_hermite_baselines(tmp_path, monkeypatch, capsys) -> None:
    from dmin.evaluation import cli

    cache_file = _stand_in_cache(tmp_path, monkeypatch, _bandai_like_cache())
    assert cli.run(_args(cache=cache_file, hermite="x")) == 2
    assert "bad --hermite" in capsys.readouterr().err
    out = tmp_path / "out"
    assert cli.run(_args(cache=cache_file, hermite="30,0", out=str(out))) == 0
    rep = json.loads((out / "benchmark.json").read_text())
    assert {"Hermite 30", "Hermite 0"} <= set(rep["results"])
    assert rep["results"]["Hermite 0"]["5"]["L2P"] == pytest.approx(rep["results"]["Interp"]["5"]["L2P"], rel=1e-9)
    assert rep["results"]["Hermite 30"]["5"]["L2P"] != pytest.approx(rep["results"]["Interp"]["5"]["L2P"], rel=1e-3)
