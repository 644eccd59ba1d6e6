"""Agent updates as one pure function of named tensors, compiled and/or vmapped over seeds.

Module-level compilation gains nothing here: ``zero_grad``, ``backward`` and ``optimizer.step``
break the graph. So the whole update — targets, gradients (``torch.func.grad``), Adam, the
actor's gradient through a frozen critic, Polyak averaging — is one function of a dict of
tensors ``T`` (every parameter and buffer of the agent by its ``named_parameters`` name, and
each parameter's Adam state under ``"<optimizer>/<name>/<field>"``), which it updates in place.

- One agent (``CompiledUpdate``, ``CompiledSACUpdate``): ``T`` holds the agent's own tensors
  and ``torch.optim.Adam``'s own state (``exp_avg``, ``exp_avg_sq``, ``step``), so checkpoints
  and the eager ``torch.optim`` update stay interchangeable.
- A population of S agents (``PopulationUpdate``): every tensor of ``T`` is stacked along a new
  leading seed axis, (S, ...); each agent's parameters, buffers and Adam state become views of
  its slice (so acting, evaluation and checkpoints work on each agent as before), and the update
  is ``torch.func.vmap`` of the same function: the seed axis joins the ensemble axis, one matmul
  per layer for every seed and member. Random draws are made outside, per seed, and passed in.

Adam is written out exactly as PyTorch's: p -= lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Sequence
from functools import partial

import torch
from torch import Tensor, nn
from torch.func import functional_call, grad, vmap

from qbins.buffer import Batch
from qbins.errors import QbinsError

ADAM_FIELDS = ("exp_avg", "exp_avg_sq", "step")


class _Method(nn.Module):
    """Call ``module.<path>`` (e.g. ``critic.loss``) through ``functional_call``, which only calls ``forward``."""

    def __init__(self, module: nn.Module, path: str):
        super().__init__()
        self.m, self.path = module, path

    def forward(self, *args):
        fn = self.m
        for part in self.path.split("."):
            fn = getattr(fn, part)
        return fn(*args)


def _adam_state(opt: torch.optim.Optimizer, params: Sequence[Tensor]) -> None:
    """Create ``torch.optim.Adam``'s state for parameters that have not been stepped yet."""
    for p in params:
        if not opt.state[p]:
            opt.state[p] = {
                "step": torch.zeros((), dtype=torch.float32, device=p.device),
                "exp_avg": torch.zeros_like(p),
                "exp_avg_sq": torch.zeros_like(p),
            }


