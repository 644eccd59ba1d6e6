"""A trained policy as a standalone file: a ``torch.export`` ExportedProgram (``.pt2``:
``torch.export.load(path).module()``, no qbins and no gymnasium needed to run it) or ONNX (``.onnx``,
torch's current exporter), with the observation normaliser and the action bounds inside.
TorchScript (``torch.jit``) is not written: torch 2.13 deprecates it, warning when a file is saved
and again when it is loaded.

The exported module maps a float32 batch of raw observations (B, obs_dim) to actions (B, act_dim)
in the env's own bounds: the deterministic policy, as ``Run.predict`` computes it."""

from __future__ import annotations

import contextlib
import logging
import warnings
from io import BytesIO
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
    return DeployedPolicy(actor, mean, std, low, high).eval()


FORMATS = (".pt2", ".onnx")


@contextlib.contextmanager
def _quiet_exporter():
    """torch's ONNX exporter logs each torchvision op it skips and trips one FutureWarning of torch's
    own pytree code: neither is about the policy."""
    log = logging.getLogger("torch.onnx")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", r".*LeafSpec.*is deprecated", FutureWarning)
            yield
    finally:
        log.setLevel(level)


def export_policy(run, out: str | Path) -> Path:
    """Write the run's policy to ``out``: an ExportedProgram where it ends in ``.pt2``, ONNX where
    it ends in ``.onnx`` (needs onnx and onnxscript). Both take any batch size. Written atomically;
    returns the path."""
    out = Path(out)
    if out.suffix not in FORMATS:
        hint = (
            " (TorchScript is no longer written: torch deprecates torch.jit)" if out.suffix in (".pt", ".pth") else ""
        )
        raise QbinsError(
            f"--out {str(out)!r}: unknown format {out.suffix or '(none)'!r}{hint}: end it in .pt2 or .onnx"
        )
    policy = deployed_policy(run)
    example = torch.zeros(2, run.agent.obs_dim)  # a batch of 2: a batch of 1 would be specialised to 1
    batch = torch.export.Dim("batch")
    with torch.no_grad():
        if out.suffix == ".onnx":
            try:
                import onnx  # noqa: F401
                import onnxscript  # noqa: F401
            except ImportError:
                raise QbinsError(
                    f'--out {str(out)!r}: ONNX export needs onnx and onnxscript (pip install -e ".[export]")'
                ) from None
            with _quiet_exporter():
                program = torch.onnx.export(
                    policy, (example,), input_names=["obs"], output_names=["action"],
                    dynamic_shapes={"obs": {0: batch}}, dynamo=True, verbose=False,
                )  # fmt: skip

            def write(tmp):
                program.save(tmp)
        else:
            program = torch.export.export(policy, (example,), dynamic_shapes={"obs": {0: batch}})

            def write(tmp):  # through a buffer: torch.export.save expects a file name ending in .pt2
                buf = BytesIO()
                torch.export.save(program, buf)
                Path(tmp).write_bytes(buf.getvalue())

        io.write_atomic(out, write)
    return out
