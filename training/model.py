"""DMIN generator, PatchGAN discriminator and AIN, in torch.

The motion image (rows = frames, columns = the features of :mod:`motion.image`) is convolved
along time with every column as an input channel: a 2D convolution whose kernel spans the whole
feature axis. Column adjacency in the image is arbitrary (joint order), so sliding a small
kernel across it buys nothing but cost; within the service's CPU budget for a forward pass
(docs/benchmarks.md) this is what lets the hourglass be wide and deep enough to win.

Generator = encoder (conv + ResBlock) -> multi-scale hourglass (ResBlocks with Swish, residual
merges across scales) -> decoder, plus the AdaIN branch (three Conv-ReLU embeddings of the
motion before and after the gap, AdaIN(E1, E2), Conv-ReLU-nearest-upsampling decoder) whose
output is concatenated before the last layer. The graph first fills the gap between the known
rows (linearly, or on a Hermite curve that keeps their velocities: ``tangent_frames``), and the
network predicts a correction on top: known frames are copied through exactly and quaternions
are normalised.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from dmin.motion.image import AIN_CLASSES, CANVAS, CONTEXT
from torch import Tensor, nn


@dataclass
class GeneratorConfig:
    width: int = 115  # D, image columns
    num_joints: int = 22
    canvas: int = CANVAS
    # The shipped 1.1.0 widths (32/64/96/96/96): sized for the service's batch-1 forward-pass
    # target on one CPU core (docs/benchmarks.md, "Service speed").
    channels: int = 32  # hourglass width at full resolution
    levels: int = 4  # down-sampling steps (canvas must be divisible by 2**levels)
    growth: float = 2.0  # channel growth per level
    max_channels: int = 96
    blocks: int = 1  # ResBlocks per level and branch
    adain: bool = True
    adain_channels: int = 32
    swish: bool = True
    arch: str = "hourglass"  # or "unet"
    seam_frames: int = 5  # inference only: frames over which the seams are velocity-matched (0: off)
    # 2: the mask is (gap rows, known rows); 3: also the gap rows whose root position is given
    # (a root path). Known rows inside the gap are inner keys either way.
    mask_channels: int = 3
    # The base the network corrects: 0 the linear interpolation between the known rows (models
    # before 4.0); K > 0 a cubic Hermite whose end tangents are the known rows' own velocities,
    # their share of the gap scaled by min(1, K / span) so that a long gap does not carry a
    # velocity across it. Off the training data the network's correction is small and the base
    # is what a client gets: the linear one throws away the motion's velocity at both keys.
    tangent_frames: float = 0.0
    # With a Hermite base: a second output head, per row and column, that moves the fill
    # between the Hermite curve (0) and the linear interpolation (1), beyond either up to one
    # lift (-1 doubles the tangents' share). One tangent scale cannot serve every motion: fast
    # locomotion wants short tangents at long gaps, idle and dance long ones (docs/model-card.md,
    # 4.1.0); the network reads which from the context. Starts at 0: the plain Hermite base.
    base_gate: bool = False


@dataclass
class AINConfig:
    width: int = 115
    context: int = 2 * CONTEXT  # rows: the context before the gap, then after it
    channels: int = 64
    classes: tuple[int, ...] = AIN_CLASSES
    # The distance/speed estimate of the gap as an input beside the convolutions: the image
    # columns [points[0], points[1]) are world positions (the root, then the leg joints).
    # A network trained on ten contents learns their timings; this estimate is exact for
    # steady motion of any speed, and the network learns when to trust it (docs/model-card.md).
    hint: bool = False
    points: tuple[int, int] = (0, 0)
    hint_width: float = 0.5  # of the estimate's likelihood over the classes, in log(1 + frames)
    # With the hint: also add the estimate's log-likelihood of each class to the logits (a
    # product of experts), weighted by a trust the network reads from the context (zero where
    # it learns that distance over speed misleads, e.g. periodic motion).
    prior: bool = False
    # With the prior: a second log-likelihood of the same estimate at this narrower width (0: none),
    # with a trust of its own. Distance over speed is nearly exact for steady locomotion and far
    # off for periodic motion; one width cannot serve both, and with the wide one alone the
    # network's own logits outvote an exact estimate between neighbouring long classes.
    sharp_width: float = 0.0


def _act(swish: bool) -> nn.Module:
    return nn.SiLU() if swish else nn.ReLU()


class ResBlock(nn.Module):
    def __init__(self, c: int, swish: bool) -> None:
        super().__init__()
        self.conv1 = nn.Conv1d(c, c, 3, padding=1)
        self.conv2 = nn.Conv1d(c, c, 3, padding=1)
        self.act = _act(swish)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv2(self.act(self.conv1(self.act(x))))


class Hourglass(nn.Module):
    """One scale: a skip branch at this resolution plus a down-process-up branch; merged by
    addition (hourglass) or concatenation + conv (u-net)."""

    def __init__(self, depth: int, c: int, cfg: GeneratorConfig) -> None:
        super().__init__()
        c2 = min(int(round(c * cfg.growth)), cfg.max_channels)
        self.unet = cfg.arch == "unet"
        self.skip = nn.Sequential(*[ResBlock(c, cfg.swish) for _ in range(cfg.blocks)]) if not self.unet else nn.Identity()
        self.down = nn.Conv1d(c, c2, 4, stride=2, padding=1)
        self.pre = nn.Sequential(*[ResBlock(c2, cfg.swish) for _ in range(cfg.blocks)])
        self.inner: nn.Module = Hourglass(depth - 1, c2, cfg) if depth > 1 else nn.Sequential(
            *[ResBlock(c2, cfg.swish) for _ in range(cfg.blocks)]
        )
        self.post = nn.Sequential(*[ResBlock(c2, cfg.swish) for _ in range(cfg.blocks)])
        self.up = nn.Conv1d(c2, c, 3, padding=1)
        self.merge = nn.Conv1d(2 * c, c, 1) if self.unet else None

    def forward(self, x: Tensor) -> Tensor:
        low = self.post(self.inner(self.pre(self.down(x))))
        low = self.up(F.interpolate(low, scale_factor=2.0, mode="nearest"))
        if self.merge is not None:
            return self.merge(torch.cat([x, low], dim=1))
        return self.skip(x) + low


def _masked_stats(f: Tensor, w: Tensor, eps: float = 1e-5) -> tuple[Tensor, Tensor]:
    """Channel mean/std of f (B, C, L) over positions weighted by w (B, 1, L)."""
    tot = w.sum(-1, keepdim=True).clamp_min(eps)
    mu = (f * w).sum(-1, keepdim=True) / tot
    var = (((f - mu) ** 2) * w).sum(-1, keepdim=True) / tot
    return mu, torch.sqrt(var + eps)


class AdaINBranch(nn.Module):
    def __init__(self, cin: int, cfg: GeneratorConfig) -> None:
        super().__init__()
        c = cfg.adain_channels
        self.embed = nn.Sequential(
            nn.Conv1d(cin, c, 4, stride=2, padding=1), nn.ReLU(),
            nn.Conv1d(c, c, 4, stride=2, padding=1), nn.ReLU(),
            nn.Conv1d(c, c, 4, stride=2, padding=1), nn.ReLU(),
        )  # fmt: skip
        self.decode = nn.Sequential(
            nn.Conv1d(c, c, 3, padding=1), nn.ReLU(), nn.Upsample(scale_factor=2.0, mode="nearest"),
            nn.Conv1d(c, c, 3, padding=1), nn.ReLU(), nn.Upsample(scale_factor=2.0, mode="nearest"),
            nn.Conv1d(c, c, 3, padding=1), nn.ReLU(), nn.Upsample(scale_factor=2.0, mode="nearest"),
        )  # fmt: skip

    def forward(self, x: Tensor, before: Tensor, after: Tensor) -> Tensor:
        """x (B, Cin, T); before/after (B, 1, T) region weights -> (B, c, T)."""
        e = self.embed(x)  # (B, c, T/8)
        w1 = F.avg_pool1d(before, 8)
        w2 = F.avg_pool1d(after, 8)
        mu1, s1 = _masked_stats(e, w1)
        mu2, s2 = _masked_stats(e, w2)
        return self.decode(s2 * (e - mu1) / s1 + mu2)


class Generator(nn.Module):
    mean: Tensor  # buffers, registered in __init__
    std: Tensor

    def __init__(self, cfg: GeneratorConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d, c = cfg.width, cfg.channels
        cin = d + cfg.mask_channels  # normalised image + the mask's channels
        self.register_buffer("mean", torch.zeros(d))
        self.register_buffer("std", torch.ones(d))
        self.encoder = nn.Sequential(nn.Conv1d(cin, c, 3, padding=1), _act(cfg.swish), ResBlock(c, cfg.swish))
        self.hourglass = Hourglass(cfg.levels, c, cfg)
        self.decoder = ResBlock(c, cfg.swish)
        self.adain = AdaINBranch(cin, cfg) if cfg.adain else None
        hid = c + (cfg.adain_channels if cfg.adain else 0)
        self.out = nn.Conv1d(hid, d, 3, padding=1)
        self.gate = nn.Conv1d(hid, d, 1) if cfg.base_gate and cfg.tangent_frames > 0 else None
        # Start as the interpolation baseline: the network only learns the correction.
        for head in (self.out, self.gate):
            if head is not None:
                nn.init.zeros_(head.weight)
                assert head.bias is not None  # Conv1d(bias=True)
                nn.init.zeros_(head.bias)

    def set_normalisation(self, mean: Tensor, std: Tensor) -> None:
        self.mean.copy_(mean)
        self.std.copy_(std)

    def interpolate(self, motion: Tensor, gap: Tensor) -> Tensor:
        """Fill the gap rows of motion (B, T, D) linearly between the known rows around each
        (the context on both sides, and any inner keys: rows that are not gap rows inside it)."""
        prev, nxt = _neighbours(gap)
        return _lerp_rows(motion, gap, prev, nxt, self.cfg.num_joints)

    def base(self, motion: Tensor, gap: Tensor) -> Tensor:
        """The gap rows the network starts from: :meth:`interpolate`, or the Hermite fill of
        ``GeneratorConfig.tangent_frames``. motion (B, T, D), gap (B, T) -> (B, T, D)."""
        if self.cfg.tangent_frames <= 0:
            return self.interpolate(motion, gap)
        prev, nxt = _neighbours(gap)
        return _hermite_rows(motion, gap, prev, nxt, self.cfg.num_joints, self.cfg.tangent_frames)

    def _fill(self, motion: Tensor, mask: Tensor, filled: Tensor) -> Tensor:
        """A fill of the gap rows (:meth:`base` or :meth:`interpolate`), with the given root
        path (mask channel 2) in place of the filled root where there is one."""
        gap = mask[..., 0]
        if self.cfg.mask_channels < 3:
            return filled
        j = self.cfg.num_joints
        path = (mask[..., 2] * gap).unsqueeze(-1)  # (B, T, 1)
        root = filled[..., 4 * j : 4 * j + 3] * (1.0 - path) + motion[..., 4 * j : 4 * j + 3] * path
        return torch.cat([filled[..., : 4 * j], root, filled[..., 4 * j + 3 :]], dim=-1)

    def forward_raw(self, motion: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """motion (B, T, D) raw image, mask (B, T, M) -> (composited output (B, T, D) raw,
        network output before compositing (B, T, D) normalised)."""
        B, T, D = motion.shape
        j = self.cfg.num_joints
        m = self.cfg.mask_channels
        mask = mask[..., :m] if mask.shape[-1] >= m else F.pad(mask, (0, m - mask.shape[-1]))  # no root path given
        gap, known = mask[..., 0], mask[..., 1]
        if self.gate is None:
            filled, line = self._fill(motion, mask, self.base(motion, gap)), None
        else:  # both fills from one set of neighbours and gathers: the Hermite is the line plus a lift
            prev, nxt = _neighbours(gap)
            straight, lift = _hermite_parts(motion, gap, prev, nxt, j, self.cfg.tangent_frames)
            ga = gap.unsqueeze(-1)
            line = self._fill(motion, mask, motion * (1.0 - ga) + straight * ga)
            filled = self._fill(motion, mask, motion * (1.0 - ga) + (straight + lift) * ga)
        z = (filled - self.mean) / self.std
        x = torch.cat([z, mask], dim=-1).transpose(1, 2)  # (B, D + M, T)
        h = self.decoder(self.hourglass(self.encoder(x)))  # (B, C, T)
        if self.adain is not None:
            started = (torch.cumsum(gap, dim=1) > 0).to(gap.dtype)
            before = (known * (1.0 - started)).unsqueeze(1)
            after = (known * started).unsqueeze(1)
            h = torch.cat([h, self.adain(x, before, after)], dim=1)
        raw_z = z + self.out(h).transpose(1, 2)  # (B, T, D)
        if self.gate is not None and line is not None:
            lift_z = (filled - line) / self.std  # (B, T, D)
            raw_z = raw_z - torch.clamp(self.gate(h), -1.0, 1.0).transpose(1, 2) * lift_z
        raw = raw_z * self.std + self.mean
        q = raw[..., : 4 * j].reshape(B, T, j, 4)
        q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min(1e-6)
        raw = torch.cat([q.reshape(B, T, 4 * j), raw[..., 4 * j :]], dim=-1)
        g = gap.unsqueeze(-1)
        return filled * (1.0 - g) + raw * g, raw_z

    def forward(self, motion: Tensor, mask: Tensor, raw: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """motion (B, T, D), mask (B, T, M) -> (B, T, D); with raw=True also the network's
        normalised output before compositing (training goes through here so that
        DistributedDataParallel sees the call). Inference adds :meth:`match_seams`."""
        out = self.forward_raw(motion, mask)
        if raw:
            return out
        return self.match_seams(motion, out[0], mask[..., 0]) if self.cfg.seam_frames > 0 else out[0]

    def match_seams(self, motion: Tensor, out: Tensor, gap: Tensor) -> Tensor:
        """Velocity-match each run of generated rows to the known rows at both its ends.

        The first generated row of a run is pulled toward the row before it plus the velocity
        there, the last one toward the row after it minus the velocity there,
        with the correction fading out over ``seam_frames`` rows (the inertialisation games
        use): the generated motion keeps its shape, and the seams lose the velocity step that a
        per-frame loss leaves behind. At the context the velocity is the context's; at an inner
        key, the central difference of the generated rows on its two sides, so that both runs
        leave the key at one velocity. motion/out (B, T, D), gap (B, T).
        """
        B, T, D = out.shape
        j, k = self.cfg.num_joints, float(self.cfg.seam_frames)
        prev, nxt = _neighbours(gap)
        xa, xa2, xb, xb2 = _rows(out, prev), _rows(out, prev - 1), _rows(out, nxt), _rows(out, nxt + 1)
        first, last = _rows(out, prev + 1), _rows(out, nxt - 1)
        sign = _hemisphere(xa, xb, j)
        # The pull on each end, to the known row plus (minus) the velocity there: at the context
        # the context's own, 2 xa - xa2 - first; at an inner key (the row beyond it is
        # generated) the central difference of the generated rows on its two sides, so that
        # both runs leave the key at one velocity: half of the same term (a one-sided
        # extrapolation on each side would only mirror the kink at the key).
        inner_a = _rows(gap.unsqueeze(-1), prev - 1)  # (B, T, 1): 1 where that row is generated
        inner_b = _rows(gap.unsqueeze(-1), nxt + 1)
        t = torch.arange(T, device=gap.device, dtype=gap.dtype).unsqueeze(0)
        idx = (t - prev.to(gap.dtype)) * gap  # 1.. from the known row before
        ridx = (nxt.to(gap.dtype) - t) * gap  # 1.. to the known row after
        wa = (torch.clamp(1.0 - (idx - 1.0) / k, 0.0, 1.0) ** 2 * gap).unsqueeze(-1)
        wb = (torch.clamp(1.0 - (ridx - 1.0) / k, 0.0, 1.0) ** 2 * gap).unsqueeze(-1)
        # Short runs: both corrections reach the same rows; share rather than add them.
        share = torch.clamp(wa + wb, min=1.0)
        ca = wa * (1.0 - 0.5 * inner_a) / share  # (B, T, 1): the scalars first, then one
        cb = wb * (1.0 - 0.5 * inner_b) / share  # product each over the (B, T, D) rows
        res = out + ca * (2.0 * xa - xa2 - first) + cb * (_flip(2.0 * xb - xb2, sign, j) - last)
        q = res[..., : 4 * j].reshape(B, T, j, 4)
        q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min(1e-6)
        res = torch.cat([q.reshape(B, T, 4 * j), res[..., 4 * j :]], dim=-1)
        g = gap.unsqueeze(-1)
        return out * (1.0 - g) + res * g


def _neighbours(gap: Tensor) -> tuple[Tensor, Tensor]:
    """gap (B, T) -> for every row, the index of the nearest non-gap row before it (prev) and
    after it (nxt), (B, T) int64 each. Gap rows are always enclosed by context rows."""
    B, T = gap.shape
    t = torch.arange(T, device=gap.device, dtype=gap.dtype).unsqueeze(0)  # (1, T)
    known = (gap < 0.5).to(gap.dtype)
    # Running max (min) by doubling: log2(T) shifted maxima of (B, T) rows, where a (B, T, T)
    # comparison would cost the graph more than the network's own convolutions at batch 32.
    before = _scan(known * (t + 1.0) - 1.0, torch.maximum, -1.0)  # t where known, else -1
    after = _scan((known * (t - T) + T).flip(1), torch.minimum, float(T)).flip(1)  # else T
    prev = F.pad(before[:, :-1], (1, 0), value=-1.0)  # the nearest known row strictly before
    nxt = F.pad(after[:, 1:], (0, 1), value=float(T))  # strictly after
    return prev.long(), nxt.long()


def _scan(x: Tensor, op, fill: float) -> Tensor:  # type: ignore[no-untyped-def]
    """Inclusive running ``op`` (torch.maximum / minimum) along dim 1 of x (B, T)."""
    T = x.shape[1]
    k = 1
    while k < T:
        x = op(x, F.pad(x[:, :-k], (k, 0), value=fill))
        k *= 2
    return x


def _rows(x: Tensor, idx: Tensor) -> Tensor:
    """Rows idx (B, T) (clamped to the canvas) of x (B, T, C) -> (B, T, C): one gather of the
    flattened rows, not a per-element index tensor of x's size."""
    B, T, C = x.shape
    i = idx.clamp(0, T - 1) + torch.arange(B, device=x.device).unsqueeze(1) * T
    return x.reshape(B * T, C).index_select(0, i.reshape(-1)).reshape(B, T, C)


