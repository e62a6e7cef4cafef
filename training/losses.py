"""DMIN losses (paper section 3.2) plus torch forward kinematics.

Image-space losses work on the normalised image (every column z-scored), so that rotations and
positions weigh alike. Rows: ``gap`` (B, T) marks the frames to complete. Columns and joints:
``cols`` (B, D) and ``present`` (B, J) mark what a clip really has (:mod:`training.data`); a
term is the mean over the real ones only, so a joint that a rig mapping had to invent (toes of
a rig without toes) neither pulls the network toward its stand-in values nor dilutes the mean.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from dmin.training.boxfilter import box_mean
from torch import Tensor


@dataclass
class LossWeights:
    """Defaults are the paper's (mask 6, overlap 1, smooth 6, BPE 1, SSIM 6, grot 6, and the
    GAN terms 1e-4 / 1), read as: the adversarial term in the generator's objective weighs 1e-4,
    the discriminator's own loss 1. ``pos`` (world joint positions through FK, z-scored) is our
    addition: the benchmark's L2P measures exactly that, and the paper's losses only reach it
    indirectly."""

    mask: float = 6.0
    overlap: float = 1.0
    smooth: float = 6.0
    bpe: float = 1.0
    ssim: float = 6.0
    grot: float = 6.0
    adv: float = 1e-4
    disc: float = 1.0
    pos: float = 6.0
    overlap_frames: int = 3
    bpe_frames: int = 2


def qmul(a: Tensor, b: Tensor) -> Tensor:
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def qrot(q: Tensor, v: Tensor) -> Tensor:
    u = q[..., 1:]
    t = 2.0 * torch.cross(u, v, dim=-1)
    return v + q[..., :1] * t + torch.cross(u, t, dim=-1)


def quat_to_matrix(q: Tensor) -> Tensor:
    """(..., 4) unit quaternions (w, x, y, z) -> (..., 3, 3) rotation matrices."""
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)  # fmt: skip


def fk_image(img: Tensor, ref_lpos: Tensor, parents: list[int], root: int) -> tuple[Tensor, Tensor]:
    """World rotations (as matrices) and positions of a raw image.

    img (B, T, D), ref_lpos (B, J, 3) -> grot (B, T, J, 3, 3), gpos (B, T, J, 3). The root
    joint's world position is the image's root column; every other joint uses ref_lpos.
    Matrices rather than quaternions: one matmul per joint keeps the autograd graph small, and
    a matrix has no sign ambiguity for the global-rotation loss.
    """
    B, T, _ = img.shape
    J = len(parents)
    rot = quat_to_matrix(img[..., : 4 * J].reshape(B, T, J, 4))
    root_pos = img[..., 4 * J : 4 * J + 3]
    lpos = ref_lpos[:, None, :, :, None]  # (B, 1, J, 3, 1)
    grot: list[Tensor] = [rot[:, :, 0]]
    gpos: list[Tensor] = [root_pos if root == 0 else lpos[:, :, 0, :, 0].expand(B, T, 3)]
    for j in range(1, J):
        p = parents[j]
        grot.append(grot[p] @ rot[:, :, j])
        gpos.append(root_pos if j == root else (grot[p] @ lpos[:, :, j])[..., 0] + gpos[p])
    return torch.stack(grot, dim=2), torch.stack(gpos, dim=2)


def _rows_near(gap: Tensor, k: int, inside: bool) -> Tensor:
    """Rows within k of the gap boundary: inside the gap (BPE band) or outside it (overlap)."""
    dil = F.max_pool1d(gap[:, None], 2 * k + 1, stride=1, padding=k)[:, 0]
    if inside:
        ero = -F.max_pool1d(-gap[:, None], 2 * k + 1, stride=1, padding=k)[:, 0]
        return gap - ero
    return dil - gap


def _l1_rows(a: Tensor, b: Tensor, rows: Tensor, cols: Tensor | None = None) -> Tensor:
    """Mean |a - b| over the selected rows (B, T) and columns (B, D) (default all)."""
    if cols is None:
        w = rows[..., None]
        return ((a - b).abs() * w).sum() / (w.sum() * a.shape[-1]).clamp_min(1.0)
    w = rows[..., None] * cols[:, None, :]
    return ((a - b).abs() * w).sum() / w.sum().clamp_min(1.0)


def ssim_loss(
    a: Tensor, b: Tensor, rows: Tensor, window: int = 7, c1: float = 0.01, c2: float = 0.03, cols: Tensor | None = None
) -> Tensor:
    """1 - SSIM along time (box window per column) averaged over the selected rows and columns
    (B, D) (default all). a, b (B, T, D) normalised images; c1, c2 play SSIM's (K L)^2 for
    z-scored data."""
    x, y = a.transpose(1, 2), b.transpose(1, 2)  # (B, D, T)
    pool = lambda t: box_mean(t, window)  # noqa: E731
    mx, my = pool(x), pool(y)
    vx = pool(x * x) - mx * mx
    vy = pool(y * y) - my * my
    cxy = pool(x * y) - mx * my
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    if cols is None:
        w = rows[:, None, :]
        return 1.0 - (s * w).sum() / (w.sum() * s.shape[1]).clamp_min(1.0)
    wc = rows[:, None, :] * cols[:, :, None]
    return 1.0 - (s * wc).sum() / wc.sum().clamp_min(1.0)


def reconstruction_losses(
    out: Tensor,
    raw_z: Tensor,
    target: Tensor,
    target_z: Tensor,
    gap: Tensor,
    ref_lpos: Tensor,
    parents: list[int],
    root: int,
    pos_std: Tensor,
    w: LossWeights,
    present: Tensor | None = None,
    cols: Tensor | None = None,
) -> dict[str, Tensor]:
    """Every non-adversarial loss term (unweighted) in a dict; ``total`` is the weighted sum.

    out (B, T, D) composited raw output, raw_z (B, T, D) the network's normalised output before
    compositing, target/target_z the ground truth raw/normalised, pos_std (J, 3); present
    (B, J) and cols (B, D) the real joints and columns (both or neither; default all).
    """
    J = len(parents)
    terms: dict[str, Tensor] = {}
    out_z = torch.where(gap[..., None] > 0.5, raw_z, target_z)
    terms["mask"] = _l1_rows(out_z, target_z, gap, cols)
    terms["overlap"] = _l1_rows(raw_z, target_z, _rows_near(gap, w.overlap_frames, inside=False), cols)
    terms["bpe"] = _l1_rows(out_z, target_z, _rows_near(gap, w.bpe_frames, inside=True), cols)
    q = out[..., : 4 * J]
    # Frame-to-frame change of the quaternions over the gap and its two seams.
    seam = F.max_pool1d(gap[:, None], 3, stride=1, padding=1)[:, 0]
    if cols is None:
        dq = (q[:, 1:] - q[:, :-1]).abs().mean(-1)
    else:
        qc = cols[:, None, : 4 * J]
        dq = ((q[:, 1:] - q[:, :-1]).abs() * qc).sum(-1) / qc.sum(-1).clamp_min(1.0)
    rows = seam[:, 1:] * seam[:, :-1]
    terms["smooth"] = (dq * rows).sum() / rows.sum().clamp_min(1.0)
    terms["ssim"] = ssim_loss(out_z, target_z, gap, cols=cols)
    # FK of the gap rows alone: the terms below read no other row, and most of a batch's
    # canvas rows are context and padding. Each row is a batch item of one frame.
    B, T, D = out.shape
    flat = torch.nonzero(gap.reshape(-1)).squeeze(1)  # (N,) the gap rows of the flattened batch
    item = flat // T
    g_rows = gap.reshape(-1).index_select(0, flat)  # (N,)
    ref_rows = ref_lpos.index_select(0, item)  # (N, J, 3)
    grot_p, gpos_p = fk_image(out.reshape(B * T, D).index_select(0, flat)[:, None], ref_rows, parents, root)
    with torch.no_grad():
        grot_t, gpos_t = fk_image(target.reshape(B * T, D).index_select(0, flat)[:, None], ref_rows, parents, root)
    # (N, 1, J): gap rows x real joints
    gj = (g_rows[:, None] if present is None else g_rows[:, None] * present.index_select(0, item))[:, None].expand(-1, 1, J)
    terms["grot"] = ((grot_p - grot_t).abs() * gj[..., None, None]).sum() / (gj.sum() * 9).clamp_min(1.0)
    terms["pos"] = (((gpos_p - gpos_t) / pos_std).abs() * gj[..., None]).sum() / (gj.sum() * 3).clamp_min(1.0)
    terms["total"] = sum((getattr(w, k) * terms[k] for k in ("mask", "overlap", "bpe", "smooth", "ssim", "grot", "pos")), torch.zeros(()))
    return terms
