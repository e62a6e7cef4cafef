"""Cyclic coordinate descent (CCD) inverse kinematics, vectorised over frames and batches.

Python loops run over iterations and chain joints only; every step acts on all frames (and any
leading batch axes, and several parallel chains such as both legs) at once.

Effectors and joints. ``targets`` names effector joints of the chain. Each chain joint works for
the *nearest effector below it*: with chain (upper leg, lower leg, foot, toes) and targets on the
foot and the toes, the upper and lower leg bring the foot to its target, then the foot turns the
toes toward theirs. A joint below an effector cannot move that effector, so the effectors are
solved one after the other from the chain root outward, each by CCD sweeps over its own joints
(from the effector's parent back to the first): the same fixed point as a two-effector CCD, but
later effectors never undo earlier ones. A target on the chain root itself cannot be reached by
rotations and is only reported.

Steps. A ball joint turns by the shortest arc that points the joint -> effector direction at the
target (``between``, computed in world space and converted to the local frame through the
parent's world rotation). A joint listed in ``hinges`` (a knee) turns only about its bend axis:
the normal of the plane of the bone into it and the bone out of it, in its parent's frame, taken
from the input pose per frame and blended with the clip's mean near the straight pose, where the
plane is ill-defined (the mean is per batch entry: entries never influence each other). Its bend
stays within [min(input, 0), max(input, ``max_bend``)], so the knee never flips backwards through
the straight pose nor twists out of its plane (which a shortest-arc step on a knee does). When the hinge's parent is solved in the same sweep (the hip,
right after the knee) the hinge takes a *reach* step instead of the plain CCD one: it bends so
that the effector's distance from the parent joint equals the target's, and the parent's aiming
step then lands on the target. Plain CCD on a nearly straight knee with a nearer target aims the
shin past the target and creeps for tens of iterations (stalls outright with the bend limit);
with the reach step a hip-knee pair is solved in one sweep, which is what makes the per-request
budget. Chains whose sweep is exact (a lone ball joint, or ball parent + reach hinge, at full
weight) run one sweep; others iterate until ``tolerance`` or until no frame improves.

Units are those of ``lpos`` (centimetres for the Bandai data); tolerances are in those units.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from dmin.ik import fast_ccd
from dmin.motion import jit, quat, rotmat
from dmin.motion.fk_levels import fk_matrices
from dmin.motion.kinematics import subset_parents, with_ancestors

Array = np.ndarray

MAX_BEND = np.radians(170.0)
"""Largest hinge bend (radians) the solver produces: short of folding the shin onto the thigh."""

_HINGE_PRIOR = np.sin(np.radians(10.0))
"""Weight of the mean bend axis against the per-frame one (whose length is sin(bend)): below a
bend of about 10 degrees the mean axis dominates, so a nearly straight knee keeps bending in the
plane the rest of the clip bends in."""

_STALL = 0.01
"""An effector stops iterating once no frame improved by more than this fraction of the
tolerance in a sweep (an unreachable target converges to the stretched pose and stalls)."""

TOLERANCE = 1e-4
"""The default tolerance as a fraction of the chain's length (the sum of its bones): the same
solve whatever the units of ``lpos``."""


def ccd(
    lrot: Array,
    lpos: Array,
    parents: Array | Sequence[int],
    chain: Sequence[int] | Sequence[Sequence[int]],
    targets: Mapping[int, Array],
    iterations: int = 10,
    tolerance: float | Array | None = None,
    weights: Sequence[float] | None = None,
    hinges: Sequence[int] = (),
    max_bend: float = MAX_BEND,
) -> tuple[Array, dict]:
    """Rotate the joints of ``chain`` so that its effectors reach ``targets``.

    lrot: (..., F, J, 4) local rotations (w, x, y, z); lpos: (..., F, J, 3) local positions
        (broadcastable to lrot's shape, e.g. (J, 3) offsets).
    parents: (J,) parent indices, parents before children.
    chain: joint indices from the chain root to its end, each the parent of the next, e.g.
        [UpperLeg, LowerLeg, Foot, Toes]; or a list of such chains of equal length with targets
        at the same positions (e.g. both legs), solved together.
    targets: {joint: (..., F, 3) world target} on joints of the chain(s); broadcast against
        lrot's leading axes.
    iterations: at most this many CCD sweeps per effector.
    tolerance: an effector is done when its error in every frame, batch entry and chain is
        below this (lpos units): a number, or one per batch entry (lrot's axes before F); None:
        :data:`TOLERANCE` times each batch entry's chain length (its mean over frames and
        chains), so that the solve does not depend on the units.
    weights: per chain position (len(chain) values in [0, 1]), the fraction of each CCD step the
        joint takes (stiffness); None: 1 everywhere.
    hinges: chain joints (not a chain root or end) to solve as hinges, e.g. the knees.
    max_bend: largest hinge bend, radians.

    Returns (lrot_new (..., F, J, 4), info). Only the rotations of chain joints that move an
    effector change; the new quaternions keep the hemisphere of the input ones, so sign
    continuity over frames survives. info: ``iterations`` (the most sweeps any effector used),
    ``iterations_per_effector`` {joint: sweeps}, and ``mean_before``, ``max_before``,
    ``mean_after``, ``max_after``: {effector joint: distance to its target}, over frames and
    batch; ``error``: {effector joint: (..., F) distances after the solve}.
    """
    lrot = np.asarray(lrot, dtype=np.float64)
    parents = np.asarray(parents, dtype=np.int64)
    lead = lrot.shape[:-2]  # (..., F)
    lpos = np.broadcast_to(np.asarray(lpos, dtype=np.float64), lrot.shape[:-1] + (3,))
    chains = np.atleast_2d(np.asarray(chain, dtype=np.int64))
    n_chains, n_slots = chains.shape
    _check_chains(chains, parents, lrot.shape[-2])

    slot_of = {int(j): s for c in chains for s, j in enumerate(c)}
    unknown = [int(j) for j in targets if int(j) not in slot_of]
    if unknown:
        raise ValueError(f"targets on joints outside the chain: {unknown}")
    eff_slots = sorted({slot_of[int(j)] for j in targets})
    for s in eff_slots:
        missing = [int(j) for j in chains[:, s] if int(j) not in targets]
        if missing:
            raise ValueError(f"parallel chains need targets at the same positions; missing {missing}")
    tgt = {
        s: np.broadcast_to(
            np.stack([np.asarray(targets[int(j)], dtype=np.float64) for j in chains[:, s]], axis=-2),
            lead + (n_chains, 3),
        )
        for s in eff_slots
    }
    w = np.ones(n_slots) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (n_slots,) or np.any(w < 0.0) or np.any(w > 1.0):
        raise ValueError(f"weights must be {n_slots} values in [0, 1], one per chain position")
    hinge_slots = set()
    for h in hinges:
        if int(h) not in slot_of or not 0 < slot_of[int(h)] < n_slots - 1:
            raise ValueError(f"hinge {h} must be a chain joint other than a chain root or end")
        hinge_slots.add(slot_of[int(h)])

    chain_offs = lpos[..., chains.ravel(), :].reshape(lead + (n_chains, n_slots, 3))
    if tolerance is None:
        bones = chain_offs[..., 1:, :]  # the bones inside the chains: each slot's offset but the root's
        tolerance = TOLERANCE * np.sqrt(np.sum(bones * bones, axis=-1)).sum(-1).mean(axis=(-2, -1))
    tol = np.asarray(tolerance, dtype=np.float64)
    tol = tol.reshape(tol.shape + (1, 1))  # against (..., F, C) errors
    if jit.ENABLED:
        return _compiled(lrot, lpos, parents, chains, tgt, eff_slots, w, hinge_slots, iterations, tol, max_bend)

    # Chain state as matrices, per chain position (slot): local rotation L and offset offs, world
    # rotation G and position P, each (..., F, C, 3, 3) or (..., F, C, 3). The parents of the
    # chain roots give the base frame. One quaternion -> matrix conversion for every joint used.
    base_g, base_p = _bases(lrot, lpos, parents, chains)
    # Chain-major: slots are views, no gathers.
    chain_mats = rotmat.from_quat(lrot[..., chains.ravel(), :]).reshape(lead + (n_chains, n_slots, 3, 3))
    L = [chain_mats[..., s, :, :] for s in range(n_slots)]
    offs = [chain_offs[..., s, :] for s in range(n_slots)]
    G: list[Array] = [base_g] * n_slots
    P: list[Array] = [base_p] * n_slots

    def parent_g(s: int) -> Array:
        return G[s - 1] if s else base_g

    def update(first: int, last: int, last_rotation: bool = True) -> None:
        # Forward kinematics of slots first..last from their (up to date) parents. Within a
        # sweep only the effector's position matters, not its rotation: one matmul saved a step.
        for k in range(first, last + 1):
            pg, pp = (G[k - 1], P[k - 1]) if k else (base_g, base_p)
            P[k] = pp + rotmat.apply(pg, offs[k])
            if k < last or last_rotation:
                G[k] = pg @ L[k]

    def errors(s: int) -> Array:
        return rotmat.norm(P[s] - tgt[s])  # (..., F, C)

    hinge = {s: _Hinge.setup(L[s], offs[s], offs[s + 1]) for s in sorted(hinge_slots)}
    update(0, n_slots - 1)
    err_before = {s: errors(s) for s in eff_slots}
    used: dict[int, int] = {}
    changed: list[int] = []
    first = 0
    for e in eff_slots:
        joints = list(range(first, e))[::-1]  # from the effector's parent back to the first
        exact = all(w[s] == 1.0 for s in joints) and (
            (len(joints) == 1 and joints[0] not in hinge)
            or (len(joints) == 2 and joints[0] in hinge and joints[1] not in hinge)
        )
        used[e] = 0
        err = errors(e)
        for _ in range(iterations if joints else 0):
            if np.all(err < tol):
                break
            for s in joints:
                if s in hinge:
                    # The reach step needs the hinge's parent to aim after it, in this sweep.
                    hinge[s].step(s, e, L, G, P, tgt[e], w[s], max_bend, parent_g(s), reach=s > first)
                else:
                    r = rotmat.between(P[e] - P[s], tgt[e] - P[s], None if w[s] == 1.0 else float(w[s]))
                    G[s] = r @ G[s]
                    L[s] = rotmat.t(parent_g(s)) @ G[s]
                update(s + 1, e, last_rotation=False)
            used[e] += 1
            if exact:
                break
            new = errors(e)
            stalled = bool(np.all(err - new < _STALL * tol))
            err = new
            if stalled:
                break
        if used[e]:
            changed += joints  # joints of an effector already within tolerance keep their input
            G[e] = parent_g(e) @ L[e]
            if e + 1 < n_slots:
                update(e + 1, n_slots - 1)  # the slots below the effector follow it
        first = e

    out = lrot.copy()
    changed = sorted(set(changed))
    if changed:
        idx = chains[:, changed].T.ravel()  # slot-major, matching the stack below
        new_q = rotmat.to_quat(np.concatenate([L[s] for s in changed], axis=-3))
        out[..., idx, :] = quat.align(new_q, lrot[..., idx, :])

    info = _info(chains, eff_slots, err_before, {s: errors(s) for s in eff_slots}, used)
    return out, info


def _compiled(
    lrot: Array,
    lpos: Array,
    parents: Array,
    chains: Array,
    tgt: dict[int, Array],
    eff_slots: list[int],
    w: Array,
    hinge_slots: set[int],
    iterations: int,
    tol: Array,
    max_bend: float,
) -> tuple[Array, dict]:
    """:func:`ccd` from its checked arguments in :func:`dmin.ik.fast_ccd.solve`: the frames
    flattened over the batch axes, the result and ``info`` as the numpy loop gives them."""
    lead = lrot.shape[:-2]
    n_chains, n_slots = chains.shape
    n, nj = int(np.prod(lead)), lrot.shape[-2]
    bases, need = _base_joints(parents, chains)
    col = {j: k for k, j in enumerate(need)}
    targets = np.zeros((n, n_chains, n_slots, 3))
    for s in eff_slots:
        targets[:, :, s] = tgt[s].reshape(n, n_chains, 3)
    is_hinge = np.zeros(n_slots, dtype=np.bool_)
    is_hinge[sorted(hinge_slots)] = True
    q = jit.arg(lrot.reshape(n, nj, 4))
    out = q.copy()
    err0, err1 = np.empty((n, n_chains, len(eff_slots))), np.empty((n, n_chains, len(eff_slots)))
    used = np.zeros(len(eff_slots), dtype=np.int64)
    fast_ccd.solve(
        q, jit.arg(lpos.reshape(n, nj, 3)), lead[-1] if lead else 1, np.asarray(need, dtype=np.int64),
        np.array([col.get(int(parents[j]), -1) for j in need], dtype=np.int64),
        np.array([col.get(b, -1) for b in bases], dtype=np.int64), chains, targets, np.asarray(eff_slots, dtype=np.int64),
        np.asarray(w, dtype=np.float64), is_hinge, float(_HINGE_PRIOR), jit.arg(np.broadcast_to(tol[..., 0], lead).reshape(n)),
        int(iterations), float(max_bend), _STALL, out, err0, err1, used,
    )  # fmt: skip
    shape = lead + (n_chains,)
    before = {s: err0[:, :, i].reshape(shape) for i, s in enumerate(eff_slots)}
    after = {s: err1[:, :, i].reshape(shape) for i, s in enumerate(eff_slots)}
    info = _info(chains, eff_slots, before, after, {s: int(used[i]) for i, s in enumerate(eff_slots)})
    return out.reshape(lrot.shape), info


def _check_chains(chains: Array, parents: Array, num_joints: int) -> None:
    if len(parents) != num_joints:
        raise ValueError(f"parents has {len(parents)} joints, lrot {num_joints}")
    if chains.ndim != 2 or chains.shape[1] == 0:
        raise ValueError("chain must be a non-empty list of joint indices (or a list of such lists)")
    flat = chains.ravel().tolist()  # python ints: cheaper than numpy scalars in these loops
    if min(flat) < 0 or max(flat) >= num_joints:
        raise ValueError("chain joint index out of range")
    if len(set(flat)) != len(flat):
        raise ValueError("chains must not share joints")
    par = parents.tolist()
    for c in chains.tolist():
        for a, b in zip(c[:-1], c[1:], strict=True):
            if par[b] != a:
                raise ValueError(f"joint {b} is not a child of {a}: a chain must follow the hierarchy")


def _base_joints(parents: Array, chains: Array) -> tuple[list[int], list[int]]:
    """The parent of each chain root (-1: the chain starts at a root), and those joints with
    their ancestors (parents first): what the chains' base frames need."""
    bases = [int(parents[r]) for r in chains[:, 0]]
    need = with_ancestors(parents, [b for b in bases if b >= 0])
    if set(need) & set(chains.ravel().tolist()):
        # A chain inside another's base would need the base re-evaluated as that chain moves.
        raise ValueError("parallel chains must not hang off one another")
    return bases, need


def _bases(lrot: Array, lpos: Array, parents: Array, chains: Array) -> tuple[Array, Array]:
    """World rotation (..., F, C, 3, 3) and position (..., F, C, 3) of each chain root's parent,
    through its ancestors only (:func:`dmin.motion.fk_levels.fk_matrices`); the identity at the
    origin for a chain rooted at the skeleton root. lrot (..., F, J, 4), lpos (..., F, J, 3)."""
    shape = lrot.shape[:-2] + (len(chains),)
    bases, need = _base_joints(parents, chains)
    col = {j: k for k, j in enumerate(need)}
    if need:
        gm, gp = fk_matrices(lrot[..., need, :], lpos[..., need, :], subset_parents(parents, need))
    if len(set(bases)) == 1 and bases[0] >= 0:  # both legs hang off the hips: share one frame
        g, p = gm[..., col[bases[0]], :, :], gp[..., col[bases[0]], :]
        return np.broadcast_to(g[..., None, :, :], shape + (3, 3)), np.broadcast_to(p[..., None, :], shape + (3,))
    gs, ps = [], []
    for b in bases:
        if b < 0:
            gs.append(np.broadcast_to(rotmat.EYE, shape[:-1] + (3, 3)))
            ps.append(np.zeros(shape[:-1] + (3,)))
        else:
            gs.append(gm[..., col[b], :, :])
            ps.append(gp[..., col[b], :])
    return np.stack(gs, axis=-3), np.stack(ps, axis=-2)


@dataclass
class _Hinge:
    """A hinge slot's solve state, all in the hinge's parent frame: the bend axis a, the bone k
    into the hinge (its offset), [k]x, a . k (..., F, C, 3 / 3x3 / -), and the current bend
    angle (..., F, C); K and K2 = [a]x and [a]x^2 for the Rodrigues steps."""

    axis: Array
    into: Array
    into_skew: Array
    into_a: Array
    k: Array
    k2: Array
    bend: Array

    @classmethod
    def setup(cls, lk: Array, o_in: Array, o_out: Array) -> _Hinge:
        """lk: the hinge's local rotation matrices; o_in: its offset (the bone into it, in the
        parent frame); o_out: its child's offset (the bone out of it, in its own frame)."""
        into = o_in / np.maximum(rotmat.norm(o_in), 1e-9)[..., None]
        out = rotmat.apply(lk, o_out)
        out = out / np.maximum(rotmat.norm(out), 1e-9)[..., None]
        c = rotmat.apply(rotmat.skew(into), out)  # per-frame bend axis, length sin(bend)
        # Mean axis of each clip (batch entry) and chain, over its frames only: batch entries
        # must not influence each other.
        mean = c.sum(axis=-3, keepdims=True)  # (..., 1, C, 3)
        n = rotmat.norm(mean)[..., None]
        if np.any(n <= 1e-6):
            # A chain straight in every frame has no bend plane at all: take one orthogonal to
            # the incoming bone so that the solve still runs (the plane is then arbitrary).
            first_in = into[..., :1, :, :]
            fallback = np.cross(first_in, np.array([0.0, 0.0, 1.0]))
            weak = rotmat.norm(fallback)[..., None] < 1e-6
            fallback = np.where(weak, np.cross(first_in, np.array([1.0, 0.0, 0.0])), fallback)
            fallback = fallback / rotmat.norm(fallback)[..., None]
            mean = np.where(n > 1e-6, mean / np.maximum(n, 1e-12), fallback)
        else:
            mean = mean / n
        # Orient each frame's axis with the mean one: a slightly hyperextended frame then reads
        # as a small negative bend about the common axis, not a positive one about a flipped axis.
        sign = np.sign(rotmat.dot(c, mean))[..., None]
        axis = sign * c + _HINGE_PRIOR * mean  # at least _HINGE_PRIOR long
        axis = axis / rotmat.norm(axis)[..., None]
        ks = rotmat.skew(o_in)
        k = rotmat.skew(axis)
        hinge = cls(
            axis=axis,
            into=o_in,
            into_skew=ks,
            into_a=rotmat.dot(o_in, axis),
            k=k,
            k2=axis[..., :, None] * axis[..., None, :] - rotmat.EYE,
            bend=np.zeros(axis.shape[:-1]),
        )
        hinge.bend = hinge.angle_from_into(out)
        return hinge

    def angle_from_into(self, v: Array) -> Array:
        """Signed angle (..., F, C) from the incoming bone to v (parent frame) about the axis,
        measured in the plane orthogonal to it."""
        a = self.axis
        cross = rotmat.apply(self.into_skew, v)
        flat = rotmat.dot(self.into, v) - self.into_a * rotmat.dot(a, v)
        return np.arctan2(rotmat.dot(a, cross), flat)

    def step(
        self,
        s: int,
        e: int,
        L: list[Array],
        G: list[Array],
        P: list[Array],
        target: Array,
        weight: float,
        max_bend: float,
        pg: Array,
        reach: bool,
    ) -> None:
        """One step of hinge slot s for effector slot e (see the module docstring): updates
        L[s], G[s] and the bend; pg is the parent's world rotation."""
        a = self.axis
        u = rotmat.apply_t(pg, P[e] - P[s])  # effector from the hinge, parent frame
        ua = rotmat.dot(u, a)
        if reach:
            k, ka = self.into, self.into_a  # the parent joint -> hinge bone
            kk, uu = rotmat.dot(k, k), rotmat.dot(u, u)
            d = target - P[s - 1]
            # |k + R(phi) u|^2 = |k|^2 + |u|^2 + 2 ka ua + 2 |k_perp| |u_perp| cos(angle(k, R u)):
            # solve for the angle that makes it |target - parent|^2.
            scale = 2.0 * np.sqrt(np.maximum(kk - ka * ka, 0.0) * np.maximum(uu - ua * ua, 0.0))
            cos = (rotmat.dot(d, d) - kk - uu - 2.0 * ka * ua) / np.maximum(scale, 1e-12)
            want = np.arccos(np.clip(cos, -1.0, 1.0))  # on the positive (natural) bend side
            step = want - self.angle_from_into(u)
        else:
            v = rotmat.apply_t(pg, target - P[s])
            cross = rotmat.apply(rotmat.skew(u), v)
            step = np.arctan2(rotmat.dot(a, cross), rotmat.dot(u, v) - ua * rotmat.dot(v, a))
        if weight != 1.0:
            step = step * weight
        b0 = self.bend
        self.bend = np.clip(b0 + step, np.minimum(b0, 0.0), np.maximum(b0, max_bend))
        phi = (self.bend - b0)[..., None, None]
        r = rotmat.EYE + np.sin(phi) * self.k + (1.0 - np.cos(phi)) * self.k2
        L[s] = r @ L[s]
        G[s] = pg @ L[s]


def _info(chains: Array, eff_slots: list[int], before: dict, after: dict, used: dict) -> dict:
    info: dict = {"iterations": max(used.values(), default=0), "iterations_per_effector": {}, "error": {}}
    joints = [int(j) for s in eff_slots for j in chains[:, s]]  # slot-major, as stacked below
    for key, errs in (("before", before), ("after", after)):
        # One reduction over frames and batch for all effectors: (..., F, C) per slot -> (S C,).
        flat = np.stack([errs[s] for s in eff_slots], axis=-2).reshape(-1, len(joints))
        means = flat.mean(axis=0).tolist() if len(flat) else [0.0] * len(joints)
        maxes = flat.max(axis=0).tolist() if len(flat) else [0.0] * len(joints)
        info[f"mean_{key}"] = dict(zip(joints, means, strict=True))
        info[f"max_{key}"] = dict(zip(joints, maxes, strict=True))
    for s in eff_slots:
        for c, j in enumerate(chains[:, s]):
            info["iterations_per_effector"][int(j)] = used[s]
            info["error"][int(j)] = after[s][..., c]
    return info
