"""Agent updates as one pure function under ``torch.compile`` (deterministic agents and SAC).

Module-level compilation gains nothing here: ``zero_grad``, ``backward`` and ``optimizer.step``
break the graph. So the whole update — targets, gradients (``torch.func.grad``), Adam, the
actor's gradient through a frozen critic, Polyak averaging — is one function compiled with
``fullgraph=True``. It reads and writes the same tensors as the eager path: module parameters
and ``torch.optim.Adam``'s own state (``exp_avg``, ``exp_avg_sq``, ``step``), so checkpoints and
the eager update stay interchangeable. Random draws are made outside and passed in, so both
paths consume the RNG alike. Adam is written out exactly as PyTorch's:
p -= lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps).
"""

from __future__ import annotations

import time
import warnings

import torch
from torch import Tensor, nn
from torch.func import functional_call, grad

from qbins.buffer import Batch
from qbins.functional.polyak import polyak_update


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


def _adam(params, grads, state, opt: torch.optim.Optimizer) -> None:
    lr, (b1, b2), eps = opt.defaults["lr"], opt.defaults["betas"], opt.defaults["eps"]
    for p, g, (m, v, step) in zip(params, grads, state):
        step.add_(1.0)
        m.lerp_(g, 1.0 - b1)
        v.mul_(b2).addcmul_(g, g, value=1.0 - b2)
        bc1 = 1.0 - b1**step
        bc2 = 1.0 - b2**step
        p.sub_(lr / bc1 * m / (v.sqrt() / bc2.sqrt() + eps))


class _Net:
    """A module's parameters as a name -> tensor dict (prefixed for a ``_Method`` wrapper), plus Adam state."""

    def __init__(self, module: nn.Module, opt: torch.optim.Optimizer, prefix: str = "m."):
        self.opt, self.prefix = opt, prefix
        self.names = [n for n, _ in module.named_parameters()]
        self.params = [p for _, p in module.named_parameters()]
        self.buffers = {f"{prefix}{k}": v for k, v in module.named_buffers()}
        self.state = _adam_state(opt, self.params)

    def live(self) -> dict[str, Tensor]:
        return dict(zip(self.names, self.params))

    def frozen(self) -> dict[str, Tensor]:
        """Detached parameters and buffers, keyed for a ``_Method`` call: no gradient reaches them."""
        return {**{f"{self.prefix}{n}": p.detach() for n, p in zip(self.names, self.params)}, **self.buffers}

    def keyed(self, params: dict[str, Tensor]) -> dict[str, Tensor]:
        return {**{f"{self.prefix}{k}": v for k, v in params.items()}, **self.buffers}

    def step(self, grads: dict[str, Tensor]) -> None:
        _adam(self.params, [grads[n] for n in self.names], self.state, self.opt)


class _Compiled:
    """Holds the compiled function; compile time is measured apart; falls back when no compiler works."""

    def __init__(self, agent, compile: bool):
        self.agent = agent
        self.critic = _Net(agent.critic, agent.critic_opt)
        self._loss, self._q = _Method(agent.critic, "loss"), _Method(agent.critic, "q_value")
        if compile:
            # Dynamo caches per code object, guarding on ``self``: every new agent in a process adds
            # entries, and past the default limit (8) it silently falls back to eager. Studies and
            # benchmarks build many agents per process, so allow more.
            cfg = torch._dynamo.config
            cfg.cache_size_limit = max(cfg.cache_size_limit, 512)
            cfg.accumulated_cache_size_limit = max(cfg.accumulated_cache_size_limit, 4096)
        self.fn = torch.compile(self._step, fullgraph=True, dynamic=False) if compile else self._step
        self.compile_time_s = 0.0
        self._seen: set = set()

    def _critic_objective(self, params, obs, act, target):
        loss, metrics = functional_call(self._loss, self.critic.keyed(params), (obs, act, target))
        return loss, (loss.detach(), metrics)

    def _step(self, *args):
        raise NotImplementedError

    def _call(self, key, *args) -> dict[str, Tensor]:
        first = key not in self._seen
        t0 = time.perf_counter()
        try:
            out = self.fn(*args)
        except Exception as e:  # no working compiler here: same maths, uncompiled
            if self.fn == self._step:
                raise
            warnings.warn(
                f"torch.compile is unavailable ({type(e).__name__}: {e}); running the update eagerly", stacklevel=3
            )
            self.fn = self._step
            out = self.fn(*args)
        if first:
            self._seen.add(key)
            self.compile_time_s += time.perf_counter() - t0
        return out


