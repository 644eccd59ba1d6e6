"""Building agents: a critic component (categorical, scalar, Gaussian) under an actor family's update
rule (deterministic with delay and smoothing, or SAC's squashed Gaussian with entropy tuning).

The registry itself (names, defaults, which keys each agent reads) is data in ``qbins.registry``."""

from __future__ import annotations

import warnings

from qbins.agents.base import Agent
from qbins.agents.deterministic import DeterministicAgent
from qbins.agents.sac import SACAgent
from qbins.config import Config
from qbins.critics import CategoricalCritic, GaussianCritic, ScalarCritic
from qbins.fastpath import decide_precision
from qbins.registry import (  # noqa: F401  (re-exported: the registry's public names)
    AGENTS,
    CATEGORICAL_KEYS,
    DETERMINISTIC_KEYS,
    GAUSSIAN_KEYS,
    RECOMMENDED,
    SAC_KEYS,
    AgentSpec,
    get_agent_spec,
    users_of,
)


def _categorical(cfg: Config, obs_dim: int, act_dim: int) -> CategoricalCritic:
    critic = CategoricalCritic(
        obs_dim,
        act_dim,
        cfg.hidden,
        cfg.v_min,
        cfg.v_max,
        cfg.num_atoms,
        loss=cfg.loss,
        target=cfg.target,
        sigma_ratio=cfg.hl_gauss_sigma,
        members=cfg.n_critics,
        twin_reduce=cfg.twin_reduce,
        layer_norm=cfg.layer_norm,
        **_renorm(cfg),
    )
    if cfg.critic_init == "neutral":
        critic.init_neutral(cfg.critic_init_value)
    return critic


def _renorm(cfg: Config) -> dict:
    """The critic network's options: CrossQ's BatchRenorm critic, behind a SAC actor (the only one
    that drops its target network); Simba's residual blocks (``critic_blocks``)."""
    crossq = cfg.crossq and get_agent_spec(cfg.agent).actor == "sac"
    net = {"batch_renorm": True, "renorm_warmup": cfg.renorm_warmup} if crossq else {}
    return {**net, "blocks": cfg.critic_blocks} if cfg.critic_blocks else net


def _scalar(cfg: Config, obs_dim: int, act_dim: int) -> ScalarCritic:
    # the actor maximises Q_1 behind a deterministic actor (TD3), min_j Q_j behind SAC's
    reduce = "first" if get_agent_spec(cfg.agent).actor == "deterministic" else "min"
    critic = ScalarCritic(obs_dim, act_dim, cfg.hidden, cfg.n_critics, reduce, cfg.layer_norm, **_renorm(cfg))
    if cfg.critic_init == "neutral":
        critic.init_neutral(cfg.critic_init_value)
    return critic


def _gaussian(cfg: Config, obs_dim: int, act_dim: int) -> GaussianCritic:
    return GaussianCritic(obs_dim, act_dim, cfg.hidden, cfg.n_critics, cfg.fusion, cfg.layer_norm, **_renorm(cfg))


# An agent is an actor family's update rule over a critic component: any pair composes.
CRITICS = {"categorical": _categorical, "scalar": _scalar, "gaussian": _gaussian}
ACTORS: dict[str, type[Agent]] = {"deterministic": DeterministicAgent, "sac": SACAgent}


def build_agent(cfg: Config, obs_dim: int, act_dim: int) -> Agent:
    """Build the agent named by ``cfg.agent`` for the given observation/action sizes.

    ``compile=true`` compiles its update here; ``compile=auto`` is resolved by the training loop,
    which knows the run's length (``qbins.fastpath.decide_compile``). ``precision=bf16`` falls
    back to fp32, with a warning, where bf16 matmuls are slower than fp32 ones."""
    spec = get_agent_spec(cfg.agent)
    critic = CRITICS[spec.critic](cfg, obs_dim, act_dim)
    agent = ACTORS[spec.actor](cfg, obs_dim, act_dim, critic).to(cfg.device)
    agent.precision, agent.precision_reason = decide_precision(cfg.precision, cfg.device)
    if agent.precision != cfg.precision:
        warnings.warn(agent.precision_reason, stacklevel=2)
    if cfg.compile is True:
        agent.enable_compile()
    return agent
