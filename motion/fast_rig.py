"""Compiled kernels for the rig step: a speed trick for :mod:`dmin.motion.rig` and the FK, key
interpolation and resampling it uses (:mod:`~dmin.motion.fk_levels`, :mod:`~dmin.motion.interp`,
:mod:`~dmin.motion.resample`).

A request on a foreign rig fits the transfer on one key frame and moves a few dozen frames of a
few dozen joints through it, both ways. In numpy that is hundreds of calls on arrays of a few
dozen quaternions, where the per-call overhead is the whole cost. Here each step is one loop over
frames and joints on scalars: :func:`fit_pose` (one frame) runs as plain Python, faster than the
numpy version already; :func:`dmin.motion.jit.enable` compiles every function with numba when
it is installed (the ``jit`` extra), and the callers then use the multi-frame kernels too. The
plain numpy functions stay the reference: every kernel is tested against them to float
precision (tests/test_fast_rig.py).

Quaternions are (w, x, y, z) as in :mod:`dmin.motion.quat`; inside the kernels they are tuples
of four floats, vectors tuples of three. Arrays have frames first; ``parents`` arrays list
every parent before its children.
"""

from __future__ import annotations

import numpy as np

Array = np.ndarray

_EPS = 1e-8  # quat's eps


# --------------------------------------------------------------------------- scalar helpers
def _mul(a, b):  # type: ignore[no-untyped-def]
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _conj(q):  # type: ignore[no-untyped-def]
    return (q[0], -q[1], -q[2], -q[3])


def _cross(a, b):  # type: ignore[no-untyped-def]
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot3(a, b):  # type: ignore[no-untyped-def]
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _sub3(a, b):  # type: ignore[no-untyped-def]
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _add3(a, b):  # type: ignore[no-untyped-def]
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def _scale3(a, s):  # type: ignore[no-untyped-def]
    return (a[0] * s, a[1] * s, a[2] * s)


def _norm3(a):  # type: ignore[no-untyped-def]
    return np.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


def _rot(q, v):  # type: ignore[no-untyped-def]
    """quat.mul_vec: v rotated by unit q."""
    u = (q[1], q[2], q[3])
    t = _scale3(_cross(u, v), 2.0)
    return _add3(_add3(v, _scale3(t, q[0])), _cross(u, t))


def _normalize(q, eps):  # type: ignore[no-untyped-def]
    n = max(np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]), eps)
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def _positive(q):  # type: ignore[no-untyped-def]
    """w >= 0, as rotmat.to_quat returns them."""
    if q[0] < 0.0:
        return (-q[0], -q[1], -q[2], -q[3])
    return q


def _get4(a, i, j):  # type: ignore[no-untyped-def]
    return (a[i, j, 0], a[i, j, 1], a[i, j, 2], a[i, j, 3])


def _get3(a, i, j):  # type: ignore[no-untyped-def]
    return (a[i, j, 0], a[i, j, 1], a[i, j, 2])


def _set4(a, i, j, q):  # type: ignore[no-untyped-def]
    a[i, j, 0], a[i, j, 1], a[i, j, 2], a[i, j, 3] = q[0], q[1], q[2], q[3]


def _set3(a, i, j, v):  # type: ignore[no-untyped-def]
    a[i, j, 0], a[i, j, 1], a[i, j, 2] = v[0], v[1], v[2]


def _put4(a, i, q):  # type: ignore[no-untyped-def]
    a[i, 0], a[i, 1], a[i, 2], a[i, 3] = q[0], q[1], q[2], q[3]


def _row4(a, i):  # type: ignore[no-untyped-def]
    return (a[i, 0], a[i, 1], a[i, 2], a[i, 3])


def _row3(a, i):  # type: ignore[no-untyped-def]
    return (a[i, 0], a[i, 1], a[i, 2])


