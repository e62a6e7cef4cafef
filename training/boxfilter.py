"""A box filter along time by running sums: the speed trick behind the SSIM loss's windows.

``avg_pool1d`` with ``count_include_pad=False`` is the plain version (tests/test_boxfilter.py
compares them). On CPU its backward pass is slow; a cumulative sum and one difference give the
same means, and their backward passes are a cumulative sum and a difference too.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def box_mean(x: Tensor, window: int) -> Tensor:
    """Mean of x (B, C, T) over the centred ``window`` (odd) along T, averaging only the
    frames inside the canvas at its ends -> (B, C, T)."""
    if window % 2 != 1:
        raise ValueError(f"window must be odd, not {window}")
    T = x.shape[-1]
    h = window // 2
    # c[..., i] = sum of x[..., : i - h]; the window at t sums to c[..., t + window] - c[..., t].
    c = F.pad(x, (h + 1, h)).cumsum(-1)
    total = c[..., window:] - c[..., :-window]
    t = torch.arange(T, device=x.device)
    count = (torch.clamp(t + h, max=T - 1) - torch.clamp(t - h, min=0) + 1).to(x.dtype)
    return total / count
