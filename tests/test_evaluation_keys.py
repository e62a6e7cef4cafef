"""The keys-and-path protocol (evaluation.keys): baselines, the DMIN method with keys and a root
path, a 2-channel model reported as not applicable, batching, and the CLI section.

Motion: two Bandai fixture clips (tests/fixtures/bandai); models: a random-weights 3-channel
export (dmin.export.onnx.random_models) and a 2-channel identity stand-in, both built here.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from dmin.evaluation import benchmark as bm
from dmin.evaluation import keys
from dmin.evaluation.baselines import interp
from dmin.motion import quat

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "bandai"
TEST_CLIP = "dataset-2_walk_normal_010.bvh"  # 240 frames: 5 test windows
TRAIN_CLIP = "dataset-2_walk-turn-left_exhausted_038.bvh"  # 95 frames: 1 training window


@pytest.fixture(scope="module")
def cache() -> SimpleNamespace:
    from dmin.motion.bvh import read_bvh

    if not (FIXTURES / TEST_CLIP).is_file() or not (FIXTURES / TRAIN_CLIP).is_file():
        pytest.skip("no Bandai fixtures in tests/fixtures/bandai")
    clips = [read_bvh(FIXTURES / TRAIN_CLIP), read_bvh(FIXTURES / TEST_CLIP)]
    lens = np.array([c.lrot.shape[0] for c in clips])
    return SimpleNamespace(
        names=list(clips[0].names),
        parents=np.asarray(clips[0].parents),
        offsets=np.asarray(clips[0].offsets),
        lrot=np.concatenate([c.lrot for c in clips]).astype(np.float32),
        lpos=np.concatenate([c.lpos for c in clips]).astype(np.float32),
        clip_start=np.concatenate([[0], np.cumsum(lens)[:-1]]),
        clip_len=lens,
        split=np.array([bm.TRAIN, bm.TEST], dtype=np.int8),
    )


@pytest.fixture(scope="module")
def roles(cache: SimpleNamespace) -> bm.Roles:
    return bm.find_roles(cache.names)


@pytest.fixture(scope="module")
def windows(cache: SimpleNamespace, roles: bm.Roles) -> bm.Windows:
    return bm.extract_windows(cache, bm.TEST, roles)


@pytest.fixture(scope="module")
def moved(windows: bm.Windows) -> bm.Windows:
    """The windows away from their canonical frame (turned and moved), so that keys and paths
    must reach the canvas in each window's own canonical frame."""
    from dmin.motion.canonical import Rigid, apply

    xf = Rigid(quat.from_angle_axis(np.array(0.7), np.array([0.0, 1.0, 0.0])), np.array([50.0, 0.0, -30.0]))
    return bm.Windows(*apply(windows.lrot, windows.lpos, xf), windows.clip, windows.start)


@pytest.fixture(scope="module")
def layout(cache: SimpleNamespace) -> Any:
    from dmin.motion.image import Layout

    return Layout.from_skeleton(cache.names, cache.parents, cache.offsets)


@pytest.fixture(scope="module")
def model3(tmp_path_factory: pytest.TempPathFactory, layout: Any) -> tuple[Path, Any]:
    """A random-weights generator with the 3-channel mask, and its session."""
    pytest.importorskip("torch")
    ort = pytest.importorskip("onnxruntime")
    from dmin.export.onnx import random_models

    gen, _ = random_models(layout, tmp_path_factory.mktemp("models3"))
    return gen, ort.InferenceSession(str(gen), providers=["CPUExecutionProvider"])