def _between(v0, v1):  # type: ignore[no-untyped-def]
    """quat.between: the shortest rotation taking direction v0 onto v1."""
    v0 = _scale3(v0, 1.0 / max(_norm3(v0), _EPS))
    v1 = _scale3(v1, 1.0 / max(_norm3(v1), _EPS))
    c = _cross(v0, v1)
    w = 1.0 + _dot3(v0, v1)
    if w < _EPS:  # opposite vectors: any axis orthogonal to v0
        o = _cross(v0, (1.0, 0.0, 0.0))
        if _norm3(o) < 1e-3:
            o = _cross(v0, (0.0, 1.0, 0.0))
        return _normalize((0.0, o[0], o[1], o[2]), _EPS)
    return _normalize((w, c[0], c[1], c[2]), _EPS)


def _angle_axis(angle, axis):  # type: ignore[no-untyped-def]
    """quat.from_angle_axis."""
    a = _scale3(axis, 1.0 / max(_norm3(axis), _EPS))
    s = np.sin(angle / 2.0)
    return (np.cos(angle / 2.0), s * a[0], s * a[1], s * a[2])


def _arc(a, b):  # type: ignore[no-untyped-def]
    """The arc of quat.slerp from unit a to unit b: b in a's hemisphere, the angle, its sine."""
    d = a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]
    if d < 0.0:
        b = (-b[0], -b[1], -b[2], -b[3])
        d = -d
    omega = np.arccos(min(max(d, -1.0), 1.0))
    return b, omega, np.sin(omega)


def _along(a, b, omega, s, t):  # type: ignore[no-untyped-def]
    """The point at t of the arc (:func:`_arc`) from a to b; nlerp where it is too short."""
    if s < 1e-6:
        wa, wb = 1.0 - t, t
    else:
        wa, wb = np.sin((1.0 - t) * omega) / s, np.sin(t * omega) / s
    return _normalize((wa * a[0] + wb * b[0], wa * a[1] + wb * b[1], wa * a[2] + wb * b[2], wa * a[3] + wb * b[3]), _EPS)


def _slerp(a, b, t):  # type: ignore[no-untyped-def]
    """quat.slerp of two unit quaternions at one t."""
    b, omega, s = _arc(a, b)
    return _along(a, b, omega, s, t)


# --------------------------------------------------------------------------- time
def resample(lrot, lpos, at):  # type: ignore[no-untyped-def]
    """:func:`dmin.motion.resample.resample`: lrot (F, J, 4), lpos (F, J, 3), at (K,) ->
    (K, J, 4), (K, J, 3)."""
    f, nj = lrot.shape[0], lrot.shape[1]
    k = at.shape[0]
    out_r = np.empty((k, nj, 4))
    out_p = np.empty((k, nj, 3))
    for i in range(k):
        x = min(max(at[i], 0.0), f - 1.0)
        lo = int(np.floor(x))
        hi = min(lo + 1, f - 1)
        t = x - lo
        for j in range(nj):
            if t == 0.0:
                _set4(out_r, i, j, _get4(lrot, lo, j))
                _set3(out_p, i, j, _get3(lpos, lo, j))
            else:
                _set4(out_r, i, j, _slerp(_get4(lrot, lo, j), _get4(lrot, hi, j), t))
                p0, p1 = _get3(lpos, lo, j), _get3(lpos, hi, j)
                _set3(out_p, i, j, _add3(_scale3(p0, 1.0 - t), _scale3(p1, t)))
    return out_r, out_p


def interpolate_keys(r0, p0, r1, p1, u):  # type: ignore[no-untyped-def]
    """:func:`dmin.motion.interp.interpolate_keys` of (J, 4), (J, 3) keys at u (F,) ->
    (F, J, 4), (F, J, 3)."""
    nj, f = r0.shape[0], u.shape[0]
    out_r = np.empty((f, nj, 4))
    out_p = np.empty((f, nj, 3))
    for j in range(nj):
        a, b = _row4(r0, j), _row4(r1, j)
        pa, pb = _row3(p0, j), _row3(p1, j)
        b, omega, s = _arc(a, b)  # once per joint
        for i in range(f):
            t = u[i]
            _set4(out_r, i, j, _along(a, b, omega, s, t))
            _set3(out_p, i, j, (pa[0] * (1.0 - t) + pb[0] * t, pa[1] * (1.0 - t) + pb[1] * t, pa[2] * (1.0 - t) + pb[2] * t))
    return out_r, out_p


