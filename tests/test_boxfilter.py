"""training.boxfilter against the plain version, avg_pool1d without the padding in the count:
the same means and the same gradients, at the canvas's size and at sizes below the window."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
import torch.nn.functional as F  # noqa: E402
from dmin.training.boxfilter import box_mean  # noqa: E402


def _plain(x: torch.Tensor, window: int) -> torch.Tensor:
    return F.avg_pool1d(x, window, stride=1, padding=window // 2, count_include_pad=False)


@pytest.mark.parametrize(("T", "window"), [(112, 7), (112, 3), (9, 7), (4, 7), (1, 7), (30, 1)])
def test_box_mean_is_avg_pool(T, window):
    gen = torch.Generator().manual_seed(T + window)
    x = (3.0 * torch.randn(4, 5, T, generator=gen, dtype=torch.float64) + 2.0).requires_grad_(True)
    w = torch.randn(4, 5, T, generator=gen, dtype=torch.float64)
    fast = box_mean(x, window)
    (g_fast,) = torch.autograd.grad((fast * w).sum(), x)
    plain = _plain(x, window)
    (g_plain,) = torch.autograd.grad((plain * w).sum(), x)
    torch.testing.assert_close(fast, plain, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(g_fast, g_plain, rtol=1e-12, atol=1e-12)
    # The definition, by hand: the mean of the frames inside the canvas within window // 2.
    h = window // 2
    for t in {0, T // 2, T - 1}:
        lo, hi = max(0, t - h), min(T, t + h + 1)
        torch.testing.assert_close(fast[..., t], x[..., lo:hi].mean(-1), rtol=1e-12, atol=1e-12)


def test_box_mean_float32_and_an_even_window():
    x = torch.randn(2, 3, 112)
    torch.testing.assert_close(box_mean(x, 7), _plain(x, 7), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="odd"):
        box_mean(x, 6)