class CompiledUpdate(_Compiled):
    """``update`` of a ``DeterministicAgent`` (ce, kl, td3, ctd4)."""

    def __init__(self, agent, compile: bool = True):
        self.actor = _Net(agent.actor, agent.actor_opt, prefix="")
        super().__init__(agent, compile)

    def _actor_objective(self, params, frozen_critic, obs):
        act = functional_call(self.agent.actor, params, (obs,))
        loss = -functional_call(self._q, frozen_critic, (obs, act)).mean()
        return loss, loss.detach()

    def _step(self, obs, act, reward, next_obs, terminated, rtg, noise, do_actor: bool):
        a = self.agent
        with torch.no_grad():
            target = a._target(Batch(obs, act, reward, next_obs, terminated, rtg), noise)
        grads, (loss, metrics) = grad(self._critic_objective, has_aux=True)(self.critic.live(), obs, act, target)
        with torch.no_grad():
            self.critic.step(grads)
        metrics = {**metrics, "critic_loss": loss}
        if do_actor:
            agrads, actor_loss = grad(self._actor_objective, has_aux=True)(self.actor.live(), self.critic.frozen(), obs)
            with torch.no_grad():
                self.actor.step(agrads)
                polyak_update(a.critic, a.critic_target, a.cfg.tau)
                polyak_update(a.actor, a.actor_target, a.cfg.tau)
            metrics["actor_loss"] = actor_loss
        return metrics

    def __call__(self, batch: Batch, noise: Tensor, do_actor: bool) -> dict[str, Tensor]:
        return self._call(do_actor, *batch, noise, do_actor)


class CompiledSACUpdate(_Compiled):
    """``update`` of a ``SACAgent``, in SB3's order: temperature, critics, actor, Polyak."""

    def __init__(self, agent, compile: bool = True):
        self.actor = _Net(agent.actor, agent.actor_opt)
        self.alpha_state = _adam_state(agent.alpha_opt, [agent.log_alpha])
        self._sample = _Method(agent.actor, "sample")
        super().__init__(agent, compile)

    def _actor_objective(self, params, frozen_critic, obs, eps, alpha):
        act, log_prob = functional_call(self._sample, self.actor.keyed(params), (obs, eps))
        loss = (alpha * log_prob - functional_call(self._q, frozen_critic, (obs, act))).mean()
        return loss, (loss.detach(), log_prob.detach())

    def _step(self, obs, act, reward, next_obs, terminated, rtg, eps_pi, eps_next):
        a = self.agent
        batch = Batch(obs, act, reward, next_obs, terminated, rtg)
        with torch.no_grad():
            log_prob = a.actor.sample(obs, eps_pi)[1]
            alpha_grad = -(log_prob + a.target_entropy).mean()  # d/d log_alpha of the temperature loss
            alpha_loss = -(a.log_alpha * (log_prob + a.target_entropy)).mean()
            _adam([a.log_alpha], [alpha_grad], self.alpha_state, a.alpha_opt)
            alpha = a.log_alpha.exp()
            target = a._target(batch, alpha, eps_next)
        grads, (loss, metrics) = grad(self._critic_objective, has_aux=True)(self.critic.live(), obs, act, target)
        with torch.no_grad():
            self.critic.step(grads)
        agrads, (actor_loss, _) = grad(self._actor_objective, has_aux=True)(
            self.actor.live(), self.critic.frozen(), obs, eps_pi, alpha
        )
        with torch.no_grad():
            self.actor.step(agrads)
            polyak_update(a.critic, a.critic_target, a.cfg.tau)
        return {
            **metrics,
            "critic_loss": loss,
            "actor_loss": actor_loss,
            "alpha": alpha,
            "alpha_loss": alpha_loss,
            "entropy": -log_prob.mean(),
        }

    def __call__(self, batch: Batch, eps_pi: Tensor, eps_next: Tensor) -> dict[str, Tensor]:
        return self._call(True, *batch, eps_pi, eps_next)
