"""Transition-quality metrics (numpy), batched over windows.

Conventions: ``B`` windows, ``T`` frames, ``J`` joints. Global quaternions (B, T, J, 4) are in
(w, x, y, z); global positions (B, T, J, 3) in centimetres, Y up. Every metric returns
per-window values (or sums and counts), so that the benchmark can accumulate over batches and
get exactly the number a single batch over all windows would give.

- :func:`l2q`, :func:`l2p`: the LaFAN1 benchmark's L2Q / L2P (Harvey et al. 2020): per frame,
  the L2 norm over all joints' components of the difference, averaged over frames.
- :func:`npss_terms` / :func:`npss`: Normalised Power Spectrum Similarity (Gopalakrishnan et
  al. 2019) as the LaFAN1 reference computes it.
- :func:`foot_skate`: horizontal speed of foot joints while they are in contact height.
- :func:`seam_jump`: the velocity discontinuity where a transition meets its contexts;
  :func:`key_jump` the same at inner keys.
"""

from __future__ import annotations

import numpy as np
from dmin.motion import quat

Array = np.ndarray

_EPS = 1e-12


def sign_continuous(q: Array, axis: int = 1) -> Array:
    """Unroll quaternions along time: (B, T, J, 4) -> same, no q/-q jumps between frames."""
    return quat.unroll(q, axis=axis)


def align_tracks(pred: Array, gt: Array, axis: int = 1) -> Array:
    """Flip whole per-joint tracks of ``pred`` into ``gt``'s hemisphere.

    pred, gt (B, T, J, 4), both already sign-continuous along ``axis``. A track is flipped when
    the sum over time of dot(pred, gt) is negative, so a single frame near 90 degrees off cannot
    flip a track that agrees elsewhere; q and -q being the same rotation, a flipped track never
    changes the motion, only the metric's view of it.
    """
    d = np.sum(quat.dot(pred, gt), axis=axis, keepdims=True)
    return np.where(d[..., None] < 0.0, -pred, pred)


def prepare_quats(pred: Array, gt: Array, axis: int = 1) -> tuple[Array, Array]:
    """Sign-continuous gt and a sign-continuous pred aligned to it; (B, T, J, 4) each.

    Pass whole windows (contexts included) where possible: the contexts are shared, so the
    unrolled tracks start from the same hemisphere.
    """
    gt = sign_continuous(gt, axis)
    pred = align_tracks(sign_continuous(pred, axis), gt, axis)
    return pred, gt


def l2q(pred: Array, gt: Array) -> Array:
    """L2Q per window: pred, gt (B, T, J, 4) prepared (see :func:`prepare_quats`) -> (B,), the
    per-frame L2 norm over all J*4 components, averaged over the T frames."""
    d = (pred - gt).reshape(*pred.shape[:2], -1)
    return np.mean(np.linalg.norm(d, axis=-1), axis=1)


def zscore(gpos: Array, mean: Array, std: Array) -> Array:
    """Normalise positions (..., J, 3) per (joint, xyz) with mean, std (J, 3)."""
    return (gpos - mean) / np.maximum(std, 1e-6)


def l2p(pred: Array, gt: Array, mean: Array, std: Array) -> Array:
    """L2P per window: global positions pred, gt (B, T, J, 3) are z-scored with the training
    statistics mean, std (J, 3); -> (B,), the per-frame L2 norm over all J*3 normalised
    components, averaged over the T frames."""
    d = (zscore(pred, mean, std) - zscore(gt, mean, std)).reshape(*pred.shape[:2], -1)
    return np.mean(np.linalg.norm(d, axis=-1), axis=1)