class Layout:
    """Names of an agent's tensors: module tensors (for ``functional_call``), each optimizer's
    parameters, and the Adam state keys; the same for every agent built from one config."""

    def __init__(self, agent: nn.Module, optimizers: Sequence[str], batched: bool = False):
        self.agent, self.batched = agent, batched  # batched: T has a leading seed axis, under vmap
        params = dict(agent.named_parameters())
        self.module_names = [*params, *dict(agent.named_buffers())]
        by_id = {id(p): n for n, p in params.items()}
        self.opt_params: dict[str, list[str]] = {}
        self.hyper: dict[str, tuple[float, float, float]] = {}
        for attr in optimizers:
            opt = getattr(agent, attr)
            self.opt_params[attr] = [by_id[id(p)] for g in opt.param_groups for p in g["params"]]
            self.hyper[attr] = (opt.defaults["lr"], *opt.defaults["betas"], opt.defaults["eps"])
        # made here, not while tracing (dynamo refuses modules created inside the compiled function)
        # Polyak pairs (target name, online name) per online module with a ``<module>_target`` copy
        self.targets = {
            m: [(f"{m}_target.{n[len(m) + 1 :]}", n) for n in self.opt_params.get(f"{m}_opt", ())]
            for m in ("critic", "actor")
            if getattr(agent, f"{m}_target", None) is not None  # CrossQ: no critic target
        }
        paths = ("_target", "critic.loss", "critic.q_value", "actor", "actor.sample")
        if agent.cfg.crossq:
            paths += ("_target_inputs", "critic.joint_loss", "critic.track")
        self.methods = {p: _Method(agent, p) for p in paths}

    def tensors(self, agent: nn.Module) -> dict[str, Tensor]:
        """``agent``'s tensors by name (live: in-place writes reach the agent and its optimizers)."""
        out = {**dict(agent.named_parameters()), **dict(agent.named_buffers())}
        for attr, names in self.opt_params.items():
            opt = getattr(agent, attr)
            _adam_state(opt, [out[n] for n in names])
            for n in names:
                for f in ADAM_FIELDS:
                    out[f"{attr}/{n}/{f}"] = opt.state[out[n]][f]
        return out

    # --- functional pieces of an update, on one agent's T (batched under vmap) -------------------
    def call(self, T: dict[str, Tensor], path: str, *args):
        """``agent.<path>(*args)`` computed with the tensors of ``T``."""
        return functional_call(self.methods[path], {f"m.{n}": T[n] for n in self.module_names}, args)

    def objective(self, path: str, wrt: dict[str, Tensor], T: dict[str, Tensor], *args):
        """``agent.<path>(*args)`` as a function of the parameters ``wrt`` (the rest frozen), for ``grad``."""
        frozen = {n: T[n].detach() for n in self.module_names}
        return self.call({**frozen, **wrt}, path, *args)

    def params(self, T: dict[str, Tensor], attr: str) -> dict[str, Tensor]:
        return {n: T[n] for n in self.opt_params[attr]}

    def adam(self, T: dict[str, Tensor], attr: str, grads: dict[str, Tensor]) -> None:
        lr, b1, b2, eps = self.hyper[attr]
        if "lr_scale" in T and attr != "alpha_opt":  # the lr_end_scale schedule (the temperature's lr stays)
            lr = lr * T["lr_scale"]
        for n in self.opt_params[attr]:
            p, g = T[n], grads[n]
            m, v, step = (T[f"{attr}/{n}/{f}"] for f in ADAM_FIELDS)
            step.add_(1.0)
            if self.batched:  # in-place lerp_ / addcmul_ have no vmap batching rule (a slow per-seed fallback)
                m.copy_(torch.lerp(m, g, 1.0 - b1))
                v.copy_(torch.addcmul(v * b2, g, g, value=1.0 - b2))
            else:
                m.lerp_(g, 1.0 - b1)
                v.mul_(b2).addcmul_(g, g, value=1.0 - b2)
            bc1 = 1.0 - b1**step
            bc2 = 1.0 - b2**step
            p.sub_(lr / bc1 * m / (v.sqrt() / bc2.sqrt() + eps))

    def polyak(self, T: dict[str, Tensor], online: str, tau: float) -> None:
        """theta_target <- (1 - tau) theta_target + tau theta_online, for ``<online>_target``."""
        for target, n in self.targets.get(online, ()):
            t = T[target]
            t.copy_(torch.lerp(t, T[n], tau)) if self.batched else t.lerp_(T[n], tau)


def deterministic_step(L: Layout, tau: float, T, *fields_noise, do_actor: bool):
    """One update of a ``DeterministicAgent`` (ce, kl, td3, ctd4) on ``T``, in place; returns its metrics.
    ``fields_noise``: the batch's fields (``Batch`` order), then the target smoothing noise."""
    *fields, noise = fields_noise
    batch = Batch(*fields)
    obs, act = batch.obs, batch.act
    with torch.no_grad():
        target = L.call(T, "_target", batch, noise)

    def critic_objective(wrt):
        loss, metrics = L.objective("critic.loss", wrt, T, obs, act, target)
        return loss, (loss.detach(), metrics)

    grads, (loss, metrics) = grad(critic_objective, has_aux=True)(L.params(T, "critic_opt"))
    with torch.no_grad():
        L.adam(T, "critic_opt", grads)
    metrics = {**metrics, "critic_loss": loss}
    if do_actor:

        def actor_objective(wrt):
            loss = -L.objective("critic.q_value", {}, T, obs, L.objective("actor", wrt, T, obs)).mean()
            return loss, loss.detach()

        agrads, actor_loss = grad(actor_objective, has_aux=True)(L.params(T, "actor_opt"))
        with torch.no_grad():
            L.adam(T, "actor_opt", agrads)
            L.polyak(T, "critic", tau)
            L.polyak(T, "actor", tau)
        metrics["actor_loss"] = actor_loss
    return metrics