def _hemisphere(xa: Tensor, xb: Tensor, j: int) -> Tensor:
    """-1 where a joint's quaternion in rows xb (B, T, D) is in the other hemisphere from xa's,
    (B, T, j, 1)."""
    B, T, _ = xa.shape
    qa, qb = xa[..., : 4 * j].reshape(B, T, j, 4), xb[..., : 4 * j].reshape(B, T, j, 4)
    # sign(sign(d) + 1/2): -1 below 0, else 1 (onnxruntime's Less is slow on these arrays)
    return torch.sign(torch.sign((qa * qb).sum(-1, keepdim=True)) + 0.5)


def _flip(x: Tensor, sign: Tensor, j: int) -> Tensor:
    B, T, _ = x.shape
    return torch.cat([(x[..., : 4 * j].reshape(B, T, j, 4) * sign).reshape(B, T, 4 * j), x[..., 4 * j :]], -1)


def _lerp_rows(motion: Tensor, gap: Tensor, prev: Tensor, nxt: Tensor, j: int) -> Tensor:
    """Gap rows of motion (B, T, D) linearly between rows prev and nxt (B, T) of each; the
    quaternions of the row after are taken in the hemisphere of the row before."""
    B, T, D = motion.shape
    xa, xb = _rows(motion, prev), _rows(motion, nxt)
    xb = _flip(xb, _hemisphere(xa, xb, j), j)
    t = torch.arange(T, device=gap.device, dtype=motion.dtype).unsqueeze(0)
    span = (nxt - prev).to(motion.dtype).clamp_min(1.0)
    alpha = ((t - prev.to(motion.dtype)) / span).unsqueeze(-1)
    g = gap.unsqueeze(-1)
    return motion * (1.0 - g) + (xa + (xb - xa) * alpha) * g


