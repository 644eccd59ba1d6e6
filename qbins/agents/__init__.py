"""Building agents: the builder of each family (classification, td3, ctd4, sac) and ``build_agent``.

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

BUILDERS = {}  # filled below: builder family -> function (cfg, obs_dim, act_dim) -> Agent


def _classification(cfg: Config, obs_dim: int, act_dim: int) -> Agent:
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
    )
    if cfg.critic_init == "neutral":
        critic.init_neutral(cfg.critic_init_value)
    return DeterministicAgent(cfg, obs_dim, act_dim, critic)


def _td3(cfg: Config, obs_dim: int, act_dim: int) -> Agent:
    critic = ScalarCritic(obs_dim, act_dim, cfg.hidden, cfg.n_critics, "first", cfg.layer_norm)
    return DeterministicAgent(cfg, obs_dim, act_dim, critic)


def _ctd4(cfg: Config, obs_dim: int, act_dim: int) -> Agent:
    critic = GaussianCritic(obs_dim, act_dim, cfg.hidden, cfg.n_critics, cfg.fusion, layer_norm=cfg.layer_norm)
    return DeterministicAgent(cfg, obs_dim, act_dim, critic)


def _sac(cfg: Config, obs_dim: int, act_dim: int) -> Agent:
    critic = ScalarCritic(obs_dim, act_dim, cfg.hidden, cfg.n_critics, "min", cfg.layer_norm)
    return SACAgent(cfg, obs_dim, act_dim, critic)


BUILDERS.update(classification=_classification, td3=_td3, ctd4=_ctd4, sac=_sac)


def build_agent(cfg: Config, obs_dim: int, act_dim: int) -> Agent:
    """Build the agent named by ``cfg.agent`` for the given observation/action sizes.

    ``compile=true`` compiles its update here; ``compile=auto`` is resolved by the training loop,
    which knows the run's length (``qbins.fastpath.decide_compile``). ``precision=bf16`` falls
    back to fp32, with a warning, where bf16 matmuls are slower than fp32 ones."""
    agent = BUILDERS[get_agent_spec(cfg.agent).builder](cfg, obs_dim, act_dim).to(cfg.device)
    agent.precision, agent.precision_reason = decide_precision(cfg.precision, cfg.device)
    if agent.precision != cfg.precision:
        warnings.warn(agent.precision_reason, stacklevel=2)
    if cfg.compile is True:
        agent.enable_compile()
    return agent
