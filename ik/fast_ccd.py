"""The CCD sweeps as one compiled loop: a speed trick for :func:`dmin.ik.ccd.ccd`.

The leg solve of a request is a few sweeps over two chains of four joints on a few dozen
frames. In numpy each step of a sweep is a dozen calls on arrays of that size, and the calls,
not the arithmetic, are the cost. Here :func:`solve` runs the same sweeps per frame and chain on
scalars; the stopping rules stay global (an effector stops when every frame, chain and batch
entry is within tolerance, or when no frame improved by a fraction of it), so the iteration
counts are those of the numpy loop. ``ccd`` prepares the chain state (matrices, the hinges'
axes, the tolerances) and reads the result back in numpy as before; :func:`dmin.motion.jit.enable`
compiles these functions with numba, and ``ccd`` calls :func:`solve` only then. Tested against
the numpy loop to float precision (tests/test_ik.py).

Matrices act on column vectors (:mod:`dmin.motion.rotmat`). Arrays are frames first, flattened
over the batch axes: ``N`` frames, ``C`` parallel chains, ``S`` chain positions (slots).
"""

from __future__ import annotations

import math

import numpy as np

Array = np.ndarray

_EPS = 1e-12  # rotmat's


def _matmul(a, b, out):  # type: ignore[no-untyped-def]
    """out = a @ b for 3x3 arrays (out must not be a or b)."""
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]


def _matmul_t(a, b, out):  # type: ignore[no-untyped-def]
    """out = a^T @ b for 3x3 arrays (out must not be a or b)."""
    for i in range(3):
        for j in range(3):
            out[i, j] = a[0, i] * b[0, j] + a[1, i] * b[1, j] + a[2, i] * b[2, j]


def _apply(m, v, out):  # type: ignore[no-untyped-def]
    for i in range(3):
        out[i] = m[i, 0] * v[0] + m[i, 1] * v[1] + m[i, 2] * v[2]


def _apply_t(m, v, out):  # type: ignore[no-untyped-def]
    for i in range(3):
        out[i] = m[0, i] * v[0] + m[1, i] * v[1] + m[2, i] * v[2]


def _dot(a, b):  # type: ignore[no-untyped-def]
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b, out):  # type: ignore[no-untyped-def]
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


def _axis_angle(axis, angle, out):  # type: ignore[no-untyped-def]
    """Rodrigues: out = cos I + sin [axis]x + (1 - cos) axis axis^T."""
    s, c = math.sin(angle), math.cos(angle)
    x, y, z = axis[0], axis[1], axis[2]
    out[0, 0] = c + (1.0 - c) * x * x
    out[0, 1] = -s * z + (1.0 - c) * x * y
    out[0, 2] = s * y + (1.0 - c) * x * z
    out[1, 0] = s * z + (1.0 - c) * y * x
    out[1, 1] = c + (1.0 - c) * y * y
    out[1, 2] = -s * x + (1.0 - c) * y * z
    out[2, 0] = -s * y + (1.0 - c) * z * x
    out[2, 1] = s * x + (1.0 - c) * z * y
    out[2, 2] = c + (1.0 - c) * z * z


def _between(u, v, weight, tmp, out):  # type: ignore[no-untyped-def]
    """:func:`dmin.motion.rotmat.between` of one pair (weight < 0: all the way); tmp (4, 3)."""
    nu, nv = math.sqrt(_dot(u, u)), math.sqrt(_dot(v, v))
    ok = nu > _EPS and nv > _EPS
    a, b, c = tmp[0], tmp[1], tmp[2]
    for i in range(3):
        a[i] = u[i] / nu if ok else u[i]
        b[i] = v[i] / nv if ok else v[i]
    _cross(a, b, c)  # sin(angle) * axis
    d = _dot(a, b) if ok else 1.0
    sin = math.sqrt(_dot(c, c))
    if d < -1.0 + 1e-12:  # opposite: any axis orthogonal to u
        o = tmp[3]
        o[0], o[1], o[2] = 0.0, a[2], -a[1]  # u x e_x
        if math.sqrt(_dot(o, o)) < 1e-6:
            o[0], o[1], o[2] = -a[2], 0.0, a[0]  # u x e_y
        n = math.sqrt(_dot(o, o))
        for i in range(3):
            o[i] /= n
        _axis_angle(o, math.pi * (1.0 if weight < 0.0 else weight), out)
        return
    if weight < 0.0:
        f = 1.0 / (1.0 + d)
        out[0, 0] = d + c[0] * c[0] * f
        out[0, 1] = -c[2] + c[0] * c[1] * f
        out[0, 2] = c[1] + c[0] * c[2] * f
        out[1, 0] = c[2] + c[1] * c[0] * f
        out[1, 1] = d + c[1] * c[1] * f
        out[1, 2] = -c[0] + c[1] * c[2] * f
        out[2, 0] = -c[1] + c[2] * c[0] * f
        out[2, 1] = c[0] + c[2] * c[1] * f
        out[2, 2] = d + c[2] * c[2] * f
        return
    m = max(sin, _EPS)
    for i in range(3):
        c[i] /= m
    _axis_angle(c, math.atan2(sin, d) * weight, out)