def _hermite_rows(motion: Tensor, gap: Tensor, prev: Tensor, nxt: Tensor, j: int, k: float) -> Tensor:
    """Gap rows of motion (B, T, D) on the cubic Hermite between rows prev and nxt (B, T) of
    each, with the velocity of the known row beyond each end as its tangent (the chord's where
    that row is generated: an inner key), that tangent's difference from the chord scaled by
    min(1, k / span). Equal tangents and chord give :func:`_lerp_rows`."""
    line, lift = _hermite_parts(motion, gap, prev, nxt, j, k)
    ga = gap.unsqueeze(-1)
    return motion * (1.0 - ga) + (line + lift) * ga


def _hermite_parts(motion: Tensor, gap: Tensor, prev: Tensor, nxt: Tensor, j: int, k: float) -> tuple[Tensor, Tensor]:
    """:func:`_hermite_rows` as (the straight line between the keys, the tangents' lift above
    it), each (B, T, D) and meaningful on the gap rows only."""
    xa, xb = _rows(motion, prev), _rows(motion, nxt)
    xb = _flip(xb, _hemisphere(xa, xb, j), j)
    xa2, xb2 = _rows(motion, prev - 1), _rows(motion, nxt + 1)
    xa2 = _flip(xa2, _hemisphere(xa, xa2, j), j)
    xb2 = _flip(xb2, _hemisphere(xb, xb2, j), j)
    ga = gap.unsqueeze(-1)
    known_a, known_b = 1.0 - _rows(ga, prev - 1), 1.0 - _rows(ga, nxt + 1)  # (B, T, 1)
    t = torch.arange(motion.shape[1], device=gap.device, dtype=motion.dtype).unsqueeze(0)
    span = (nxt - prev).to(motion.dtype).clamp_min(1.0).unsqueeze(-1)  # (B, T, 1)
    s = (t - prev.to(motion.dtype)).unsqueeze(-1) / span
    chord = (xb - xa) / span
    da = (xa - xa2 - chord) * known_a  # (B, T, D): tangent minus chord, per row
    db = (xb2 - xb - chord) * known_b
    u = 1.0 - s
    lift = torch.clamp(k / span, max=1.0) * span * (s * u * u * da - s * s * u * db)
    return xa + (xb - xa) * s, lift


