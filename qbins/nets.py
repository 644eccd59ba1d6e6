"""Networks: MLPs and batched ensembles (twin / N critics in one module, one matmul per layer)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class EnsembleLinear(nn.Module):
    """E independent linear layers applied as one batched matmul: (E, B, I) -> (E, B, O).

    Each member is initialised like ``nn.Linear`` (uniform in +-1/sqrt(I)), independently.
    """

    def __init__(self, members: int, in_features: int, out_features: int):
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, 1, out_features).uniform_(-bound, bound))

    def forward(self, x: Tensor) -> Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleLayerNorm(nn.Module):
    """LayerNorm over the features of each member, with per-member affine parameters: (E, B, H)."""

    def __init__(self, members: int, features: int):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(members, 1, features))
        self.bias = nn.Parameter(torch.zeros(members, 1, features))

    def forward(self, x: Tensor) -> Tensor:
        return F.layer_norm(x, x.shape[-1:]) * self.weight + self.bias


class EnsembleMLP(nn.Module):
    """E MLPs with ReLU hidden layers evaluated together: (B, I) or (E, B, I) -> (E, B, O).

    ``layer_norm``: Linear -> LayerNorm -> ReLU in every hidden layer (as SimbaV2, BRC, FastTD3)."""

    def __init__(self, members: int, in_features: int, out_features: int, hidden: Sequence[int], layer_norm=False):
        super().__init__()
        self.members = members
        sizes = [in_features, *hidden, out_features]
        self.layers = nn.ModuleList(EnsembleLinear(members, a, b) for a, b in zip(sizes[:-1], sizes[1:]))
        self.norms = nn.ModuleList(EnsembleLayerNorm(members, h) for h in hidden) if layer_norm else None

    def forward(self, x: Tensor) -> Tensor:
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.members, -1, -1)  # (E, B, I)
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = torch.relu(x if self.norms is None else self.norms[i](x))
        return x


def run(module: nn.Module, x: Tensor) -> Tensor:
    """``module(x)`` without ``nn.Module.__call__`` (so without hooks), into ``nn.Sequential``s;
    ``nn.Linear`` and (not in-place) ``nn.ReLU`` straight to their builtins (what their ``forward`` calls).

    The same operations, so the same numbers; on a CPU that call costs about as much as the
    arithmetic of a batch-1 forward of a 256-unit MLP (the acting path at every env step)."""
    kind = type(module)
    if kind is nn.Sequential:
        for m in module:
            x = run(m, x)
        return x
    if kind is nn.Linear:
        return F.linear(x, module.weight, module.bias)
    if kind is nn.ReLU and not module.inplace:
        return torch.relu(x)
    return module.forward(x)


def mlp(in_features: int, out_features: int, hidden: Sequence[int], layer_norm: bool = False) -> nn.Sequential:
    """Plain MLP with ReLU hidden layers (Linear -> [LayerNorm] -> ReLU)."""
    sizes = [in_features, *hidden]
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), *([nn.LayerNorm(b)] if layer_norm else []), nn.ReLU()]
    layers.append(nn.Linear(sizes[-1], out_features))
    return nn.Sequential(*layers)


def count_params(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