def sac_step(L: Layout, tau: float, T, *fields_eps, do_actor=True):
    """One update of a ``SACAgent`` on ``T``: temperature, critics, actor, Polyak (the new temperature
    used); without ``do_actor`` (a step delayed by ``policy_delay``) the critics and Polyak only.
    ``fields_eps``: the batch's fields (``Batch`` order), then ``eps_pi``, ``eps_next``, ``eps_mid``."""
    *fields, eps_pi, eps_next, eps_mid = fields_eps
    batch = Batch(*fields)
    obs, act = batch.obs, batch.act
    a = L.agent
    with torch.no_grad():
        log_alpha = T["log_alpha"]
        if do_actor:
            log_prob = L.call(T, "actor.sample", obs, eps_pi)[1]
            alpha_grad = -(log_prob + a.target_entropy).mean()  # d/d log_alpha of the temperature loss
            alpha_loss = -(log_alpha * (log_prob + a.target_entropy)).mean()
            L.adam(T, "alpha_opt", {"log_alpha": alpha_grad})
        alpha = log_alpha.exp()
        if a.cfg.crossq:  # the target comes from the online critic's joint pass (Critic.joint_loss)
            inputs = L.call(T, "_target_inputs", batch, alpha, eps_next, eps_mid)
        else:
            target = L.call(T, "_target", batch, alpha, eps_next, eps_mid)

    def critic_objective(wrt):
        if a.cfg.crossq:
            loss, metrics, stats = L.objective("critic.joint_loss", wrt, T, obs, act, *inputs)
            return loss, (loss.detach(), metrics, stats)
        loss, metrics = L.objective("critic.loss", wrt, T, obs, act, target)
        return loss, (loss.detach(), metrics, ())

    def actor_objective(wrt):
        act_pi, lp = L.objective("actor.sample", wrt, T, obs, eps_pi)
        loss = (alpha * lp - L.objective("critic.q_value", {}, T, obs, act_pi)).mean()
        return loss, loss.detach()

    grads, (loss, metrics, stats) = grad(critic_objective, has_aux=True)(L.params(T, "critic_opt"))
    with torch.no_grad():
        L.adam(T, "critic_opt", grads)
        if stats:
            L.call(T, "critic.track", stats)
    if not do_actor:
        with torch.no_grad():
            L.polyak(T, "critic", tau)
        return {**metrics, "critic_loss": loss, "alpha": alpha}
    agrads, actor_loss = grad(actor_objective, has_aux=True)(L.params(T, "actor_opt"))
    with torch.no_grad():
        L.adam(T, "actor_opt", agrads)
        L.polyak(T, "critic", tau)
    return {
        **metrics,
        "critic_loss": loss,
        "actor_loss": actor_loss,
        "alpha": alpha,
        "alpha_loss": alpha_loss,
        "entropy": -log_prob.mean(),
    }


def _allow_many_graphs() -> None:
    # Dynamo caches per code object, guarding on the closure: every new agent in a process adds
    # entries, and past the default limit (8) it silently falls back to eager. Studies and
    # benchmarks build many agents per process, so allow more.
    cfg = torch._dynamo.config
    cfg.cache_size_limit = max(cfg.cache_size_limit, 512)
    cfg.accumulated_cache_size_limit = max(cfg.accumulated_cache_size_limit, 4096)


class _Compiled:
    """The update of one agent or a population: ``T``, the step function per static flag, compile
    time measured apart; falls back to the uncompiled function when no compiler works."""

    def __init__(self, agent, step: Callable, optimizers: Sequence[str], compile: bool, population=None):
        """``population``: the agents whose stacked tensors the vmapped step updates (``agent`` first)."""
        self.agent, self.compile = agent, compile
        self.batched = batched = population is not None
        self.layout = Layout(agent, optimizers, batched)
        self.T = stack_agents(population, self.layout) if batched else self.layout.tensors(agent)
        self._step = partial(step, self.layout, agent.cfg.tau)
        if compile:
            _allow_many_graphs()
        if batched:  # vmap's per-op fallback warnings (e.g. prims::fma while compiling) say nothing to a user
            torch._C._functorch._set_vmap_fallback_warning_enabled(False)
        self.fns: dict[tuple, Callable] = {}
        self.compile_time_s = 0.0

    def _fn(self, flag: bool, absent: tuple[bool, ...], eager: bool = False) -> Callable:
        """The step for the static actor flag; ``absent``: which inputs are None (a one-step batch's
        n-step fields), which vmap must not map over."""
        fn = partial(self._step, do_actor=flag)
        if self.batched:
            fn = vmap(fn, in_dims=(0, *(None if a else 0 for a in absent)))
        return fn if eager or not self.compile else torch.compile(fn, fullgraph=True, dynamic=False)

    def _call(self, flag: bool, *args) -> dict[str, Tensor]:
        key = (flag, tuple(a is None for a in args))
        first = key not in self.fns
        if first:
            self.fns[key] = self._fn(*key)
        t0 = time.perf_counter()
        try:
            out = self.fns[key](self.T, *args)
        except Exception as e:  # no working compiler here: same maths, uncompiled
            if not self.compile:
                raise
            warnings.warn(
                f"torch.compile is unavailable ({type(e).__name__}: {e}); running the update eagerly", stacklevel=3
            )
            self.compile = False
            self.fns = {key: self._fn(*key, eager=True)}
            out = self.fns[key](self.T, *args)
        if first:
            self.compile_time_s += time.perf_counter() - t0
        return out


