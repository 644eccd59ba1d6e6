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


RENORM_MOMENTUM, RENORM_EPS, RENORM_RMAX, RENORM_DMAX = 0.01, 1e-3, 3.0, 5.0  # CrossQ's BatchRenorm


class EnsembleBatchRenorm(nn.Module):
    """Batch Renormalization (Ioffe 2017, Alg. 1) over the batch axis of each member: (E, B, H).

    Training (``stats`` a list): x_hat = (x - mu_B) / sigma_B * r + d, r = sg(clip(sigma_B / sigma,
    1/3, 3)), d = sg(clip((mu_B - mu) / sigma, -5, 5)), sigma_B = sqrt(var_B + eps) and mu, sigma the
    running statistics; r = 1, d = 0 (BatchNorm) for the first ``warmup`` training passes. The batch's
    (mu_B, var_B) are appended to ``stats`` and reach the running statistics only through ``track``
    (pure: no buffer is written in the forward, so it runs under ``torch.func.grad`` and ``vmap``).
    Evaluation: (x - mu) / sigma. Then the per-member affine y = gamma x_hat + beta."""

    def __init__(self, members: int, features: int, warmup: int = 100_000):
        super().__init__()
        self.warmup = warmup
        self.weight = nn.Parameter(torch.ones(members, 1, features))
        self.bias = nn.Parameter(torch.zeros(members, 1, features))
        self.register_buffer("running_mean", torch.zeros(members, 1, features))
        self.register_buffer("running_var", torch.ones(members, 1, features))
        self.register_buffer("steps", torch.zeros((), dtype=torch.float32))

    def forward(self, x: Tensor, stats: list | None = None) -> Tensor:
        sigma = (self.running_var + RENORM_EPS).sqrt()  # (E, 1, H)
        if stats is None:
            return (x - self.running_mean) / sigma * self.weight + self.bias
        x = x.float()  # the statistics in float32 under bf16 autocast (a no-op in fp32)
        mean, var = x.mean(1, keepdim=True), x.var(1, keepdim=True, unbiased=False)  # (E, 1, H)
        sigma_b = (var + RENORM_EPS).sqrt()
        on = self.steps >= self.warmup  # a tensor: no host sync
        r = torch.where(on, (sigma_b.detach() / sigma).clamp(1 / RENORM_RMAX, RENORM_RMAX), 1.0)
        d = torch.where(on, ((mean.detach() - self.running_mean) / sigma).clamp(-RENORM_DMAX, RENORM_DMAX), 0.0)
        stats.append((mean.detach(), var.detach()))
        return ((x - mean) / sigma_b * r + d) * self.weight + self.bias

    @torch.no_grad()
    def track(self, mean: Tensor, var: Tensor) -> None:
        """Move the running statistics towards a training pass's (momentum 0.01) and count it."""
        self.running_mean.copy_(torch.lerp(self.running_mean, mean, RENORM_MOMENTUM))
        self.running_var.copy_(torch.lerp(self.running_var, var, RENORM_MOMENTUM))
        self.steps.copy_(self.steps + 1.0)


class EnsembleMLP(nn.Module):
    """E MLPs with ReLU hidden layers evaluated together: (B, I) or (E, B, I) -> (E, B, O).

    ``layer_norm``: Linear -> LayerNorm -> ReLU in every hidden layer (as SimbaV2, BRC, FastTD3).
    ``batch_renorm`` (CrossQ): BatchRenorm before every Linear, on the input and on each hidden
    ReLU's output (instead of LayerNorm); ``forward(x, stats)`` with a list runs it in training mode
    and collects each layer's batch statistics, which ``track`` then adds to the running ones.

    ``blocks`` = N > 0 (Simba, Lee et al. 2024): an embedding Linear(I, h), then N residual blocks
    x <- x + W_2 relu(W_1 LN(x) + b_1) + b_2 (W_1: h -> 4h, W_2: 4h -> h), a final LayerNorm and the
    head Linear(h, O), with h = ``hidden[0]`` (the other widths and ``layer_norm`` unused)."""

    def __init__(
        self,
        members: int,
        in_features: int,
        out_features: int,
        hidden: Sequence[int],
        layer_norm=False,
        batch_renorm: bool = False,
        renorm_warmup: int = 100_000,
        blocks: int = 0,
    ):
        super().__init__()
        self.members, self.blocks = members, blocks
        if blocks:
            h = hidden[0]
            widths = [in_features, h, *([4 * h, h] * blocks), out_features]  # embed, (W_1, W_2) per block, head
            self.layers = nn.ModuleList(EnsembleLinear(members, a, b) for a, b in zip(widths[:-1], widths[1:]))
            self.norms = nn.ModuleList(EnsembleLayerNorm(members, h) for _ in range(blocks + 1))  # + the final one
            self.renorms = None
            return
        sizes = [in_features, *hidden, out_features]
        self.layers = nn.ModuleList(EnsembleLinear(members, a, b) for a, b in zip(sizes[:-1], sizes[1:]))
        norms = layer_norm and not batch_renorm
        self.norms = nn.ModuleList(EnsembleLayerNorm(members, h) for h in hidden) if norms else None
        self.renorms = (
            nn.ModuleList(EnsembleBatchRenorm(members, h, renorm_warmup) for h in sizes[:-1]) if batch_renorm else None
        )

    def forward(self, x: Tensor, stats: list | None = None) -> Tensor:
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.members, -1, -1)  # (E, B, I)
        if self.blocks:
            x = self.layers[0](x)  # (E, B, h)
            for b in range(self.blocks):
                up, down = self.layers[1 + 2 * b], self.layers[2 + 2 * b]
                x = x + down(torch.relu(up(self.norms[b](x))))  # (E, B, 4h) inside, (E, B, h) out
            return self.layers[-1](self.norms[-1](x))
        for i, layer in enumerate(self.layers):
            if self.renorms is not None:
                x = self.renorms[i](x, stats)
            x = layer(x)
            if i < len(self.layers) - 1:
                x = torch.relu(x if self.norms is None else self.norms[i](x))
        return x

    @torch.no_grad()
    def track(self, stats: Sequence[tuple[Tensor, Tensor]]) -> None:
        """Add one training pass's batch statistics (``forward(x, stats)``) to the running ones."""
        for norm, (mean, var) in zip(self.renorms or (), stats):
            norm.track(mean, var)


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
