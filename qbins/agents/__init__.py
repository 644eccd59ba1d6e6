"""Agent registry: name -> how to build it and its default hyperparameters."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from qbins.agents.base import Agent
from qbins.agents.deterministic import DeterministicAgent
from qbins.agents.sac import SACAgent
from qbins.config import Config
from qbins.critics import CategoricalCritic, GaussianCritic, ScalarCritic
from qbins.errors import QbinsError


@dataclass(frozen=True)
class AgentSpec:
    name: str
    paper: str
    build: Callable[[Config, int, int], Agent]
    defaults: dict[str, Any] = field(default_factory=dict)


def _classification(loss: str) -> Callable[[Config, int, int], Agent]:
    def build(cfg: Config, obs_dim: int, act_dim: int) -> Agent:
        critic = CategoricalCritic(obs_dim, act_dim, cfg.hidden, cfg.v_min, cfg.v_max, cfg.num_atoms, loss)
        return DeterministicAgent(cfg, obs_dim, act_dim, critic)

    return build


def _td3(cfg: Config, obs_dim: int, act_dim: int) -> Agent:
    critic = ScalarCritic(obs_dim, act_dim, cfg.hidden, cfg.n_critics, actor_reduce="first")
    return DeterministicAgent(cfg, obs_dim, act_dim, critic)


def _ctd4(cfg: Config, obs_dim: int, act_dim: int) -> Agent:
    critic = GaussianCritic(obs_dim, act_dim, cfg.hidden, cfg.n_critics, cfg.fusion)
    return DeterministicAgent(cfg, obs_dim, act_dim, critic)


def _sac(cfg: Config, obs_dim: int, act_dim: int) -> Agent:
    critic = ScalarCritic(obs_dim, act_dim, cfg.hidden, cfg.n_critics, actor_reduce="min")
    return SACAgent(cfg, obs_dim, act_dim, critic)


_DELAYED = dict(policy_delay=2, target_noise=0.2, noise_clip=0.5)
AGENTS: dict[str, AgentSpec] = {
    "ce": AgentSpec(
        "ce", "Kim 2025 (StopRegressing-CE)", _classification("ce"), dict(n_critics=1, policy_delay=1, target_noise=0.0)
    ),
    "kl": AgentSpec(
        "kl", "Kim 2025 (StopRegressing-KL)", _classification("kl"), dict(n_critics=1, policy_delay=1, target_noise=0.0)
    ),
    "sac": AgentSpec("sac", "Haarnoja et al. 2018 (SAC v2)", _sac, dict(n_critics=2, policy_delay=1, target_noise=0.0)),
    "td3": AgentSpec("td3", "Fujimoto et al. 2018 (TD3)", _td3, dict(n_critics=2, **_DELAYED)),
    "ctd4": AgentSpec("ctd4", "Valencia et al. 2024 (CTD4)", _ctd4, dict(n_critics=3, **_DELAYED)),
    # the CTD4 authors' own learning rates (actor 1e-4, critic 1e-3) instead of Table 2's 3e-4
    "ctd4_authors": AgentSpec(
        "ctd4_authors",
        "Valencia et al. 2024 (CTD4, authors' lrs)",
        _ctd4,
        dict(n_critics=3, actor_lr=1e-4, critic_lr=1e-3, **_DELAYED),
    ),
}


def get_agent_spec(name: str) -> AgentSpec:
    if name not in AGENTS:
        raise QbinsError(f"unknown agent {name!r}: allowed {', '.join(AGENTS)}")
    return AGENTS[name]


def build_agent(cfg: Config, obs_dim: int, act_dim: int) -> Agent:
    """Build the agent named by ``cfg.agent`` for the given observation/action sizes."""
    agent = get_agent_spec(cfg.agent).build(cfg, obs_dim, act_dim).to(cfg.device)
    if cfg.compile:
        agent.enable_compile()
    return agent
