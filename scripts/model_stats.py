"""Parameters and FLOPs per transition of a generator / AIN checkpoint (convolutions and linear
layers, 2 FLOPs per multiply-add; elementwise ops are not counted).

    python scripts/model_stats.py --generator runs/generator/best.pt --ain runs/ain/best.pt
"""

from __future__ import annotations

import argparse

import torch
from dmin.training.train import load_ain, load_generator


def flops(model: torch.nn.Module, *inputs: torch.Tensor) -> int:
    total = 0

    def conv_hook(mod: torch.nn.Conv1d, inp: tuple, out: torch.Tensor) -> None:
        nonlocal total
        k = mod.kernel_size[0] * (mod.in_channels // mod.groups)
        total += 2 * out.numel() * k

    def linear_hook(mod: torch.nn.Linear, inp: tuple, out: torch.Tensor) -> None:
        nonlocal total
        total += 2 * out.numel() * mod.in_features

    hooks = []
    for m in model.modules():
        if isinstance(m, torch.nn.Conv1d):
            hooks.append(m.register_forward_hook(conv_hook))
        elif isinstance(m, torch.nn.Linear):
            hooks.append(m.register_forward_hook(linear_hook))
    with torch.no_grad():
        model(*inputs)
    for h in hooks:
        h.remove()
    return total


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--generator")
    ap.add_argument("--ain")
    args = ap.parse_args()
    if args.generator:
        g, layout, _ = load_generator(args.generator)
        x = torch.zeros(1, layout.canvas, layout.width)
        m = torch.zeros(1, layout.canvas, 2)
        m[0, 40:70, 0] = 1
        n = sum(p.numel() for p in g.parameters())
        print(f"generator: {n:,} parameters, {flops(g, x, m) / 1e6:.1f} MFLOPs per transition (any gap: fixed canvas)")
    if args.ain:
        a, layout, _ = load_ain(args.ain)
        x = torch.zeros(1, 2 * layout.context, layout.width)
        n = sum(p.numel() for p in a.parameters())
        print(f"AIN: {n:,} parameters, {flops(a, x) / 1e6:.2f} MFLOPs per prediction")


if __name__ == "__main__":
    main()