class Discriminator(nn.Module):
    """Fully convolutional PatchGAN over time: one real/fake logit per patch of frames."""

    def __init__(self, width: int, channels: int = 32) -> None:
        super().__init__()
        c = channels
        self.net = nn.Sequential(
            nn.Conv1d(width + 1, c, 4, stride=2, padding=1), nn.LeakyReLU(0.2),
            nn.Conv1d(c, 2 * c, 4, stride=2, padding=1), nn.BatchNorm1d(2 * c), nn.LeakyReLU(0.2),
            nn.Conv1d(2 * c, 4 * c, 4, stride=2, padding=1), nn.BatchNorm1d(4 * c), nn.LeakyReLU(0.2),
            nn.Conv1d(4 * c, 1, 3, padding=1),
        )  # fmt: skip

    def forward(self, z: Tensor, gap: Tensor) -> Tensor:
        """z (B, T, D) normalised image, gap (B, T) -> logits (B, 1, T/8)."""
        return self.net(torch.cat([z, gap.unsqueeze(-1)], dim=-1).transpose(1, 2))


class AIN(nn.Module):
    """Three conv-bn-relu blocks and a fully connected layer: gap-length class from context.
    With ``cfg.hint`` the layer also reads the distance/speed estimate of the gap, as a
    likelihood over the classes, with the points' speed and distance (:meth:`hint_frames`)."""

    mean: Tensor  # buffers, registered in __init__
    std: Tensor
    centres: Tensor

    def __init__(self, cfg: AINConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.channels
        self.register_buffer("mean", torch.zeros(cfg.width))
        self.register_buffer("std", torch.ones(cfg.width))
        self.features = nn.Sequential(
            nn.Conv1d(cfg.width, c, 3, padding=1), nn.BatchNorm1d(c), nn.ReLU(),
            nn.Conv1d(c, 2 * c, 3, stride=2, padding=1), nn.BatchNorm1d(2 * c), nn.ReLU(),
            nn.Conv1d(2 * c, 2 * c, 3, stride=2, padding=1), nn.BatchNorm1d(2 * c), nn.ReLU(),
        )  # fmt: skip
        length = (cfg.context + 1) // 2
        length = (length + 1) // 2
        extra = len(cfg.classes) + 2 if cfg.hint else 0
        self.fc = nn.Linear(2 * c * length + extra, len(cfg.classes))
        if cfg.prior and not cfg.hint:
            raise ValueError("the prior is the hint's likelihood: it needs hint=True")
        if cfg.sharp_width > 0.0 and not cfg.prior:
            raise ValueError("the sharp likelihood is a second prior: it needs prior=True")
        if cfg.prior:
            self.trust = nn.Linear(2 * c * length + extra, 2 if cfg.sharp_width > 0.0 else 1)
            if cfg.sharp_width > 0.0:
                # The sharp trust starts near zero (softplus(-4) = 0.018): the network turns it
                # on where the estimate proves exact rather than starting from it everywhere.
                with torch.no_grad():
                    self.trust.bias[1] = -4.0
        if cfg.hint:
            lo, hi = cfg.points
            if hi - lo < 3 or (hi - lo) % 3:
                raise ValueError(f"the hint needs the image's world-position columns, not {cfg.points}")
            # The classes in log(1 + frames), where the estimate's likelihood is measured.
            self.register_buffer("centres", torch.log1p(torch.tensor(cfg.classes, dtype=torch.float32)), persistent=False)

    def set_normalisation(self, mean: Tensor, std: Tensor) -> None:
        self.mean.copy_(mean)
        self.std.copy_(std)

    def hint_frames(self, context: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The gap estimated from distance over speed: context (B, 2C, D) raw image rows ->
        frames (B,), the mean distance of the points from the last frame before the gap to the
        first after it (B,) and their mean speed per frame inside the contexts (B,)."""
        B, L, _ = context.shape
        lo, hi = self.cfg.points
        p = context[..., lo:hi].reshape(B, L, -1, 3)  # (B, 2C, P, 3) world positions
        c = L // 2
        dist = torch.linalg.vector_norm(p[:, c] - p[:, c - 1], dim=-1).mean(-1)  # (B,)
        steps = torch.cat([p[:, 1:c] - p[:, : c - 1], p[:, c + 1 :] - p[:, c:-1]], dim=1)  # (B, 2C - 2, P, 3)
        speed = torch.linalg.vector_norm(steps, dim=-1).mean(dim=(1, 2))  # (B,)
        frames = (dist / speed.clamp_min(1e-3) - 1.0).clamp(0.0, 1000.0)
        return frames, dist, speed

    def forward(self, context: Tensor) -> Tensor:
        """context (B, 20, D) raw image rows -> logits (B, K)."""
        B, L, D = context.shape
        z = ((context - self.mean) / self.std).transpose(1, 2)  # (B, D, L)
        h = self.features(z).reshape(B, -1)
        if self.cfg.hint:
            frames, dist, speed = self.hint_frames(context)
            off = torch.log1p(frames)[:, None] - self.centres  # (B, K): the estimate from each class
            loglik = -0.5 * (off / self.cfg.hint_width) ** 2  # (B, K)
            h = torch.cat([h, torch.exp(loglik), torch.log1p(speed)[:, None], torch.log1p(dist)[:, None]], dim=1)
            if self.cfg.prior:
                trust = nn.functional.softplus(self.trust(h))  # (B, 1 | 2)
                out = self.fc(h) + trust[:, :1] * loglik  # (B, K)
                if self.cfg.sharp_width > 0.0:
                    out = out + trust[:, 1:] * (-0.5 * (off / self.cfg.sharp_width) ** 2)
                return out
        return self.fc(h)


def config_dict(cfg: GeneratorConfig | AINConfig) -> dict:
    return asdict(cfg)