def _update(L, offs, G, P, bg, bp, first, last, last_rotation, n, c, v):  # type: ignore[no-untyped-def]
    """Forward kinematics of slots first..last of chain c in frame n from their parents."""
    for k in range(first, last + 1):
        pg = G[n, c, k - 1] if k > 0 else bg[n, c]
        pp = P[n, c, k - 1] if k > 0 else bp[n, c]
        _apply(pg, offs[n, c, k], v)
        for i in range(3):
            P[n, c, k, i] = pp[i] + v[i]
        if k < last or last_rotation:
            _matmul(pg, L[n, c, k], G[n, c, k])


def _error(P, tgt, n, c, s):  # type: ignore[no-untyped-def]
    x, y, z = P[n, c, s, 0] - tgt[n, c, s, 0], P[n, c, s, 1] - tgt[n, c, s, 1], P[n, c, s, 2] - tgt[n, c, s, 2]
    return math.sqrt(x * x + y * y + z * z)


def _angle_from_into(into, into_a, axis, v, tmp):  # type: ignore[no-untyped-def]
    """The hinge's signed angle from its incoming bone to v (parent frame) about the axis."""
    _cross(into, v, tmp)
    flat = _dot(into, v) - into_a * _dot(axis, v)
    return math.atan2(_dot(axis, tmp), flat)


