"""motion.fast_rig: every compiled kernel against the plain numpy function it replaces, on random
inputs and on the foreign rigs of the rig tests (renamed, extra joints, other joint frames, Z-up,
metres, the real ReActIdle and CMU fixtures), through the fit and both transfers."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from dmin.motion import fast_rig, fk_levels, interp, jit, quat, resample, rig
from dmin.motion.bvh import read_bvh
from dmin.motion.clip import Motion
from dmin.motion.image import Layout
from dmin.motion.variants import BANDAI, CONVENTIONS, add_leaf, insert_joint, renamed, reorient, z_up

ROOT = Path(__file__).resolve().parent.parent
WALK = ROOT / "service" / "examples" / "walk.bvh"
WAVE = ROOT / "service" / "examples" / "wave.bvh"
REACTIDLE = ROOT / "tests" / "fixtures" / "reactidle" / "001_acted_cut.bvh"
SALSA = ROOT / "tests" / "fixtures" / "cmu" / "salsa_01_cut.bvh"

# The multi-frame kernels run compiled only; fit_pose also runs as Python (without numba).
needs_jit = pytest.mark.skipif(not jit.enable(), reason="numba is not installed (the jit extra)")

Array = np.ndarray


@contextmanager
def plain() -> Iterator[None]:
    """The plain numpy functions (what DMIN_JIT=0 runs)."""
    was = jit.ENABLED
    jit.disable()
    try:
        yield
    finally:
        if was:
            jit.enable()


def both(f: Callable[[], object]) -> tuple[object, object]:
    got = f()
    with plain():
        want = f()
    return got, want


def same_rotations(a: Array, b: Array, atol: float = 1e-9) -> None:
    """Equal as rotations (q and -q alike) and both unit."""
    assert a.shape == b.shape
    np.testing.assert_allclose(np.abs(quat.dot(a, b)), 1.0, atol=atol)
    np.testing.assert_allclose(np.linalg.norm(a, axis=-1), 1.0, atol=1e-12)


def _random_quats(rng: np.random.Generator, shape: tuple[int, ...]) -> Array:
    return quat.normalize(rng.normal(size=(*shape, 4)))


def _tree(rng: np.random.Generator, n: int) -> Array:
    return np.array([-1] + [int(rng.integers(0, j)) for j in range(1, n)], dtype=np.int64)


# ---------------------------------------------------------------- kernels on random inputs


@needs_jit
def test_fk_matches_fk_levels() -> None:
    rng = np.random.default_rng(0)
    parents = _tree(rng, 17)
    lrot, lpos = _random_quats(rng, (5, 17)), rng.normal(size=(5, 17, 3))
    grot, gpos = fast_rig.fk(lrot, lpos, parents)
    with plain():
        want_r, want_p = fk_levels.fk(lrot, lpos, parents)
    np.testing.assert_allclose(grot, want_r, atol=1e-12)  # both w >= 0
    np.testing.assert_allclose(gpos, want_p, atol=1e-12)


@needs_jit
@pytest.mark.parametrize("at", [[0.0, 0.25, 1.5, 2.0, 3.999, 9.0], [-1.0, 0.0, 1.0, 2.0], [0.5]])
def test_resample_matches_plain(at: list[float]) -> None:
    rng = np.random.default_rng(1)
    lrot, lpos = _random_quats(rng, (5, 7)), rng.normal(size=(5, 7, 3))
    lrot[2] = lrot[1] + 1e-9  # an arc too short for SLERP: the nlerp branch
    lrot[3] = -lrot[2]  # the other hemisphere
    (r, p), (wr, wp) = both(lambda: resample.resample(lrot, lpos, np.array(at)))  # type: ignore[misc]
    np.testing.assert_allclose(r, wr, atol=1e-12)
    np.testing.assert_allclose(p, wp, atol=1e-12)


@needs_jit
def test_interpolate_keys_matches_plain() -> None:
    rng = np.random.default_rng(2)
    r0, r1 = _random_quats(rng, (9,)), _random_quats(rng, (9,))
    r1[0] = r0[0]  # no arc at all
    r1[1] = -r0[1]
    p0, p1 = rng.normal(size=(9, 3)), rng.normal(size=(9, 3))
    u = np.linspace(0.0, 1.0, 13)
    (r, p), (wr, wp) = both(lambda: interp.interpolate_keys((r0, p0), (r1, p1), u))  # type: ignore[misc]
    np.testing.assert_allclose(r, wr, atol=1e-12)
    np.testing.assert_allclose(p, wp, atol=1e-12)


@needs_jit
def test_interpolate_keys_other_shapes_stay_plain() -> None:
    """Keys with a frame or batch axis broadcast as before (the kernel takes (J, 4) keys only)."""
    rng = np.random.default_rng(3)
    k0 = (_random_quats(rng, (2, 1, 4)), rng.normal(size=(2, 1, 4, 3)))
    k1 = (_random_quats(rng, (2, 1, 4)), rng.normal(size=(2, 1, 4, 3)))
    (r, p), (wr, wp) = both(lambda: interp.interpolate_keys(k0, k1, np.array([0.2, 0.7])))  # type: ignore[misc]
    assert r.shape == (2, 2, 4, 4)
    np.testing.assert_array_equal(r, wr)
    np.testing.assert_array_equal(p, wp)


# ---------------------------------------------------------------- the fit and the transfers on real rigs


@pytest.fixture(scope="module")
def model() -> rig.ModelRig:
    w = read_bvh(WALK)
    layout = Layout.from_skeleton(w.names, w.parents, w.offsets)
    return rig.model_rig(layout.names, layout.parents, layout.offsets, layout.root)


def _cc_with_extras(m: Motion) -> Motion:
    rng = np.random.default_rng(4)
    m = insert_joint(m, "Hips", "Pelvis", ["UpperLeg_L", "UpperLeg_R"])
    for k, parent in enumerate(["Hand_L", "UpperArm_R", "UpperLeg_L", "Head"]):
        m = add_leaf(m, parent, f"Extra{k}", (2.0, 0.5, 0.0), rng)
    return renamed(m, [dict(zip(BANDAI, CONVENTIONS["cc"], strict=True)).get(n, n) for n in m.names])


RIGS: dict[str, Callable[[], Motion]] = {
    "bandai": lambda: read_bvh(WALK),
    "mixamo": lambda: renamed(read_bvh(WAVE), CONVENTIONS["mixamo"]),
    "cc-with-extras": lambda: _cc_with_extras(read_bvh(WALK)),
    "reoriented": lambda: reorient(read_bvh(WAVE), np.random.default_rng(5)),
    "z-up-metres": lambda: z_up(read_bvh(WALK), 0.01),
    "reactidle": lambda: read_bvh(REACTIDLE),
    "cmu": lambda: read_bvh(SALSA),
}


def _fit(m: Motion, model: rig.ModelRig) -> rig.Retarget:
    rm = rig.map_rig(m.names, m.parents, model)
    pos_ok = np.array([m.has_positions(j) for j in range(m.num_joints)])
    return rig.Retarget.fit(rm, model, m.parents, m.lrot[-1], m.lpos[-1], m.end_sites, pos_ok)


@needs_jit
@pytest.mark.parametrize("name", sorted(RIGS))
def test_fit_and_transfers_match_plain(name: str, model: rig.ModelRig) -> None:
    m = RIGS[name]()
    m = m.slice(max(0, m.num_frames - 12), m.num_frames)
    fast = _fit(m, model)
    with plain():
        slow = _fit(m, model)
    assert fast.up_axis == slow.up_axis and fast.carrier == slow.carrier
    np.testing.assert_allclose(fast.scale, slow.scale, rtol=1e-12)
    same_rotations(fast.offset, slow.offset)

    # context: the clip's frames onto the model, then the floor
    (r, p), (wr, wp) = both(lambda: fast.to_model(m.lrot, m.lpos))  # type: ignore[misc]
    same_rotations(r, wr)
    np.testing.assert_allclose(p, wp, atol=1e-9)
    lifted = fast.ground(r, p)
    with plain():
        lifted_plain = slow.ground(wr, wp)
    np.testing.assert_allclose(lifted, lifted_plain, atol=1e-9)
    assert fast.floor == pytest.approx(slow.floor, abs=1e-9)

    # back: model frames onto the clip between its two key frames
    k0, k1 = (m.lrot[0], m.lpos[0]), (m.lrot[-1], m.lpos[-1])
    u = np.linspace(0.0, 1.0, len(r))
    (cr, cp), (wcr, wcp) = both(lambda: fast.to_clip(r, lifted, k0, k1, u))  # type: ignore[misc]
    same_rotations(cr, wcr)
    np.testing.assert_allclose(cp, wcp, atol=1e-7)


@needs_jit
def test_batched_transfer_equals_one_by_one(model: rig.ModelRig) -> None:
    """Leading batch axes are flattened into frames and restored."""
    m = RIGS["cc-with-extras"]()
    rt = _fit(m, model)
    lrot = np.stack([m.lrot[:6], m.lrot[6:12]])
    lpos = np.stack([m.lpos[:6], m.lpos[6:12]])
    r, p = rt.to_model(lrot, lpos)
    assert r.shape[:2] == (2, 6)
    for b in range(2):
        rb, pb = rt.to_model(lrot[b], lpos[b])
        np.testing.assert_array_equal(r[b], rb)
        np.testing.assert_array_equal(p[b], pb)


@needs_jit
def test_enable_compiles_every_kernel() -> None:
    assert jit.enable() and jit.ENABLED
    for name in ("resample", "interpolate_keys", "fk", "fit_pose", "to_model", "to_clip"):
        assert getattr(fast_rig, name).signatures, name  # the helpers compile inside them


def _poses(model: rig.ModelRig) -> Iterator[tuple[dict[str, Array], dict[str, Array]]]:
    """Role positions and End Sites of real and deformed key poses: every frame of both bundled
    clips, then the same with short bones (the spine on the hips, both shoulders on the neck, as
    metarigs have them), straight and half-bent limbs, and random noise."""
    rng = np.random.default_rng(6)
    for path in (WALK, WAVE):
        m = read_bvh(path)
        grot, gpos = fk_levels.fk(m.lrot, m.lpos, m.parents)
        for f in range(0, m.num_frames, 7):
            wpos = {r: gpos[f, j] for j, r in enumerate(model.role_of) if r}
            end = {model.role_of[j]: gpos[f, j] + quat.mul_vec(grot[f, j], np.asarray(e, dtype=float))
                   for j, e in m.end_sites.items() if model.role_of[j]}  # fmt: skip
            yield wpos, end
            w = dict(wpos)
            w["spine"] = w["hips"].copy()
            w["shoulder_l"] = w["shoulder_r"] = w["neck"].copy()
            for s in "lr":
                top, bottom = w[f"upper_leg_{s}"], w[f"foot_{s}"]
                w[f"lower_leg_{s}"] = (top + bottom) / 2.0 + (0.0 if s == "l" else 0.3 * rng.normal(size=3))
            yield w, end
            yield {r: v + rng.normal(scale=3.0, size=3) for r, v in wpos.items()}, {}
            sparse = {r: v for r, v in wpos.items() if not r.startswith(("toes", "hand", "neck"))}
            yield sparse, {r: v for r, v in end.items() if r in sparse}


@pytest.mark.parametrize("compiled", [True, False])
def test_fit_pose_matches_plain_on_deformed_poses(model: rig.ModelRig, compiled: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """The scalar fit, compiled or as plain Python (what runs without numba), against numpy."""
    if compiled and not jit.enable():
        pytest.skip("numba is not installed (the jit extra)")
    if not compiled:
        monkeypatch.setattr(fast_rig, "fit_pose", getattr(fast_rig.fit_pose, "py_func", fast_rig.fit_pose))
    short = model.leg_length * 0.05
    n = 0
    for wpos, end in _poses(model):
        got = rig._fit_pose_fast(model, wpos, end, short)
        want = rig._fit_pose(model, wpos, end, short)
        same_rotations(got, want, atol=1e-9)
        n += 1
    assert n > 40


@needs_jit
@pytest.mark.parametrize("v0, v1", [((1.0, 0.0, 0.0), (-2.0, 0.0, 0.0)), ((0.0, 3.0, 0.0), (0.0, -1.0, 0.0)),
                                    ((0.3, -0.2, 0.9), (0.1, 0.5, -0.4)), ((0.0, 0.0, 1.0), (0.0, 0.0, 1.0))])  # fmt: skip
def test_between_and_two_vector_match_quat(v0: tuple[float, ...], v1: tuple[float, ...]) -> None:
    """The scalar helpers, opposite and equal directions included."""
    got = np.array(fast_rig._between(v0, v1))
    np.testing.assert_allclose(got, quat.between(np.array(v0), np.array(v1)), atol=1e-12)
    a2, b2 = (0.2, 0.7, -0.1), (-0.5, 0.1, 0.3)
    got = np.array(fast_rig._two_vector(v0, v1, a2, b2))
    same_rotations(got, rig._two_vector(np.array(v0), np.array(v1), np.array(a2), np.array(b2)), atol=1e-12)
