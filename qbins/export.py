"""A trained policy as a standalone file: TorchScript (``torch.jit.load``, no qbins and no gymnasium
needed to run it) or ONNX, with the observation normaliser and the action bounds inside.

The exported module maps a float32 batch of raw observations (B, obs_dim) to actions (B, act_dim)
in the env's own bounds: the deterministic policy, as ``Run.predict`` computes it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from qbins import io
from qbins.errors import QbinsError


class DeployedPolicy(nn.Module):
    """obs (B, O) -> low + (a + 1) / 2 (high - low), a = the actor's deterministic action in [-1, 1]^A of
    the normalised observation (obs - mean) / std (identity where the run had no ``obs_norm``)."""

    def __init__(self, actor: nn.Module, mean: Tensor, std: Tensor, low: np.ndarray, high: np.ndarray):
        super().__init__()
        self.actor = actor
        self.register_buffer("obs_mean", mean.detach().clone().float())
        self.register_buffer("obs_std", std.detach().clone().float())
        self.register_buffer("low", torch.as_tensor(np.asarray(low, dtype=np.float32)))
        self.register_buffer("high", torch.as_tensor(np.asarray(high, dtype=np.float32)))

    def forward(self, obs: Tensor) -> Tensor:
        a = self.actor((obs - self.obs_mean) / self.obs_std)  # (B, A) in [-1, 1]
        return self.low + (a + 1.0) * 0.5 * (self.high - self.low)


def deployed_policy(run) -> DeployedPolicy:
    """The run's deterministic policy as a ``DeployedPolicy`` (a copy: the run's agent is not touched)."""
    import copy

    agent = run.agent
    actor = copy.deepcopy(agent.actor).cpu().eval().requires_grad_(False)
    if agent.obs_normaliser is not None:
        mean, std = agent.obs_mean.cpu(), agent.obs_std.cpu()
    else:
        mean, std = torch.zeros(agent.obs_dim), torch.ones(agent.obs_dim)
    low, high = run.action_bounds
    return DeployedPolicy(actor, mean, std, low, high)


def export_policy(run, out: str | Path) -> Path:
    """Write the run's policy to ``out``: TorchScript, or ONNX where ``out`` ends in ``.onnx`` (needs
    the ``onnx`` package). Written atomically; returns the path."""
    out = Path(out)
    policy = deployed_policy(run)
    example = torch.zeros(1, run.agent.obs_dim)
    with torch.no_grad():
        if out.suffix == ".onnx":
            try:
                import onnx  # noqa: F401
            except ImportError:
                raise QbinsError(f"--out {str(out)!r}: ONNX export needs the onnx package (pip install onnx)") from None

            def write(tmp):
                torch.onnx.export(
                    policy, (example,), tmp, input_names=["obs"], output_names=["action"],
                    dynamic_axes={"obs": {0: "batch"}, "action": {0: "batch"}}, dynamo=False,
                )  # fmt: skip
        else:
            traced = torch.jit.trace(policy, example, check_trace=False)

            def write(tmp):
                torch.jit.save(traced, tmp)

        io.write_atomic(out, write)
    return out
