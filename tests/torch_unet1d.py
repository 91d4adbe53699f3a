"""A PyTorch re-creation of Diffusion Policy's ConditionalUnet1D (cond_predict_scale=False), for
the parity test of ``urbannav_jax.models.diffusion``. Submodules are named as the Flax ones, so
``flax_params`` maps a state dict onto the Flax tree by name."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn


class Conv1dBlock(nn.Module):
    def __init__(self, cin, cout, k, n_groups=8):
        super().__init__()
        self.conv = nn.Conv1d(cin, cout, k, padding=k // 2)
        self.norm = nn.GroupNorm(n_groups, cout)

    def forward(self, x):
        return nn.functional.mish(self.norm(self.conv(x)))


class ResBlock(nn.Module):
    def __init__(self, cin, cout, cond_dim, k, n_groups=8):
        super().__init__()
        self.block0 = Conv1dBlock(cin, cout, k, n_groups)
        self.block1 = Conv1dBlock(cout, cout, k, n_groups)
        self.cond_encoder = nn.Linear(cond_dim, cout)
        self.residual_conv = nn.Conv1d(cin, cout, 1) if cin != cout else None

    def forward(self, x, cond):
        out = self.block0(x) + self.cond_encoder(nn.functional.mish(cond)).unsqueeze(-1)
        out = self.block1(out)
        return out + (x if self.residual_conv is None else self.residual_conv(x))


class Unet1D(nn.Module):
    def __init__(self, input_dim, global_cond_dim, down_dims, step_embed, k, n_groups=8):
        super().__init__()
        self.step_embed = step_embed
        self.m = nn.ModuleDict()
        self.m["step_encoder_0"] = nn.Linear(step_embed, 4 * step_embed)
        self.m["step_encoder_1"] = nn.Linear(4 * step_embed, step_embed)
        cond = step_embed + global_cond_dim
        dims = [input_dim, *down_dims]
        self.levels = len(down_dims)
        for i, (cin, cout) in enumerate(zip(dims[:-1], dims[1:])):
            self.m[f"down_{i}_0"] = ResBlock(cin, cout, cond, k, n_groups)
            self.m[f"down_{i}_1"] = ResBlock(cout, cout, cond, k, n_groups)
            if i < self.levels - 1:
                self.m[f"down_{i}_downsample"] = nn.Conv1d(cout, cout, 3, 2, 1)
        self.m["mid_0"] = ResBlock(dims[-1], dims[-1], cond, k, n_groups)
        self.m["mid_1"] = ResBlock(dims[-1], dims[-1], cond, k, n_groups)
        pairs = list(zip(dims[:-1], dims[1:]))[1:]
        for j, (cin, cout) in enumerate(reversed(pairs)):
            self.m[f"up_{j}_0"] = ResBlock(2 * cout, cin, cond, k, n_groups)
            self.m[f"up_{j}_1"] = ResBlock(cin, cin, cond, k, n_groups)
            self.m[f"up_{j}_upsample"] = nn.ConvTranspose1d(cin, cin, 4, 2, 1)
        self.m["final_block"] = Conv1dBlock(down_dims[0], down_dims[0], k)
        self.m["final_conv"] = nn.Conv1d(down_dims[0], input_dim, 1)

    def forward(self, sample, t, global_cond):
        half = self.step_embed // 2
        freqs = torch.exp(torch.arange(half) * -(math.log(10000.0) / (half - 1)))
        arg = t.float()[:, None] * freqs[None]
        step = torch.cat([arg.sin(), arg.cos()], dim=-1)
        step = self.m["step_encoder_1"](nn.functional.mish(self.m["step_encoder_0"](step)))
        cond = torch.cat([step, global_cond], dim=-1)
        x, skips = sample.permute(0, 2, 1), []
        for i in range(self.levels):
            x = self.m[f"down_{i}_1"](self.m[f"down_{i}_0"](x, cond), cond)
            skips.append(x)
            if i < self.levels - 1:
                x = self.m[f"down_{i}_downsample"](x)
        x = self.m["mid_1"](self.m["mid_0"](x, cond), cond)
        for j in range(self.levels - 1):
            x = torch.cat([x, skips.pop()], dim=1)
            x = self.m[f"up_{j}_1"](self.m[f"up_{j}_0"](x, cond), cond)
            x = self.m[f"up_{j}_upsample"](x)
        x = self.m["final_conv"](self.m["final_block"](x))
        return x.permute(0, 2, 1)


def flax_params(model: Unet1D) -> dict:
    """The Flax parameter tree of ``diffusion.ConditionalUnet1D`` holding this model's weights."""
    params: dict = {}
    for name, mod in model.m.named_modules():
        if not name or not isinstance(mod, (nn.Linear, nn.Conv1d, nn.ConvTranspose1d, nn.GroupNorm)):
            continue
        w = mod.weight.detach().numpy()
        if isinstance(mod, nn.Linear):
            leaf = {"kernel": w.T}
        elif isinstance(mod, nn.ConvTranspose1d):
            leaf = {"kernel": np.transpose(w, (2, 0, 1))}
        elif isinstance(mod, nn.Conv1d):
            leaf = {"kernel": np.transpose(w, (2, 1, 0))}
        else:
            leaf = {"scale": w}
        leaf["bias"] = mod.bias.detach().numpy()
        node = params
        *parents, last = name.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = {k: np.ascontiguousarray(v, np.float32) for k, v in leaf.items()}
    return params