# --------------------------------------------------------------------------- kinematics
def fk(lrot, lpos, parents):  # type: ignore[no-untyped-def]
    """:func:`dmin.motion.fk_levels.fk`: lrot (N, J, 4), lpos (N, J, 3) -> grot (N, J, 4)
    (unit, w >= 0), gpos (N, J, 3)."""
    n, nj = lrot.shape[0], lrot.shape[1]
    grot = np.empty((n, nj, 4))
    gpos = np.empty((n, nj, 3))
    for i in range(n):
        for j in range(nj):
            p = parents[j]
            q = _get4(lrot, i, j)
            if p < 0:
                _set4(grot, i, j, q)
                _set3(gpos, i, j, _get3(lpos, i, j))
            else:
                g = _get4(grot, i, p)
                _set3(gpos, i, j, _add3(_rot(g, _get3(lpos, i, j)), _get3(gpos, i, p)))
                _set4(grot, i, j, _mul(g, q))
        for j in range(nj):
            _set4(grot, i, j, _positive(_normalize(_get4(grot, i, j), 1e-300)))
    return grot, gpos


# --------------------------------------------------------------------------- the fit
def _first(points, cstart, cend, cand_d, cand_i0, cand_i1, cand_thr, short):  # type: ignore[no-untyped-def]
    """The first candidate bone in [cstart, cend) longer than its threshold: (model joint, vector)."""
    for c in range(cstart, cend):
        v = _sub3(_row3(points, cand_i1[c]), _row3(points, cand_i0[c]))
        if _norm3(v) > cand_thr[c] * short:
            return cand_d[c], v
    return -1, (0.0, 0.0, 0.0)


def _two_vector(a1, b1, a2, b2):  # type: ignore[no-untyped-def]
    """rig._two_vector."""
    r1 = _between(a1, b1)
    n = _scale3(b1, 1.0 / max(_norm3(b1), 1e-12))
    x = _rot(r1, a2)
    x = _sub3(x, _scale3(n, _dot3(x, n)))
    y = _sub3(b2, _scale3(n, _dot3(b2, n)))
    if _norm3(x) < 1e-9 or _norm3(y) < 1e-9:
        return r1
    angle = np.arctan2(_dot3(_cross(x, y), n), _dot3(x, y))
    return _mul(_angle_axis(angle, n), r1)


def _bend_twist(g, axis, a, b):  # type: ignore[no-untyped-def]
    """rig._bend_twist of one joint."""
    axis = _scale3(axis, 1.0 / _norm3(axis))
    a2 = _rot(g, a)
    x = _sub3(a2, _scale3(axis, _dot3(a2, axis)))
    y = _sub3(b, _scale3(axis, _dot3(b, axis)))
    bent = _norm3(x) >= 0.2 * _norm3(a2) and _norm3(y) >= 0.2 * _norm3(b)
    angle = np.arctan2(_dot3(_cross(x, y), axis), _dot3(x, y)) if bent else 0.0
    return _mul(_angle_axis(angle, axis), g)