def npss_terms(gt: Array, pred: Array) -> tuple[Array, Array]:
    """Per-feature NPSS terms: gt, pred (B, T, D) (time on axis 1) -> emd (B, D), weight (B, D).

    As the LaFAN1 reference does it: the power of the *real part* of the FFT along time, each
    feature's spectrum normalised to sum 1, cumulative sums over frequency, EMD = L1 distance
    between the cumulative spectra; the NPSS is the mean of EMD weighted by the ground truth's
    total power per feature (see :func:`npss`). A feature whose gt power is zero (e.g. a
    quaternion component that is exactly 0 over the whole transition) gets weight 0 and EMD 0,
    where the reference would produce NaN.
    """
    gt_p = np.square(np.real(np.fft.fft(gt, axis=1)))
    pr_p = np.square(np.real(np.fft.fft(pred, axis=1)))
    gt_tot = np.sum(gt_p, axis=1)
    pr_tot = np.sum(pr_p, axis=1)
    gt_cdf = np.cumsum(gt_p / np.maximum(gt_tot, _EPS)[:, None, :], axis=1)
    pr_cdf = np.cumsum(pr_p / np.maximum(pr_tot, _EPS)[:, None, :], axis=1)
    emd = np.sum(np.abs(pr_cdf - gt_cdf), axis=1)
    emd = np.where(gt_tot > _EPS, emd, 0.0)
    return emd, gt_tot


def npss(gt: Array, pred: Array) -> float:
    """NPSS of a batch: gt, pred (B, T, D) -> power-weighted mean EMD over all (window, feature)."""
    emd, w = npss_terms(gt, pred)
    return float(np.sum(emd * w) / max(float(np.sum(w)), _EPS))


def foot_skate(gpos: Array, feet: list[int], thresholds: Array, up: int = 1) -> tuple[Array, Array]:
    """Foot skate: horizontal speed of contact joints.

    gpos (B, T, J, 3) global positions; feet: joint indices (e.g. Foot_L, Toes_L, Foot_R,
    Toes_R); thresholds (len(feet),) contact heights in cm. A step t-1 -> t of joint k counts as
    a contact when the joint is below its threshold at both frames (a planted foot stays low; a
    foot lifting off does not skate). Returns (sum of horizontal speeds in cm/frame, number of
    contact steps), each (B,); the mean skate is sum / count over all windows.
    """
    p = gpos[:, :, feet, :]
    h = p[..., up]
    horiz = [i for i in range(3) if i != up]
    speed = np.linalg.norm(np.diff(p[..., horiz], axis=1), axis=-1)  # (B, T-1, K)
    low = h < np.asarray(thresholds)[None, None, :]
    contact = low[:, 1:] & low[:, :-1]
    return np.sum(speed * contact, axis=(1, 2)), np.sum(contact, axis=(1, 2)).astype(np.float64)


def key_jump(gpos: Array, frames: Array) -> Array:
    """Velocity discontinuity at inner keys, per window: |(g[k+1] - g[k]) - (g[k] - g[k-1])| at
    each key frame k (frames (K,) of the windows gpos (B, F, J, 3)), averaged over joints and
    keys, in cm/frame^2 (B,): the seam jump of a key, which has generated frames on both sides."""
    k = np.asarray(frames)
    a = (gpos[:, k + 1] - gpos[:, k]) - (gpos[:, k] - gpos[:, k - 1])  # (B, K, J, 3)
    return np.mean(np.linalg.norm(a, axis=-1), axis=(1, 2))


def seam_jump(gpos: Array, start: int, stop: int) -> Array:
    """Velocity discontinuity at both seams of a transition, per window.

    gpos (B, F, J, 3) whole windows; the generated frames are [start, stop), with at least two
    context frames on each side. At seam A (last context -> first generated) the jump is
    |(g[s] - g[s-1]) - (g[s-1] - g[s-2])|: the crossing velocity minus the velocity inside the
    before-context. At seam B (last generated -> first after) it is
    |(g[e+1] - g[e]) - (g[e] - g[e-1])|: the velocity inside the after-context minus the crossing
    velocity (the mirror image of seam A). Norms are averaged over joints, in cm/frame^2; returns
    the mean of both seams, (B,). Ground truth scores its natural acceleration there.
    """
    s, e = start, stop
    a = (gpos[:, s] - gpos[:, s - 1]) - (gpos[:, s - 1] - gpos[:, s - 2])
    b = (gpos[:, e + 1] - gpos[:, e]) - (gpos[:, e] - gpos[:, e - 1])
    ja = np.mean(np.linalg.norm(a, axis=-1), axis=-1)
    jb = np.mean(np.linalg.norm(b, axis=-1), axis=-1)
    return 0.5 * (ja + jb)
