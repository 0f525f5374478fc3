"""The U-Net denoiser's training step (forward and backward) with pdx's ``Conv1d`` (im2col where it pays on
the CPU, ``im2col_pays``) against the same network on torch's ``nn.Conv1d`` (oneDNN), one thread.

    python benchmarks/unet_speed.py [--repeats 10] [--shapes "dp3 tiny" "unet tiny"]

Shapes: DP3's tiny and default presets (2 observation steps of 128 values, a 4-step horizon: the deepest
levels run on 2 and 1 steps) and ProxiDex-1's (the ``unet`` variant, 4 observation steps, horizon 16), 30
actions (Relocate's). Weights are freshly initialised; speed does not depend on their values. Prints one line
a shape with both times and their ratio, and the CPU.
"""

from __future__ import annotations

import argparse

import torch
from machine import cpu_model, seconds_per_call
from torch import nn

from pipelines.allocator import keep_freed_memory
from pipelines.learning.models.unet_denoiser import Conv1d, UnetDenoiser

SHAPES = {  # name: (batch, horizon, U-Net base, observation steps)
    "dp3 tiny": (32, 4, 32, 2),
    "dp3 default": (128, 4, 512, 2),
    "unet tiny": (32, 16, 32, 4),  # ProxiDex-1
    "unet default": (128, 16, 256, 4),
}


def with_torch_convs(module: nn.Module) -> nn.Module:
    """The module with every pdx ``Conv1d`` replaced by torch's, holding the same parameters."""
    for name, child in module.named_children():
        if isinstance(child, Conv1d):
            plain = nn.Conv1d(child.in_channels, child.out_channels, child.kernel_size, child.stride, child.padding)
            plain.load_state_dict(child.state_dict())
            setattr(module, name, plain)
        else:
            with_torch_convs(child)
    return module


def step_seconds(net: nn.Module, batch: int, horizon: int, obs: int, repeats: int) -> float:
    x, k, cond = torch.randn(batch, horizon, 30), torch.randint(0, 100, (batch,)), torch.randn(batch, 128 * obs)

    def step() -> None:
        net.zero_grad()
        net(x, k, cond)[0].square().mean().backward()

    return seconds_per_call(step, repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--shapes", nargs="+", choices=list(SHAPES), default=list(SHAPES))
    args = parser.parse_args()
    keep_freed_memory()
    torch.set_num_threads(1)
    print(f"CPU: {cpu_model()}, one thread")
    for name in args.shapes:
        batch, horizon, base, obs = SHAPES[name]
        torch.manual_seed(0)
        net = UnetDenoiser(30, 128, 0, obs, 0, base=base)
        ours = step_seconds(net, batch, horizon, obs, args.repeats)
        theirs = step_seconds(with_torch_convs(net), batch, horizon, obs, args.repeats)
        print(
            f"[{name}] batch {batch}, horizon {horizon}, base {base}: pdx Conv1d {ours * 1e3:.1f} ms, "
            f"nn.Conv1d {theirs * 1e3:.1f} ms a step, ratio {theirs / ours:.2f}"
        )


if __name__ == "__main__":
    main()