def fit_pose(points, short, parents, neutral, bones, n_grot, kind, cstart, cand_d, cand_i0, cand_i1, cand_thr,
             bend_d, bend_i0, bend_i1, pstart, pair_i, pair_d, dflt_i, dflt_d):  # type: ignore[no-untyped-def]  # fmt: skip
    """rig._fit_pose run from a :class:`FitProgram` (its arrays, in order) on ``points``
    (P, 3): the key frame's role positions and End Sites in the Y-up world. -> (Jm, 4)."""
    jm = parents.shape[0]
    gm = np.empty((jm, 4))
    for m in range(jm):
        p = parents[m]
        if p < 0:
            _put4(gm, m, _row4(neutral, m))
            continue
        default = _mul(_row4(gm, p), _row4(neutral, m))
        g = default
        if kind[m] == 2:  # a swing toward the next joint of the chain
            d, v = _first(points, cstart[m], cstart[m + 1], cand_d, cand_i0, cand_i1, cand_thr, short)
            if d >= 0:
                a = (bones[m, d, 0], bones[m, d, 1], bones[m, d, 2])
                g = _mul(_between(_rot(default, a), v), default)
                if bend_d[m] >= 0:
                    ta = (bones[m, bend_d[m], 0], bones[m, bend_d[m], 1], bones[m, bend_d[m], 2])
                    tb = _sub3(_row3(points, bend_i1[m]), _row3(points, bend_i0[m]))
                    g = _bend_twist(g, v, ta, tb)
        elif kind[m] == 1:  # the hips or the chest
            up_d, up_v = _first(points, cstart[m], cstart[m + 1], cand_d, cand_i0, cand_i1, cand_thr, short)
            e0, e1, j0, j1 = dflt_i[m, 0], dflt_i[m, 1], dflt_d[m, 0], dflt_d[m, 1]
            for c in range(pstart[m], pstart[m + 1]):
                if _norm3(_sub3(_row3(points, pair_i[c, 0]), _row3(points, pair_i[c, 1]))) > short:
                    e0, e1, j0, j1 = pair_i[c, 0], pair_i[c, 1], pair_d[c, 0], pair_d[c, 1]
                    break
            if e0 >= 0:
                a1 = _sub3((bones[m, j0, 0], bones[m, j0, 1], bones[m, j0, 2]), (bones[m, j1, 0], bones[m, j1, 1], bones[m, j1, 2]))
                b1 = _sub3(_row3(points, e0), _row3(points, e1))
                if up_d >= 0:
                    g = _two_vector(a1, b1, (bones[m, up_d, 0], bones[m, up_d, 1], bones[m, up_d, 2]), up_v)
                else:
                    y = (0.0, 1.0, 0.0)
                    g = _two_vector(a1, b1, _rot(_conj(_row4(n_grot, m)), y), y)
            elif up_d >= 0:
                a = (bones[m, up_d, 0], bones[m, up_d, 1], bones[m, up_d, 2])
                g = _mul(_between(_rot(default, a), up_v), default)
        _put4(gm, m, _normalize(g, _EPS))
    return gm


# --------------------------------------------------------------------------- the transfer
def to_model(lrot, lpos, sub, up, offset, mcol, mparents, neutral, moffsets, root, above, hips_col, scale, floor):  # type: ignore[no-untyped-def]
    """Retarget.kept_to_model: kept clip frames lrot (N, K, 4), lpos (N, K, 3) -> the model's
    lrot (N, Jm, 4) (unit), lpos (N, Jm, 3). mcol (Jm,): the kept column of each model joint
    or -1; above (Jm,) bool: the model's joints above its root."""
    grot_c, gpos_c = fk(lrot, lpos, sub)
    n, jm = lrot.shape[0], mparents.shape[0]
    out_r = np.empty((n, jm, 4))
    out_p = np.empty((n, jm, 3))
    grot = np.empty((jm, 4))
    u = (up[0], up[1], up[2], up[3])
    lift = (0.0, 0.0, 0.0)
    for m in range(jm):
        if above[m]:
            lift = _add3(lift, _row3(moffsets, m))
    for i in range(n):
        for m in range(jm):
            c, p = mcol[m], mparents[m]
            if c >= 0:
                g = _mul(_mul(u, _get4(grot_c, i, c)), _row4(offset, m))
            elif p >= 0:
                g = _mul(_row4(grot, p), _row4(neutral, m))
            else:
                g = (1.0, 0.0, 0.0, 0.0)
            _put4(grot, m, g)
        for m in range(jm):
            p = mparents[m]
            g = _row4(grot, m)
            q = g if p < 0 else _mul(_conj(_row4(grot, p)), g)
            _set4(out_r, i, m, (1.0, 0.0, 0.0, 0.0) if above[m] else _normalize(q, _EPS))
            _set3(out_p, i, m, _row3(moffsets, m))
        hips = _scale3(_rot(u, _get3(gpos_c, i, hips_col)), scale)
        _set3(out_p, i, root, _sub3((hips[0], hips[1] + floor, hips[2]), lift))
    return out_r, out_p