def _sweeps(L, offs, bg, bp, tgt, eff, weight, hinge, axis, into_a, kmat, k2mat, bend, tol, iterations, max_bend, stall, G, P, used):  # type: ignore[no-untyped-def]
    """The sweeps of every effector, from the chain state set up by :func:`solve` (G, P: the
    world frames of the slots, up to date); returns a mask (S,) of the slots that moved."""
    N, C, S = L.shape[0], L.shape[1], L.shape[2]
    v = np.empty(3)
    u = np.empty(3)
    w3 = np.empty(3)
    tmp = np.empty((4, 3))
    r = np.empty((3, 3))
    m = np.empty((3, 3))
    err = np.empty((N, C))
    changed = np.zeros(S, dtype=np.bool_)
    first = 0
    for ei in range(len(eff)):
        e = eff[ei]
        nj = e - first  # joints e - 1 down to first
        full = True
        for s in range(first, e):
            full = full and weight[s] == 1.0
        exact = full and ((nj == 1 and not hinge[e - 1]) or (nj == 2 and hinge[e - 1] and not hinge[e - 2]))
        used[ei] = 0
        for n in range(N):
            for c in range(C):
                err[n, c] = _error(P, tgt, n, c, e)
        for _ in range(iterations if nj > 0 else 0):
            done = True
            for n in range(N):
                for c in range(C):
                    done = done and err[n, c] < tol[n]
            if done:
                break
            for n in range(N):
                for c in range(C):
                    for s in range(e - 1, first - 1, -1):
                        pg = G[n, c, s - 1] if s > 0 else bg[n, c]
                        if hinge[s]:
                            a = axis[n, c, s]
                            for i in range(3):
                                v[i] = P[n, c, e, i] - P[n, c, s, i]
                            _apply_t(pg, v, u)  # effector from the hinge, parent frame
                            ua = _dot(u, a)
                            if s > first:  # reach: the parent aims after it in this sweep
                                k = offs[n, c, s]
                                ka = into_a[n, c, s]
                                kk, uu = _dot(k, k), _dot(u, u)
                                for i in range(3):
                                    w3[i] = tgt[n, c, e, i] - P[n, c, s - 1, i]
                                scale = 2.0 * math.sqrt(max(kk - ka * ka, 0.0) * max(uu - ua * ua, 0.0))
                                cos = (_dot(w3, w3) - kk - uu - 2.0 * ka * ua) / max(scale, 1e-12)
                                want = math.acos(min(max(cos, -1.0), 1.0))
                                step = want - _angle_from_into(k, ka, a, u, tmp[0])
                            else:
                                for i in range(3):
                                    w3[i] = tgt[n, c, e, i] - P[n, c, s, i]
                                _apply_t(pg, w3, v)
                                _cross(u, v, tmp[0])
                                step = math.atan2(_dot(a, tmp[0]), _dot(u, v) - ua * _dot(v, a))
                            if weight[s] != 1.0:
                                step = step * weight[s]
                            b0 = bend[n, c, s]
                            b1 = min(max(b0 + step, min(b0, 0.0)), max(b0, max_bend))
                            bend[n, c, s] = b1
                            phi = b1 - b0
                            sp, cp = math.sin(phi), 1.0 - math.cos(phi)
                            km, k2 = kmat[n, c, s], k2mat[n, c, s]
                            for i in range(3):
                                for j in range(3):
                                    r[i, j] = (1.0 if i == j else 0.0) + sp * km[i, j] + cp * k2[i, j]
                            _matmul(r, L[n, c, s], m)
                            L[n, c, s] = m
                            _matmul(pg, L[n, c, s], G[n, c, s])
                        else:
                            for i in range(3):
                                u[i] = P[n, c, e, i] - P[n, c, s, i]
                                v[i] = tgt[n, c, e, i] - P[n, c, s, i]
                            _between(u, v, -1.0 if weight[s] == 1.0 else weight[s], tmp, r)
                            _matmul(r, G[n, c, s], m)
                            G[n, c, s] = m
                            _matmul_t(pg, G[n, c, s], L[n, c, s])
                        _update(L, offs, G, P, bg, bp, s + 1, e, False, n, c, v)
            used[ei] += 1
            if exact:
                break
            stalled = True
            for n in range(N):
                for c in range(C):
                    new = _error(P, tgt, n, c, e)
                    stalled = stalled and err[n, c] - new < stall * tol[n]
                    err[n, c] = new
            if stalled:
                break
        if used[ei]:
            for s in range(first, e):
                changed[s] = True
            for n in range(N):
                for c in range(C):
                    pg = G[n, c, e - 1] if e > 0 else bg[n, c]
                    _matmul(pg, L[n, c, e], G[n, c, e])
                    if e + 1 < S:
                        _update(L, offs, G, P, bg, bp, e + 1, S - 1, True, n, c, v)
        first = e
    return changed


