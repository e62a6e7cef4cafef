"""Quaternion maths: against scipy and matrices, batched against single, and the edge cases."""

from __future__ import annotations

import itertools
import warnings
from collections.abc import Iterator

import numpy as np
import pytest
from dmin.motion import quat
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

ORDERS = ["".join(p) for p in itertools.permutations("XYZ")]


def rand_quats(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    return quat.normalize(rng.normal(size=(*shape, 4)))


def to_scipy(q: np.ndarray) -> Rotation:
    return Rotation.from_quat(np.concatenate([q[..., 1:], q[..., :1]], axis=-1).reshape(-1, 4))


def same_rotation(a: np.ndarray, b: np.ndarray, atol: float = 1e-9) -> None:
    np.testing.assert_allclose(np.abs(quat.dot(a, b)), 1.0, atol=atol)


def test_identity_and_mul_against_matrices():
    rng = np.random.default_rng(0)
    a, b = rand_quats(rng, (50,)), rand_quats(rng, (50,))
    np.testing.assert_allclose(quat.mul(quat.eye((50,)), a), a)
    np.testing.assert_allclose(quat.to_matrix(quat.mul(a, b)), quat.to_matrix(a) @ quat.to_matrix(b), atol=1e-12)
    v = rng.normal(size=(50, 3))
    np.testing.assert_allclose(quat.mul_vec(a, v), np.einsum("nij,nj->ni", quat.to_matrix(a), v), atol=1e-12)
    np.testing.assert_allclose(quat.inv_mul_vec(a, quat.mul_vec(a, v)), v, atol=1e-12)
    np.testing.assert_allclose(quat.mul(quat.inv(a), a), quat.eye((50,)), atol=1e-12)
    np.testing.assert_allclose(quat.inv_mul(a, b), quat.mul(quat.inv(a), b))
    np.testing.assert_allclose(quat.mul_inv(a, b), quat.mul(a, quat.inv(b)))
    same_rotation(quat.from_matrix(quat.to_matrix(a)), a)


def test_hand_computed():
    qz = quat.from_angle_axis(np.pi / 2, np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(quat.mul_vec(qz, np.array([1.0, 0, 0])), [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(quat.from_euler(np.array([90.0, 0, 0]), "ZXY"), qz, atol=1e-12)
    # Intrinsic ZXY: Rz(90) Rx(90) takes +Y to +Z (Rx: Y->Z, Rz leaves Z).
    q = quat.from_euler(np.array([90.0, 90.0, 0.0]), "ZXY")
    np.testing.assert_allclose(quat.mul_vec(q, np.array([0, 1.0, 0])), [0, 0, 1], atol=1e-12)


@pytest.mark.parametrize("order", ORDERS + ["ZX", "Y", "ZXZ", "xyz"])
def test_from_euler_matches_scipy(order):
    rng = np.random.default_rng(1)
    a = rng.uniform(-180, 180, size=(200, len(order)))
    a[:4] = [180.0] * len(order), [-180.0] * len(order), [90.0] * len(order), [0.0] * len(order)
    ref = Rotation.from_euler(order.upper(), a, degrees=True).as_quat()
    same_rotation(quat.from_euler(a, order), np.concatenate([ref[:, 3:], ref[:, :3]], axis=-1), atol=1e-12)
    wide = rng.uniform(-720, 720, size=(50, len(order)))
    ref = Rotation.from_euler(order.upper(), np.radians(wide)).as_quat()
    same_rotation(quat.from_euler(np.radians(wide), order, degrees=False), np.concatenate([ref[:, 3:], ref[:, :3]], axis=-1), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(quat.from_euler(a, order), axis=-1), 1.0, atol=1e-14)


def test_from_euler_rejects_bad_orders():
    with pytest.raises(ValueError):
        quat.from_euler(np.zeros(3), "ABC")
    with pytest.raises(ValueError):
        quat.from_euler(np.zeros(2), "ZXY")


@pytest.mark.parametrize("order", ORDERS)
def test_euler_round_trip(order):
    rng = np.random.default_rng(2)
    q = rand_quats(rng, (100,))
    same_rotation(quat.from_euler(quat.to_euler(q, order), order), q, atol=1e-12)
    a = rng.uniform(-170, 170, size=(100, 3))
    a[:, 1] = rng.uniform(-85, 85, size=100)  # the middle angle's canonical range
    np.testing.assert_allclose(quat.to_euler(quat.from_euler(a, order), order), a, atol=1e-9)


def test_batched_equals_single():
    rng = np.random.default_rng(3)
    a, b = rand_quats(rng, (4, 5)), rand_quats(rng, (4, 5))
    v = rng.normal(size=(4, 5, 3))
    ang = rng.uniform(-180, 180, size=(4, 5, 3))
    batched = {
        "mul": quat.mul(a, b), "mul_vec": quat.mul_vec(a, v), "slerp": quat.slerp(a, b, 0.3),
        "nlerp": quat.nlerp(a, b, 0.3), "euler": quat.from_euler(ang, "ZXY"), "to_euler": quat.to_euler(a, "YXZ"),
        "between": quat.between(v, v[::-1]), "matrix": quat.to_matrix(a),
    }
    for i, j in itertools.product(range(4), range(5)):
        np.testing.assert_allclose(batched["mul"][i, j], quat.mul(a[i, j], b[i, j]))
        np.testing.assert_allclose(batched["mul_vec"][i, j], quat.mul_vec(a[i, j], v[i, j]))
        np.testing.assert_allclose(batched["slerp"][i, j], quat.slerp(a[i, j], b[i, j], 0.3))
        np.testing.assert_allclose(batched["nlerp"][i, j], quat.nlerp(a[i, j], b[i, j], 0.3))
        np.testing.assert_allclose(batched["euler"][i, j], quat.from_euler(ang[i, j], "ZXY"))
        np.testing.assert_allclose(batched["to_euler"][i, j], quat.to_euler(a[i, j], "YXZ"))
        np.testing.assert_allclose(batched["between"][i, j], quat.between(v[i, j], v[::-1][i, j]))
        np.testing.assert_allclose(batched["matrix"][i, j], quat.to_matrix(a[i, j]))
    # broadcasting one quaternion against many vectors
    np.testing.assert_allclose(quat.mul_vec(a[0, 0], v), quat.mul_vec(np.broadcast_to(a[0, 0], (4, 5, 4)), v))


def test_unroll():
    rng = np.random.default_rng(4)
    q = rand_quats(rng, (60, 3))
    signs = rng.choice([-1.0, 1.0], size=(60, 3, 1))
    u = quat.unroll(q * signs)
    assert (quat.dot(u[1:], u[:-1]) >= 0).all()
    np.testing.assert_allclose(np.abs(u), np.abs(q))  # only signs change
    # Same as the frame-by-frame definition.
    ref = (q * signs).copy()
    for i in range(1, len(ref)):
        ref[i] = np.where(quat.dot(ref[i], ref[i - 1])[..., None] < 0, -ref[i], ref[i])
    np.testing.assert_allclose(u, ref)
    # along another axis, and degenerate lengths
    np.testing.assert_allclose(quat.unroll(np.swapaxes(q * signs, 0, 1), axis=1), np.swapaxes(u, 0, 1))
    np.testing.assert_allclose(quat.unroll(q[:1]), q[:1])
    assert quat.unroll(q[:0]).shape == (0, 3, 4)


def test_slerp_and_between():
    rng = np.random.default_rng(5)
    a, b = rand_quats(rng, (20,)), rand_quats(rng, (20,))
    same_rotation(quat.slerp(a, b, 0.0), a)
    same_rotation(quat.slerp(a, b, 1.0), b)
    mid = quat.slerp(a, b, 0.5)
    ang = lambda x, y: 2 * np.arccos(np.clip(np.abs(quat.dot(x, y)), 0, 1))  # noqa: E731
    np.testing.assert_allclose(ang(a, mid), ang(mid, b), atol=1e-9)
    same_rotation(quat.slerp(a, a, 0.5), a)  # the short-arc fallback
    v0, v1 = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    r = quat.between(v0, v1)
    out = quat.mul_vec(r, v0)
    np.testing.assert_allclose(out / np.linalg.norm(out, axis=-1, keepdims=True), v1 / np.linalg.norm(v1, axis=-1, keepdims=True), atol=1e-9)
    opp = quat.between(np.array([1.0, 0, 0]), np.array([-1.0, 0, 0]))
    np.testing.assert_allclose(quat.mul_vec(opp, np.array([1.0, 0, 0])), [-1, 0, 0], atol=1e-9)


def test_angle_axis_round_trip():
    rng = np.random.default_rng(6)
    q = rand_quats(rng, (30,))
    angle, axis = quat.to_angle_axis(q)
    assert ((angle >= 0) & (angle <= np.pi + 1e-12)).all()
    same_rotation(quat.from_angle_axis(angle, axis), q)
    np.testing.assert_allclose(quat.normalize(np.zeros(4)), np.zeros(4))  # no division by zero


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-360, 360), min_size=3, max_size=3), st.sampled_from(ORDERS))
def test_from_euler_property(angles, order):
    q = quat.from_euler(np.array(angles), order)
    ref = Rotation.from_euler(order, angles, degrees=True).as_quat()
    assert abs(abs(float(quat.dot(q, np.r_[ref[3], ref[:3]]))) - 1.0) < 1e-12


def test_slerp_matches_scipy_on_either_sign():
    """scipy's Slerp (rotation vectors of the relative rotation: always the shorter arc) as the
    reference, with b given in either sign: a 20 degree blend must never pass through 170."""
    from scipy.spatial.transform import Slerp

    rng = np.random.default_rng(7)
    a = rand_quats(rng, (40,))
    # Partners from 1 to 179 degrees away, half of them with the sign that points the long way.
    angle = np.radians(np.linspace(1.0, 179.0, 40))
    b = quat.mul(a, quat.from_angle_axis(angle, rng.normal(size=(40, 3))))
    b = np.where((np.arange(40) % 2 == 0)[:, None], -b, b)
    ts = np.array([0.0, 0.1, 0.25, 0.5, 0.75, 0.9, 1.0])
    for k in range(40):
        ref = Slerp([0.0, 1.0], to_scipy(np.stack([a[k], b[k]])))(ts).as_quat()
        got = quat.slerp(np.broadcast_to(a[k], (len(ts), 4)), np.broadcast_to(b[k], (len(ts), 4)), ts[:, None])
        same_rotation(got, np.concatenate([ref[:, 3:], ref[:, :3]], axis=-1), atol=1e-10)
    # Nearly equal rotations take the nlerp fallback: still on the arc.
    tiny = quat.mul(a, quat.from_angle_axis(np.full(40, 1e-9), rng.normal(size=(40, 3))))
    same_rotation(quat.slerp(a, -tiny, 0.5), a, atol=1e-12)


def test_lerp_nlerp_and_align():
    rng = np.random.default_rng(8)
    a, b = rand_quats(rng, (10,)), rand_quats(rng, (10,))
    np.testing.assert_allclose(quat.lerp(a, b, 0.25), 0.75 * a + 0.25 * b)
    np.testing.assert_allclose(quat.nlerp(a, -b, 0.3), quat.nlerp(a, b, 0.3))  # sign-blind
    far = np.where(quat.dot(a, b)[:, None] < 0, b, -b)  # every partner in the other hemisphere
    np.testing.assert_allclose(quat.align(far, a), -far)
    np.testing.assert_allclose(quat.align(-far, a), -far)


def test_unroll_two_frames_and_leaves_its_input():
    q = quat.normalize(np.array([[1.0, 0.2, 0.0, 0.0], [-1.0, -0.1, 0.0, 0.0]]))
    before = q.copy()
    u = quat.unroll(q)
    np.testing.assert_allclose(u[1], -q[1])
    np.testing.assert_array_equal(q, before)


def test_angle_axis_values_and_unnormalised_axes():
    q = quat.from_angle_axis(np.array([0.5, 2.0]), np.array([[0.0, 0.0, 3.0], [0.0, -2.0, 0.0]]))
    np.testing.assert_allclose(q, [[np.cos(0.25), 0, 0, np.sin(0.25)], [np.cos(1.0), 0, -np.sin(1.0), 0]], atol=1e-12)
    angle, axis = quat.to_angle_axis(q)
    np.testing.assert_allclose(angle, [0.5, 2.0], atol=1e-12)
    np.testing.assert_allclose(axis, [[0, 0, 1], [0, -1, 0]], atol=1e-12)
    # Batched over more than one axis, as the IK and the rig step call it.
    rng = np.random.default_rng(9)
    qs = rand_quats(rng, (3, 5))
    ang, ax = quat.to_angle_axis(qs)
    np.testing.assert_allclose(np.linalg.norm(ax, axis=-1), 1.0, atol=1e-12)
    same_rotation(quat.from_angle_axis(ang, ax), qs)


def test_conversions_batched_over_several_axes():
    rng = np.random.default_rng(10)
    q = rand_quats(rng, (3, 4, 5))
    np.testing.assert_allclose(quat.mul(quat.conj(q), q), quat.eye((3, 4, 5)), atol=1e-12)
    same_rotation(quat.from_matrix(quat.to_matrix(q)), q)
    for order in ORDERS:
        same_rotation(quat.from_euler(quat.to_euler(q, order), order), q, atol=1e-12)


def test_between_opposite_directions():
    for v in ([1.0, 0, 0], [0, 0, 2.0], [0.3, -0.4, 0.5]):
        v0 = np.array(v)
        r = quat.between(v0, -v0)
        np.testing.assert_allclose(quat.mul_vec(r, v0), -v0, atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(r), 1.0, atol=1e-12)


@pytest.mark.parametrize("order", ["XYZX", "", "XW"])
def test_from_euler_refuses_four_letters_and_others(order):
    with pytest.raises(ValueError, match="bad Euler order"):
        quat.from_euler(np.zeros(max(len(order), 1)), order)


@pytest.fixture
def compiled() -> Iterator[None]:
    from dmin.motion import jit

    if not jit.enable():
        pytest.skip("numba is not installed (the jit extra)")
    yield


def _special_quats() -> np.ndarray:
    """Random rotations, both signs, and the corners: gimbal lock both ways, half turns, identity."""
    rng = np.random.default_rng(11)
    q = quat.normalize(rng.normal(size=(3000, 4)))
    corners = np.array([[30.0, 90.0, 10.0], [30.0, -90.0, 5.0], [0.0, 0.0, 0.0], [180.0, 0.0, 0.0], [-180.0, 90.0, 0.0],
                        [45.0, 89.99999, 3.0], [180.0, 180.0, 180.0], [90.0, 0.0, -180.0], [0.0, -90.0, 0.0]])  # fmt: skip
    return np.concatenate([q, -q[:200], np.eye(4), -np.eye(4), quat.from_euler(corners, "ZXY"), quat.from_euler(corners, "XYZ")])


@pytest.mark.parametrize("order", ["ZXY", "XYZ", "YZX", "ZYX", "YXZ", "XZY", "zxy"])
def test_compiled_to_euler_is_scipys(order: str, compiled: None, monkeypatch: pytest.MonkeyPatch) -> None:
    """motion.fast_euler.to_euler gives scipy's angles: its ranges, +180 kept, its choice at
    gimbal lock (the last angle zero)."""
    from dmin.motion import jit

    q = _special_quats()
    got = quat.to_euler(q, order)
    monkeypatch.setattr(jit, "ENABLED", False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        want = quat.to_euler(q, order)
    np.testing.assert_allclose(got, want, atol=1e-9)
    assert quat.to_euler(q[:3], "ZXZ").shape == (3, 3)  # a repeated axis: the numpy path


@pytest.mark.parametrize("order", ["ZXY", "XYZ", "YZX", "ZYX", "YXZ", "XZY", "zxy", "ZXZ", "XYX", "YZY", "XZX", "YXY", "ZYZ"])
def test_to_euler_is_scipys(order: str) -> None:
    """The numpy to_euler (the service's: scipy is a test dependency only) gives
    Rotation.as_euler's angles to rounding, gimbal lock, half turns and +180 included."""
    q = _special_quats()
    q = np.concatenate([q, quat.from_euler(np.array([[30.0, 0.0, 10.0], [30.0, 180.0, 10.0], [0.0, 90.0, 0.0]]), order)])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # scipy warns at gimbal lock
        want = to_scipy(q).as_euler(order.upper(), degrees=True)
    np.testing.assert_allclose(quat.to_euler(q, order), want, atol=1e-10)
    np.testing.assert_allclose(quat.to_euler(q, order, degrees=False), np.radians(want), atol=1e-12)
    # any length, as scipy (modulo 360: at +-180 the rounding of 2.5 q may pick the other end)
    np.testing.assert_allclose((quat.to_euler(2.5 * q, order) - want + 180.0) % 360.0 - 180.0, 0.0, atol=1e-10)


@pytest.mark.parametrize("order", ["ZX", "ZXYZ", "ZZX", "XYY", "ABC"])
def test_to_euler_refuses_other_orders(order: str) -> None:
    with pytest.raises(ValueError, match="bad Euler order"):
        quat.to_euler(np.array([1.0, 0.0, 0.0, 0.0]), order)


@pytest.mark.parametrize("order", ["ZXY", "XY", "Z", "ZXZ", "yxz"])
def test_compiled_from_euler_is_numpys(order: str, compiled: None, monkeypatch: pytest.MonkeyPatch) -> None:
    from dmin.motion import jit

    rng = np.random.default_rng(12)
    angles = rng.uniform(-400.0, 400.0, size=(4, 50, len(order)))
    angles[0, :3] = 90.0
    got = quat.from_euler(angles, order)
    monkeypatch.setattr(jit, "ENABLED", False)
    want = quat.from_euler(angles, order)
    assert got.shape == (4, 50, 4)
    np.testing.assert_allclose(got, want, atol=1e-15)