def to_clip(lrot, lpos, mparents, k0r, k0p, k1r, k1p, u, plays, sub, up, offset, mroot, floor, scale, chain, carrier, carrier_parent):  # type: ignore[no-untyped-def]
    """Retarget.to_clip_kept: model frames lrot (F, Jm, 4), lpos (F, Jm, 3) -> the kept clip
    joints' lrot (F, K, 4) (unit, w >= 0), lpos (F, K, 3). plays (K,): the model joint each kept
    joint plays or -1; chain: kept columns from the root down to the hips; carrier: the kept
    column whose position channels carry the hips, carrier_parent its parent's or -1."""
    mg, mp = fk(lrot, lpos, mparents)
    local, out_p = interpolate_keys(k0r, k0p, k1r, k1p, u)
    f, nk = lrot.shape[0], sub.shape[0]
    g = np.empty((nk, 4))
    iu = _conj((up[0], up[1], up[2], up[3]))
    for i in range(f):
        for k in range(nk):
            m, p = plays[k], sub[k]
            if m >= 0:
                w = _mul(_mul(iu, _get4(mg, i, m)), _conj(_row4(offset, m)))
                _put4(g, k, w)
                if p >= 0:
                    _set4(local, i, k, _mul(_conj(_row4(g, p)), w))
                else:
                    _set4(local, i, k, w)
            elif p >= 0:
                _put4(g, k, _mul(_row4(g, p), _get4(local, i, k)))
            else:
                _put4(g, k, _get4(local, i, k))
        for k in range(nk):
            _set4(local, i, k, _positive(_normalize(_get4(local, i, k), 1e-300)))
        t = _get3(mp, i, mroot)
        t = _rot(iu, _scale3((t[0], t[1] - floor, t[2]), 1.0 / scale))
        at = _get3(out_p, i, chain[0])
        for c in range(1, chain.shape[0]):
            at = _add3(at, _rot(_row4(g, chain[c - 1]), _get3(out_p, i, chain[c])))
        delta = _sub3(t, at)
        if carrier_parent >= 0:
            delta = _rot(_conj(_row4(g, carrier_parent)), delta)
        _set3(out_p, i, carrier, _add3(_get3(out_p, i, carrier), delta))
    return local, out_p


# What dmin.motion.jit compiles.
JIT = ("_mul", "_conj", "_cross", "_dot3", "_sub3", "_add3", "_scale3", "_norm3", "_rot", "_normalize", "_positive",
       "_get4", "_get3", "_set4", "_set3", "_put4", "_row4", "_row3", "_between", "_angle_axis", "_arc", "_along", "_slerp", "_first",
       "_two_vector", "_bend_twist", "resample", "interpolate_keys", "fk", "fit_pose", "to_model", "to_clip")  # fmt: skip


def warm() -> None:
    """Call every kernel once on tiny inputs (compiling or loading it), so that no request pays for it."""
    q = np.zeros((2, 2, 4))
    q[..., 0] = 1.0
    v = np.zeros((2, 2, 3))
    par = np.array([-1, 0], dtype=np.int64)
    resample(q, v, np.array([0.0, 0.5]))
    interpolate_keys(q[0], v[0], q[1], v[1], np.array([0.5]))
    fk(q, v, par)
    i1 = np.zeros(1, dtype=np.int64)
    i2 = np.full((2, 2), -1, dtype=np.int64)
    z = np.zeros(2, dtype=np.int64)
    fit_pose(v[0], 0.1, par, q[0], np.zeros((2, 2, 3)), q[0], np.array([0, 2]), np.array([0, 0, 1]), i1, i1, i1,
             np.ones(1), np.full(2, -1), z, z, np.zeros(3, dtype=np.int64), np.zeros((1, 2), dtype=np.int64),
             np.zeros((1, 2), dtype=np.int64), i2, i2)  # fmt: skip
    to_model(q, v, par, q[0, 0], q[0], np.array([0, 1]), par, q[0], v[0], 0, np.zeros(2, dtype=np.bool_), 0, 1.0, 0.0)
    to_clip(q, v, par, q[0], v[0], q[1], v[1], np.array([0.0, 1.0]), np.array([0, 1]), par, q[0, 0], q[0], 0, 0.0, 1.0,
            np.array([0, 1]), 0, -1)  # fmt: skip