def _from_quat(q, out):  # type: ignore[no-untyped-def]
    """The rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    out[0, 0] = w * w + x * x - y * y - z * z
    out[0, 1] = 2.0 * (x * y - w * z)
    out[0, 2] = 2.0 * (x * z + w * y)
    out[1, 0] = 2.0 * (x * y + w * z)
    out[1, 1] = w * w - x * x + y * y - z * z
    out[1, 2] = 2.0 * (y * z - w * x)
    out[2, 0] = 2.0 * (x * z - w * y)
    out[2, 1] = 2.0 * (y * z + w * x)
    out[2, 2] = w * w - x * x - y * y + z * z


def _to_quat(m, ref, out):  # type: ignore[no-untyped-def]
    """:func:`dmin.motion.rotmat.to_quat` of one matrix (Shepperd: the form of the largest
    component), then into the hemisphere of ref (:func:`dmin.motion.quat.align`)."""
    d0 = 1.0 + m[0, 0] + m[1, 1] + m[2, 2]
    d1 = 1.0 + m[0, 0] - m[1, 1] - m[2, 2]
    d2 = 1.0 - m[0, 0] + m[1, 1] - m[2, 2]
    d3 = 1.0 - m[0, 0] - m[1, 1] + m[2, 2]
    if d0 >= d1 and d0 >= d2 and d0 >= d3:
        a, b, c, d = d0, m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]
    elif d1 >= d2 and d1 >= d3:
        a, b, c, d = m[2, 1] - m[1, 2], d1, m[0, 1] + m[1, 0], m[0, 2] + m[2, 0]
    elif d2 >= d3:
        a, b, c, d = m[0, 2] - m[2, 0], m[0, 1] + m[1, 0], d2, m[1, 2] + m[2, 1]
    else:
        a, b, c, d = m[1, 0] - m[0, 1], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1], d3
    n = max(math.sqrt(a * a + b * b + c * c + d * d), 1e-300)  # no ZeroDivisionError on a degenerate matrix
    if a < 0.0:
        n = -n
    a, b, c, d = a / n, b / n, c / n, d / n
    if a * ref[0] + b * ref[1] + c * ref[2] + d * ref[3] < 0.0:
        a, b, c, d = -a, -b, -c, -d
    out[0], out[1], out[2], out[3] = a, b, c, d


def solve(lrot, lpos, frames, need, need_parent, base_col, chains, tgt, eff, weight, hinge, prior, tol, iterations, max_bend, stall, out, err0, err1, used):  # type: ignore[no-untyped-def]
    """:func:`dmin.ik.ccd.ccd` from its checked arguments, writing the new rotations into out.

    lrot (N, J, 4), lpos (N, J, 3): N frames, ``frames`` per batch entry (a hinge's mean axis is
    taken over its entry's frames); need (K,): the chain roots' parents and their ancestors,
    parents first, need_parent (K,) the position of each one's parent in need (-1: a root),
    base_col (C,) the position of each chain root's parent in need (-1: the chain starts at a
    root); chains (C, S); tgt (N, C, S, 3) (effector slots only); eff (E,) effector slots,
    ascending; weight (S,); hinge (S,) bool; prior: ``ccd._HINGE_PRIOR``; tol (N,); out
    (N, J, 4), a copy of lrot; err0, err1 (N, C, E): the effectors' errors before and after;
    used (E,): the sweeps each effector took."""
    N, C, S, K = lrot.shape[0], chains.shape[0], chains.shape[1], need.shape[0]
    L = np.empty((N, C, S, 3, 3))
    offs = np.empty((N, C, S, 3))
    bg = np.empty((N, C, 3, 3))
    bp = np.zeros((N, C, 3))
    G = np.empty((N, C, S, 3, 3))
    P = np.empty((N, C, S, 3))
    gw = np.empty((K, 3, 3))
    pw = np.empty((K, 3))
    m = np.empty((3, 3))
    v = np.empty(3)
    for n in range(N):
        for k in range(K):  # the bases' forward kinematics, through their ancestors only
            j, pk = need[k], need_parent[k]
            _from_quat(lrot[n, j], m)
            if pk < 0:
                gw[k] = m
                pw[k] = lpos[n, j]
            else:
                _matmul(gw[pk], m, gw[k])
                _apply(gw[pk], lpos[n, j], v)
                for i in range(3):
                    pw[k, i] = pw[pk, i] + v[i]
        for c in range(C):
            if base_col[c] < 0:
                bg[n, c] = np.eye(3)
            else:
                bg[n, c] = gw[base_col[c]]
                bp[n, c] = pw[base_col[c]]
            for s in range(S):
                _from_quat(lrot[n, chains[c, s]], L[n, c, s])
                offs[n, c, s] = lpos[n, chains[c, s]]
            _update(L, offs, G, P, bg, bp, 0, S - 1, True, n, c, v)
    axis = np.zeros((N, C, S, 3))
    into_a = np.zeros((N, C, S))
    kmat = np.zeros((N, C, S, 3, 3))
    k2mat = np.zeros((N, C, S, 3, 3))
    bend = np.zeros((N, C, S))
    setup_hinges(L, offs, frames, hinge, prior, axis, into_a, kmat, k2mat, bend)
    for n in range(N):
        for c in range(C):
            for i in range(len(eff)):
                err0[n, c, i] = _error(P, tgt, n, c, eff[i])
    changed = _sweeps(L, offs, bg, bp, tgt, eff, weight, hinge, axis, into_a, kmat, k2mat, bend, tol, iterations, max_bend, stall, G, P, used)
    for n in range(N):
        for c in range(C):
            for i in range(len(eff)):
                err1[n, c, i] = _error(P, tgt, n, c, eff[i])
            for s in range(S):
                if changed[s]:
                    j = chains[c, s]
                    _to_quat(L[n, c, s], lrot[n, j], out[n, j])


def setup_hinges(L, offs, frames, hinge, prior, axis, into_a, kmat, k2mat, bend):  # type: ignore[no-untyped-def]
    """``ccd._Hinge.setup`` for every hinge slot: the bend axis of each frame (the plane of the
    bones into and out of the hinge) oriented with, and blended toward, the mean of its batch
    entry's frames; its cross-product matrices and the bend angle. Shapes as in :func:`solve`."""
    N, C, S = L.shape[0], L.shape[1], L.shape[2]
    cr = np.empty((N, 3))
    outs = np.empty((N, 3))  # the bone out of the hinge, unit, per frame
    into = np.empty(3)
    out = np.empty(3)
    mean = np.empty(3)
    tmp = np.empty(3)
    for s in range(S):
        if not hinge[s]:
            continue
        for c in range(C):
            for b0 in range(0, N, frames):
                for n in range(b0, b0 + frames):
                    o = offs[n, c, s]
                    ni = max(math.sqrt(_dot(o, o)), 1e-9)
                    for i in range(3):
                        into[i] = o[i] / ni
                    _apply(L[n, c, s], offs[n, c, s + 1], out)
                    no = max(math.sqrt(_dot(out, out)), 1e-9)
                    for i in range(3):
                        out[i] /= no
                    _cross(into, out, tmp)  # the frame's bend axis, length sin(bend)
                    cr[n] = tmp
                    outs[n] = out
                mean[:] = 0.0
                for n in range(b0, b0 + frames):
                    for i in range(3):
                        mean[i] += cr[n, i]
                nm = math.sqrt(_dot(mean, mean))
                if nm <= 1e-6:  # straight in every frame: a plane orthogonal to the first bone
                    o = offs[b0, c, s]
                    ni = max(math.sqrt(_dot(o, o)), 1e-9)
                    for i in range(3):
                        into[i] = o[i] / ni
                    mean[0], mean[1], mean[2] = into[1], -into[0], 0.0  # into x e_z
                    if math.sqrt(_dot(mean, mean)) < 1e-6:
                        mean[0], mean[1], mean[2] = 0.0, into[2], -into[1]  # into x e_x
                    nm = math.sqrt(_dot(mean, mean))
                nm = max(nm, 1e-300)  # a zero-length bone: no axis, and no ZeroDivisionError
                for i in range(3):
                    mean[i] /= nm
                for n in range(b0, b0 + frames):
                    d = _dot(cr[n], mean)
                    sign = 1.0 if d > 0.0 else (-1.0 if d < 0.0 else 0.0)
                    for i in range(3):
                        tmp[i] = sign * cr[n, i] + prior * mean[i]
                    na = max(math.sqrt(_dot(tmp, tmp)), 1e-300)
                    a = axis[n, c, s]
                    for i in range(3):
                        a[i] = tmp[i] / na
                    o = offs[n, c, s]
                    into_a[n, c, s] = _dot(o, a)
                    km, k2 = kmat[n, c, s], k2mat[n, c, s]
                    km[0, 0], km[0, 1], km[0, 2] = 0.0, -a[2], a[1]
                    km[1, 0], km[1, 1], km[1, 2] = a[2], 0.0, -a[0]
                    km[2, 0], km[2, 1], km[2, 2] = -a[1], a[0], 0.0
                    for i in range(3):
                        for j in range(3):
                            k2[i, j] = a[i] * a[j] - (1.0 if i == j else 0.0)
                    bend[n, c, s] = _angle_from_into(o, into_a[n, c, s], a, outs[n], tmp)


JIT = ("_matmul", "_matmul_t", "_apply", "_apply_t", "_dot", "_cross", "_axis_angle", "_between", "_update", "_error",
       "_angle_from_into", "_sweeps", "_from_quat", "_to_quat", "setup_hinges", "solve")  # fmt: skip


def warm() -> None:
    """Call the kernel once on a tiny chain (compiling or loading it), so that no request pays for it."""
    q = np.zeros((2, 4, 4))
    q[..., 0] = 1.0
    p = np.zeros((2, 4, 3))
    p[:, 1:, 1] = -1.0
    i64 = np.int64
    solve(q, p, 2, np.array([0], dtype=i64), np.array([-1], dtype=i64), np.array([0], dtype=i64), np.array([[1, 2, 3]], dtype=i64),
          np.ones((2, 1, 3, 3)), np.array([2], dtype=i64), np.ones(3), np.array([False, True, False]), 0.1, np.full(2, 1e-4), 2,
          3.0, 0.01, q.copy(), np.zeros((2, 1, 1)), np.zeros((2, 1, 1)), np.zeros(1, dtype=i64))  # fmt: skip