@pytest.fixture(scope="module")
def model2(tmp_path_factory: pytest.TempPathFactory, layout: Any) -> tuple[Path, Any]:
    """An identity generator with the 2-channel mask of the models before inner keys."""
    onnx = pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    from onnx import TensorProto, helper

    d, t = layout.width, layout.canvas
    graph = helper.make_graph(
        [helper.make_node("Identity", ["motion"], ["motion_out"])],
        "g",
        [
            helper.make_tensor_value_info("motion", TensorProto.FLOAT, ["B", t, d]),
            helper.make_tensor_value_info("mask", TensorProto.FLOAT, ["B", t, 2]),
        ],
        [helper.make_tensor_value_info("motion_out", TensorProto.FLOAT, ["B", t, d])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    model.metadata_props.add(key="dmin.layout", value=layout.to_json())
    path = tmp_path_factory.mktemp("models2") / "gen2.onnx"
    onnx.save(model, str(path))
    return path, ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def _batch(windows: bm.Windows, gap: int, condition: str, parents: np.ndarray, joint: int) -> tuple:
    """(gt_r, gt_p, hidden_r, hidden_p, gap slice, Given) for all windows at one gap."""
    length = 2 * bm.CONTEXT + gap
    gt_r, gt_p = windows.lrot[:, :length], windows.lpos[:, :length]
    sl = slice(bm.CONTEXT, bm.CONTEXT + gap)
    in_r, in_p = bm.hide_gap(gt_r, gt_p, sl)
    return gt_r, gt_p, in_r, in_p, sl, keys.given_for(condition, parents, joint)(gt_r, gt_p, sl)


# ---------------------------------------------------------------------------------- protocol


def test_key_frame_is_the_middle_of_the_gap() -> None:
    assert keys.key_frame(45) == bm.CONTEXT + 22  # 22 frames on each side
    assert keys.key_frame(30) == bm.CONTEXT + 14  # 14 before, 15 after
    assert keys.key_frame(1) == bm.CONTEXT


def test_given_takes_the_ground_truth(windows: bm.Windows, cache: SimpleNamespace, roles: bm.Roles) -> None:
    gt_r, gt_p, _, _, sl, g = _batch(windows, 30, "key", cache.parents, roles.root)
    assert g.frames.tolist() == [keys.key_frame(30)] and g.path is None
    np.testing.assert_array_equal(g.lrot[:, 0], gt_r[:, keys.key_frame(30)])
    _, _, _, _, _, gp = _batch(windows, 30, "path", cache.parents, roles.root)
    assert len(gp.frames) == 0 and gp.path is not None and gp.path.shape == (len(windows), 30, 3)
    want = keys.joint_world(gt_r[:, sl], gt_p[:, sl], cache.parents, roles.root)
    np.testing.assert_allclose(gp.path, want)
    with pytest.raises(ValueError):
        keys.given_for("both", cache.parents, roles.root)


# ---------------------------------------------------------------------------------- baselines


@pytest.mark.parametrize("gap", keys.KEY_GAPS)
def test_interp_through_keys_passes_the_key_and_is_interp_on_each_side(
    windows: bm.Windows, cache: SimpleNamespace, roles: bm.Roles, gap: int
) -> None:
    gt_r, gt_p, in_r, in_p, sl, g = _batch(windows, gap, "key", cache.parents, roles.root)
    r, p = keys.interp_through_keys(in_r, in_p, sl, g)
    b, j = len(windows), len(cache.names)
    assert r.shape == (b, gap, j, 4) and p.shape == (b, gap, j, 3)
    k = keys.key_frame(gap) - sl.start
    np.testing.assert_array_equal(r[:, k], gt_r[:, sl.start + k])
    np.testing.assert_array_equal(p[:, k], gt_p[:, sl.start + k])
    # Each side is plain Interp between its two known frames (context, key, context).
    full_r, full_p = in_r.copy(), in_p.copy()
    full_r[:, sl.start + k], full_p[:, sl.start + k] = gt_r[:, sl.start + k], gt_p[:, sl.start + k]
    left = interp(full_r, full_p, slice(sl.start, sl.start + k))
    right = interp(full_r, full_p, slice(sl.start + k + 1, sl.stop))
    np.testing.assert_array_equal(r[:, :k], left[0])
    np.testing.assert_array_equal(p[:, :k], left[1])
    np.testing.assert_array_equal(r[:, k + 1 :], right[0])
    np.testing.assert_array_equal(p[:, k + 1 :], right[1])
    # It reads only the key from the gap: hiding the gap differently changes nothing.
    other_r = in_r.copy()
    other_r[:, sl] = quat.eye(other_r[:, sl].shape[:-1])
    np.testing.assert_array_equal(keys.interp_through_keys(other_r, in_p, sl, g)[0], r)
    # And it differs from plain Interp, which ignores the key.
    assert not np.allclose(p, interp(in_r, in_p, sl)[1])


def test_interp_through_keys_without_keys_is_interp_and_adjacent_keys(
    windows: bm.Windows, cache: SimpleNamespace, roles: bm.Roles
) -> None:
    gt_r, gt_p, in_r, in_p, sl, g = _batch(windows, 30, "path", cache.parents, roles.root)
    r, p = keys.interp_through_keys(in_r, in_p, sl, g)
    want = interp(in_r, in_p, sl)
    np.testing.assert_array_equal(r, want[0])
    np.testing.assert_array_equal(p, want[1])
    f = np.array([sl.start, sl.start + 1, sl.stop - 1])  # first, second and last gap frames
    two = keys.Given(f, gt_r[:, f], gt_p[:, f], None, roles.root, cache.parents)
    r, p = keys.interp_through_keys(in_r, in_p, sl, two)
    np.testing.assert_array_equal(r[:, [0, 1, -1]], gt_r[:, f])
    assert np.isfinite(r).all()
    for bad in ([sl.start - 1], [sl.stop], [sl.start + 3, sl.start + 3]):
        fb = np.array(bad)
        with pytest.raises(ValueError):
            keys.interp_through_keys(in_r, in_p, sl, keys.Given(fb, gt_r[:, fb], gt_p[:, fb], None, 0, cache.parents))


def test_interp_along_path_puts_the_root_on_the_path(
    windows: bm.Windows, cache: SimpleNamespace, roles: bm.Roles
) -> None:
    _, _, in_r, in_p, sl, g = _batch(windows, 45, "path", cache.parents, roles.root)
    assert cache.parents[roles.root] >= 0  # Bandai's Hips under joint_Root: placed through its parent
    r, p = keys.interp_along_path(in_r, in_p, sl, g)
    np.testing.assert_allclose(keys.joint_world(r, p, cache.parents, roles.root), g.path, atol=1e-9)
    plain_r, plain_p = interp(in_r, in_p, sl)
    np.testing.assert_array_equal(r, plain_r)  # rotations are Interp's
    other = [j for j in range(len(cache.names)) if j != roles.root]
    np.testing.assert_array_equal(p[:, :, other], plain_p[:, :, other])  # only the root moves
    # A hierarchy root carries the path directly.
    top = keys.on_path(plain_r, plain_p, cache.parents, 0, g.path)
    np.testing.assert_allclose(top[:, :, 0], g.path)


# ------------------------------------------------------------------------------------- DMIN


def test_key_images_continue_the_last_context_row(windows: bm.Windows, layout: Any) -> None:
    from dmin.motion.image import make_window

    r, p = windows.lrot[0], windows.lpos[0]
    s, e = bm.CONTEXT, bm.CONTEXT + 30
    w = make_window(r[:s], p[:s], r[e : e + bm.CONTEXT], p[e : e + bm.CONTEXT], 30, layout)
    # The first after-context frame as a "key": the row make_window itself wrote for it.
    img = keys.key_images(w, r[s - 1], p[s - 1], -r[e : e + 1], p[e : e + 1], layout)
    np.testing.assert_allclose(img[0], w.canvas[w.gap[1]], atol=1e-5)
    # A key turned 150 degrees from the last context frame: still in that row's hemisphere,
    # whatever the sign of its own w.
    j = layout.num_joints
    turn = quat.from_angle_axis(np.full(j, np.radians(150.0)), np.broadcast_to([0.6, 0.8, 0.0], (j, 3)))
    key = quat.mul(r[s - 1], turn)
    q = keys.key_images(w, r[s - 1], p[s - 1], key[None], p[s - 1 : s], layout)[0, : 4 * j].reshape(j, 4)
    last = w.canvas[w.gap[0] - 1, : 4 * j].reshape(j, 4)
    assert (quat.dot(q, last) > 0).all()
    assert (q[:, 0] < 0).any()  # the case that a key's own w >= 0 would get wrong
    np.testing.assert_allclose(np.abs(quat.dot(q[1:], key[1:])), 1.0, atol=1e-6)  # joint 0 is moved by xf


def test_dmin_passes_through_the_key(
    moved: bm.Windows, cache: SimpleNamespace, roles: bm.Roles, layout: Any, model3: tuple, monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("dmin.ik.fix")
    _, sess = model3
    assert keys.mask_channels(sess) == 3 and keys.not_applicable(sess) is None
    methods = keys.make_dmin_methods(sess, layout, ik=True)
    assert set(methods) == {"DMIN", "DMIN+IK"}
    gt_r, gt_p, in_r, in_p, sl, g = _batch(moved, 30, "key", cache.parents, roles.root)
    k = keys.key_frame(30)
    for name, m in methods.items():
        r, p = m(in_r, in_p, sl, g)
        assert r.shape == (len(moved), 30, len(cache.names), 4), name
        np.testing.assert_allclose(quat.align(r[:, k - sl.start], gt_r[:, k]), gt_r[:, k], atol=1e-12)
        np.testing.assert_allclose(p[:, k - sl.start], gt_p[:, k], atol=1e-12)
    # The network itself reproduces the key row (the key reached the canvas in the window's
    # frame and hemisphere), before the key is pinned.
    monkeypatch.setattr(keys, "pin_keys", lambda *a: None)
    r, p = methods["DMIN"](in_r, in_p, sl, g)
    np.testing.assert_allclose(quat.align(r[:, k - sl.start], gt_r[:, k]), gt_r[:, k], atol=1e-4)
    got = keys.joint_world(r, p, cache.parents, roles.root)[:, k - sl.start]
    np.testing.assert_allclose(got, keys.joint_world(gt_r, gt_p, cache.parents, roles.root)[:, k], atol=1e-3)
    # And the key changes the other frames: without it the network fills the gap otherwise.
    none = keys.Given(np.zeros(0, dtype=np.int64), gt_r[:, :0], gt_p[:, :0], None, roles.root, cache.parents)
    r0, p0 = methods["DMIN"](in_r, in_p, sl, none)
    assert not np.allclose(p0[:, :, roles.root], p[:, :, roles.root], atol=1e-3)


def test_dmin_follows_the_path(
    moved: bm.Windows, cache: SimpleNamespace, roles: bm.Roles, layout: Any, model3: tuple
) -> None:
    _, sess = model3
    m = keys.make_dmin_methods(sess, layout)["DMIN"]
    _, _, in_r, in_p, sl, g = _batch(moved, 45, "path", cache.parents, roles.root)
    r, p = m(in_r, in_p, sl, g)
    np.testing.assert_allclose(keys.joint_world(r, p, cache.parents, roles.root), g.path, atol=1e-9)
    ((total, frames),) = m.path_errors[45]  # type: ignore[attr-defined]
    assert frames == len(moved) * 45
    # The path reached the canvas: the network's own root (the in-graph fill of a random model
    # with a near-zero correction) is nearer the path than Interp's.
    ir, ip = interp(in_r, in_p, sl)
    far = np.linalg.norm(keys.joint_world(ir, ip, cache.parents, roles.root) - g.path, axis=-1).mean()
    assert total / frames < 0.5 * far
    bad = keys.Given(g.frames, g.lrot, g.lpos, g.path, roles.root + 1, cache.parents)
    with pytest.raises(ValueError):
        m(in_r, in_p, sl, bad)


def test_dmin_batching(windows: bm.Windows, cache: SimpleNamespace, roles: bm.Roles, layout: Any, model3: tuple) -> None:
    _, sess = model3
    _, _, in_r, in_p, sl, g = _batch(windows, 45, "key", cache.parents, roles.root)
    one = keys.make_dmin_methods(sess, layout, batch_size=2)["DMIN"](in_r, in_p, sl, g)
    all_ = keys.make_dmin_methods(sess, layout, batch_size=64)["DMIN"](in_r, in_p, sl, g)
    np.testing.assert_allclose(one[0], all_[0], atol=1e-6)
    np.testing.assert_allclose(one[1], all_[1], atol=1e-4)
    # A window alone gets what it gets in a batch.
    sub = keys.Given(g.frames, g.lrot[1:2], g.lpos[1:2], None, g.joint, g.parents)
    alone = keys.make_dmin_methods(sess, layout)["DMIN"](in_r[1:2], in_p[1:2], sl, sub)
    np.testing.assert_allclose(alone[1][0], all_[1][1], atol=1e-4)


def test_two_channel_model_is_not_applicable(layout: Any, model2: tuple) -> None:
    _, sess = model2
    assert keys.mask_channels(sess) == 2
    assert "2 channels" in (keys.not_applicable(sess) or "")
    with pytest.raises(ValueError, match="2 channels"):
        keys.make_dmin_methods(sess, layout)


# ----------------------------------------------------------------------------- the protocol


def _stats(cache: SimpleNamespace, roles: bm.Roles) -> bm.TrainStats:
    return bm.compute_train_stats(cache, roles, progress=False)


def test_evaluate_keys_baselines_and_batches(windows: bm.Windows, cache: SimpleNamespace, roles: bm.Roles) -> None:
    st = _stats(cache, roles)
    sec = keys.evaluate_keys(windows, cache.parents, roles, st, progress=False)
    assert sec["protocol"]["key_frame"] == {"30": 15, "45": 23}
    assert set(sec["key"]["results"]) == {bm.GROUND_TRUTH, "Interp", keys.INTERP_KEYS}
    assert set(sec["path"]["results"]) == {bm.GROUND_TRUTH, "Interp", keys.INTERP_PATH}
    for cond, base in (("key", keys.INTERP_KEYS), ("path", keys.INTERP_PATH)):
        for g in ("30", "45"):
            assert sec[cond]["results"][base][g]["L2P"] < sec[cond]["results"]["Interp"][g]["L2P"]
    # No model: nothing to check the bars for.
    assert len(sec["bars"]) == 6 and all(b["passed"] is None and b["method"] is None for b in sec["bars"])
    small = keys.evaluate_keys(windows, cache.parents, roles, st, batch_size=2, progress=False)
    for cond in keys.CONDITIONS:
        for m, by_gap in sec[cond]["results"].items():
            for g, cell in by_gap.items():
                for metric, v in cell.items():
                    assert small[cond]["results"][m][g][metric] == pytest.approx(v, rel=1e-9, abs=1e-12)
    md = keys.markdown(sec)
    assert "### Bars" in md and keys.INTERP_PATH in md


def test_check_bars() -> None:
    cell = {"L2P": 1.0, "foot_skate": 1.0}
    sec = {
        "key": {"results": {"DMIN+IK": {"30": {"L2P": 0.5}, "45": {"L2P": 0.7}}, keys.INTERP_KEYS: {"30": cell, "45": cell}}},
        "path": {
            "results": {
                "DMIN+IK": {"30": {"L2P": 0.5, "foot_skate": 1.3}, "45": {"L2P": 0.2, "foot_skate": 2.0}},
                keys.INTERP_PATH: {"30": cell, "45": cell},
                bm.GROUND_TRUTH: {"30": {"foot_skate": 1.0}, "45": {"foot_skate": 1.0}},
            }
        },
        "not_applicable": {},
    }
    got = {(b["condition"], b["metric"], b["gap"]): b["passed"] for b in keys.check_bars(sec)}
    assert got == {
        ("key", "L2P", 30): True,
        ("key", "L2P", 45): False,
        ("path", "L2P", 30): True,
        ("path", "L2P", 45): True,
        ("path", "foot_skate", 30): True,
        ("path", "foot_skate", 45): False,
    }


def _args(**kw: Any) -> argparse.Namespace:
    base = dict(
        cache="unused", gaps="5,15", model=None, ik=False, ain=None, out=None, plots=None, stats=None,
        max_windows=None, batch_size=64, no_progress=True, skip_benchmark=True, ain_baseline=False, keys=True,
    )  # fmt: skip
    base.update(kw)
    return argparse.Namespace(**base)


def test_cli_keys_with_a_two_channel_model(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, cache: SimpleNamespace, model2: tuple
) -> None:
    from dmin.evaluation import cli

    cache_file = tmp_path / "cache.npz"
    cache_file.write_bytes(b"stand-in")  # only its fingerprint is read
    monkeypatch.setattr(cli, "_load_cache", lambda path: cache)
    out = tmp_path / "out"
    assert cli.run(_args(cache=str(cache_file), out=str(out), model=str(model2[0]), ik=True)) == 0
    rep = json.loads((out / "benchmark.json").read_text())
    sec = rep["keys"]
    assert "results" not in rep  # --skip-benchmark: only this section
    assert set(sec["not_applicable"]) == {"DMIN", "DMIN+IK"}
    for cond in keys.CONDITIONS:
        assert not {"DMIN", "DMIN+IK"} & set(sec[cond]["results"])
    assert all(b["method"] == "DMIN+IK" and b["passed"] is None and b["value"] is None for b in sec["bars"])
    md = (out / "benchmark.md").read_text()
    assert "DMIN+IK: not applicable" in md and "| n/a |" in md


def test_cli_keys_with_a_three_channel_model(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, cache: SimpleNamespace, model3: tuple
) -> None:
    pytest.importorskip("dmin.ik.fix")
    from dmin.evaluation import cli

    cache_file = tmp_path / "cache.npz"
    cache_file.write_bytes(b"stand-in")
    monkeypatch.setattr(cli, "_load_cache", lambda path: cache)
    out = tmp_path / "out"
    assert cli.run(_args(cache=str(cache_file), out=str(out), model=str(model3[0]), ik=True, max_windows=3)) == 0
    sec = json.loads((out / "benchmark.json").read_text())["keys"]
    assert sec["not_applicable"] == {} and sec["protocol"]["windows"] == 3
    for cond in keys.CONDITIONS:
        assert {"DMIN", "DMIN+IK"} <= set(sec[cond]["results"])
    assert set(sec["path"]["path_error_cm"]) == {"DMIN", "DMIN+IK"}
    assert all(b["method"] == "DMIN+IK" and b["ratio"] is not None for b in sec["bars"])
    assert "### Bars" in (out / "benchmark.md").read_text()


def test_key_jump_is_the_acceleration_at_the_key() -> None:
    from dmin.evaluation.metrics import key_jump

    t = np.arange(12, dtype=np.float64)
    gpos = np.zeros((2, 12, 3, 3))
    gpos[..., 0] = 2.0 * t[None, :, None]  # constant velocity: no jump anywhere
    np.testing.assert_allclose(key_jump(gpos, np.array([5])), 0.0, atol=1e-12)
    gpos[1, 6:, :, 1] += 3.0  # a step of 3 cm right after frame 5 of window 1
    np.testing.assert_allclose(key_jump(gpos, np.array([5])), [0.0, 3.0])
    np.testing.assert_allclose(key_jump(gpos, np.array([5, 8])), [0.0, 1.5])