class CompiledUpdate(_Compiled):
    """``update`` of a ``DeterministicAgent`` (ce, kl, td3, ctd4)."""

    def __init__(self, agent, compile: bool = True):
        super().__init__(agent, deterministic_step, ("critic_opt", "actor_opt"), compile)

    def __call__(self, batch: Batch, noise: Tensor, do_actor: bool) -> dict[str, Tensor]:
        return self._call(do_actor, *batch, noise)


class CompiledSACUpdate(_Compiled):
    """``update`` of a ``SACAgent``."""

    def __init__(self, agent, compile: bool = True):
        super().__init__(agent, sac_step, ("alpha_opt", "critic_opt", "actor_opt"), compile)

    def __call__(
        self, batch: Batch, eps_pi: Tensor, eps_next: Tensor, do_actor: bool = True, eps_mid: Tensor | None = None
    ) -> dict[str, Tensor]:
        return self._call(do_actor, *batch, eps_pi, eps_next, eps_mid)


def stack_agents(agents: Sequence[nn.Module], layout: Layout) -> dict[str, Tensor]:
    """Stack the agents' tensors along a new seed axis, (S, ...), and make each agent's parameters,
    buffers and Adam state views of its slice: writes to the stack reach every agent."""
    per_agent = [layout.tensors(a) for a in agents]
    T = {k: torch.stack([t[k].detach() for t in per_agent]) for k in per_agent[0]}
    for i, (agent, t) in enumerate(zip(agents, per_agent)):
        for k, v in t.items():
            if "/" not in k:
                v.data = T[k][i]
        for attr, names in layout.opt_params.items():
            opt, params = getattr(agent, attr), dict(agent.named_parameters())
            for n in names:
                opt.state[params[n]] = {f: T[f"{attr}/{n}/{f}"][i] for f in ADAM_FIELDS}
    return T


class PopulationUpdate(_Compiled):
    """The update of S agents of one config (seeds aside) as one vmapped function over the seed axis.

    ``__call__`` takes each agent's inputs (its batch and random draws, as its ``update_inputs``
    returns them) and returns metrics with a leading seed axis, (S,)."""

    def __init__(self, agents: Sequence[nn.Module], compile: bool):
        first = agents[0]
        for a in agents[1:]:
            if type(a) is not type(first) or a.cfg.replace(seed=first.cfg.seed) != first.cfg:
                raise QbinsError("a population needs agents of one config that differ only in their seed")
        step = sac_step if hasattr(first, "log_alpha") else deterministic_step
        opts = ("alpha_opt", "critic_opt", "actor_opt") if step is sac_step else ("critic_opt", "actor_opt")
        super().__init__(first, step, opts, compile, population=agents)

    def __call__(
        self, inputs: Sequence[tuple[tuple[Tensor, ...], bool]], flag: bool | None = None
    ) -> dict[str, Tensor]:
        """``flag``: whether the actor and targets update (default: the first seed's); the loop passes
        the running seeds' flag, as a stopped seed's inputs must not decide it."""
        flag = inputs[0][1] if flag is None else flag
        args = [None if xs[0] is None else torch.stack(xs) for xs in zip(*(i[0] for i in inputs))]  # (S, B, ...)
        with torch.autocast(self.agent.device.type, dtype=torch.bfloat16, enabled=self.agent.precision == "bf16"):
            return self._call(flag, *args)
