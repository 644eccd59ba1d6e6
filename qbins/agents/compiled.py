"""The deterministic-actor update (ce, kl, td3, ctd4) as one pure function under ``torch.compile``.

Module-level compilation gains nothing here: ``zero_grad``, ``backward`` and ``optimizer.step``
break the graph. So the whole update — target, critic gradient (``torch.func.grad``), Adam,
actor gradient through a frozen critic, Polyak averaging — is one function compiled with
``fullgraph=True``. It reads and writes the same tensors as the eager path: module parameters
and ``torch.optim.Adam``'s own state (``exp_avg``, ``exp_avg_sq``, ``step``), so checkpoints and
the eager update stay interchangeable. Adam is written out exactly as PyTorch's:
p -= lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps).
"""

from __future__ import annotations

import time
import warnings

import torch
from torch import Tensor, nn
from torch.func import functional_call, grad

from qbins.buffer import Batch


class _Method(nn.Module):
    """Call ``module.<name>`` through ``functional_call`` (which only ever calls ``forward``)."""

    def __init__(self, module: nn.Module, name: str):
        super().__init__()
        self.m, self.name = module, name

    def forward(self, *args):
        return getattr(self.m, self.name)(*args)


def _adam_state(opt: torch.optim.Optimizer, params: list[Tensor]) -> list[tuple[Tensor, Tensor, Tensor]]:
    for p in params:
        if not opt.state[p]:
            opt.state[p] = {
                "step": torch.zeros((), dtype=torch.float32, device=p.device),
                "exp_avg": torch.zeros_like(p),
                "exp_avg_sq": torch.zeros_like(p),
            }
    return [(opt.state[p]["exp_avg"], opt.state[p]["exp_avg_sq"], opt.state[p]["step"]) for p in params]


def _adam(params, grads, state, lr: float, b1: float, b2: float, eps: float) -> None:
    for p, g, (m, v, step) in zip(params, grads, state):
        step.add_(1.0)
        m.lerp_(g, 1.0 - b1)
        v.mul_(b2).addcmul_(g, g, value=1.0 - b2)
        bc1 = 1.0 - b1**step
        bc2 = 1.0 - b2**step
        p.sub_(lr / bc1 * m / (v.sqrt() / bc2.sqrt() + eps))


class CompiledUpdate:
    """``agent.update`` for a ``DeterministicAgent``, compiled; compile time kept apart."""

    def __init__(self, agent, compile: bool = True):
        self.agent = agent
        self.critic_names = [n for n, _ in agent.critic.named_parameters()]
        self.actor_names = [n for n, _ in agent.actor.named_parameters()]
        self.critic_params = [p for _, p in agent.critic.named_parameters()]
        self.actor_params = [p for _, p in agent.actor.named_parameters()]
        self.critic_buffers = dict(agent.critic.named_buffers())
        self.critic_state = _adam_state(agent.critic_opt, self.critic_params)
        self.actor_state = _adam_state(agent.actor_opt, self.actor_params)
        self._loss = _Method(agent.critic, "loss")
        self._q = _Method(agent.critic, "q_value")
        self._actor = agent.actor
        self.fn = torch.compile(self._step, fullgraph=True, dynamic=False) if compile else self._step
        self.compile_time_s = 0.0
        self._compiled: set[bool] = set()

    def _critic_objective(self, params: dict, buffers: dict, obs, act, target):
        loss, metrics = functional_call(
            self._loss, {**{f"m.{k}": v for k, v in params.items()}, **buffers}, (obs, act, target)
        )
        return loss, (loss.detach(), metrics)

    def _actor_objective(self, params: dict, critic: dict, obs):
        act = functional_call(self._actor, params, (obs,))
        loss = -functional_call(self._q, critic, (obs, act)).mean()
        return loss, loss.detach()

    def _step(self, obs, act, reward, next_obs, terminated, rtg, noise, do_actor: bool):
        a, cfg = self.agent, self.agent.cfg
        batch = Batch(obs, act, reward, next_obs, terminated, rtg)
        with torch.no_grad():
            target = a._target(batch, noise)
        buffers = {f"m.{k}": v for k, v in self.critic_buffers.items()}
        critic = dict(zip(self.critic_names, self.critic_params))
        grads, (loss, metrics) = grad(self._critic_objective, has_aux=True)(critic, buffers, obs, act, target)
        opt = a.critic_opt.defaults
        with torch.no_grad():
            _adam(
                self.critic_params,
                [grads[n] for n in self.critic_names],
                self.critic_state,
                opt["lr"],
                *opt["betas"],
                opt["eps"],
            )
        metrics = {**metrics, "critic_loss": loss}
        if do_actor:
            frozen = {**{f"m.{n}": p.detach() for n, p in zip(self.critic_names, self.critic_params)}, **buffers}
            actor = dict(zip(self.actor_names, self.actor_params))
            agrads, actor_loss = grad(self._actor_objective, has_aux=True)(actor, frozen, obs)
            aopt = a.actor_opt.defaults
            with torch.no_grad():
                _adam(
                    self.actor_params,
                    [agrads[n] for n in self.actor_names],
                    self.actor_state,
                    aopt["lr"],
                    *aopt["betas"],
                    aopt["eps"],
                )
                for online, target_net in ((a.critic, a.critic_target), (a.actor, a.actor_target)):
                    for p, tp in zip(online.parameters(), target_net.parameters()):
                        tp.lerp_(p, cfg.tau)
            metrics["actor_loss"] = actor_loss
        return metrics

    def __call__(self, batch: Batch, noise: Tensor, do_actor: bool) -> dict[str, Tensor]:
        first = do_actor not in self._compiled
        t0 = time.perf_counter()
        try:
            out = self.fn(*batch, noise, do_actor)
        except Exception as e:  # no working compiler here: same maths, uncompiled
            if self.fn is self._step:
                raise
            warnings.warn(
                f"torch.compile is unavailable ({type(e).__name__}: {e}); running the update eagerly", stacklevel=2
            )
            self.fn = self._step
            out = self.fn(*batch, noise, do_actor)
        if first:
            self._compiled.add(do_actor)
            self.compile_time_s += time.perf_counter() - t0
        return out
