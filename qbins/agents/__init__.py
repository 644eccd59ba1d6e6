"""Agent registry: name -> how to build it and its default hyperparameters."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from qbins.agents.base import Agent
from qbins.agents.deterministic import DeterministicAgent
from qbins.agents.sac import SACAgent
from qbins.config import Config
from qbins.critics import CategoricalCritic, GaussianCritic, ScalarCritic
from qbins.errors import QbinsError
from qbins.fastpath import decide_precision

# Config keys that only one family of critic or actor reads (every other key is read by all agents).
CATEGORICAL_KEYS = frozenset(
    {
        "num_atoms",
        "v_max",
        "target",
        "loss",
        "hl_gauss_sigma",
        "twin_reduce",
        "critic_init",
        "critic_init_value",
        "support",
        "support_reach",
    }
)
GAUSSIAN_KEYS = frozenset({"fusion"})
DETERMINISTIC_KEYS = frozenset({"exploration", "exploration_noise", "policy_delay", "target_noise", "noise_clip"})
SAC_KEYS = frozenset({"alpha_lr", "init_alpha", "target_entropy"})


@dataclass(frozen=True)
class AgentSpec:
    name: str
    paper: str
    build: Callable[[Config, int, int], Agent]
    defaults: dict[str, Any] = field(default_factory=dict)
    critic: str = "categorical"  # categorical, scalar or gaussian
    actor: str = "deterministic"  # deterministic or sac

    def uses(self, key: str, cfg: Config | None = None) -> bool:
        """Whether this agent reads config ``key`` (given ``cfg``, also the keys one setting switches off)."""
        own = {"categorical": CATEGORICAL_KEYS, "gaussian": GAUSSIAN_KEYS}.get(self.critic, frozenset())
        own |= DETERMINISTIC_KEYS if self.actor == "deterministic" else SAC_KEYS
        if key in (CATEGORICAL_KEYS | GAUSSIAN_KEYS | DETERMINISTIC_KEYS | SAC_KEYS) - own:
            return False
        if cfg is not None:
            off = {
                "twin_reduce": cfg.n_critics == 1,
                "hl_gauss_sigma": cfg.target != "hl_gauss",
                "critic_init_value": cfg.critic_init != "neutral",
                "support_reach": cfg.support != "auto",
                "noise_clip": cfg.target_noise == 0,
            }
            return not off.get(key, False)
        return True


def users_of(key: str) -> list[str]:
    """The agents that read config ``key``."""
    return [name for name, spec in AGENTS.items() if spec.uses(key)]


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


_DELAYED = dict(policy_delay=2, target_noise=0.2, noise_clip=0.5)
_SINGLE = dict(n_critics=1, policy_delay=1, target_noise=0.0)
# The recommended classification agent: see README "Agents" and docs/critic-ablation.md.
RECOMMENDED = dict(
    target="hl_gauss", n_critics=2, twin_reduce="min", critic_init="neutral", layer_norm=True, **_DELAYED
)
AGENTS: dict[str, AgentSpec] = {
    "ce": AgentSpec("ce", "Kim 2025 (StopRegressing-CE)", _classification, dict(loss="ce", target="c51", **_SINGLE)),
    "kl": AgentSpec("kl", "Kim 2025 (StopRegressing-KL)", _classification, dict(loss="kl", target="c51", **_SINGLE)),
    "hlgauss": AgentSpec(
        "hlgauss",
        "Farebrother et al. 2024 (Stop Regressing, HL-Gauss)",
        _classification,
        dict(loss="ce", target="hl_gauss", **_SINGLE),
    ),
    "ce_plus": AgentSpec(
        "ce_plus",
        "qbins: HL-Gauss + twin min + smoothing + neutral start + LayerNorm",
        _classification,
        dict(loss="ce", **RECOMMENDED),
    ),
    "sac": AgentSpec(
        "sac",
        "Haarnoja et al. 2018 (SAC v2)",
        _sac,
        dict(n_critics=2, policy_delay=1, target_noise=0.0),
        "scalar",
        "sac",
    ),
    "td3": AgentSpec("td3", "Fujimoto et al. 2018 (TD3)", _td3, dict(n_critics=2, **_DELAYED), "scalar"),
    "ctd4": AgentSpec("ctd4", "Valencia et al. 2024 (CTD4)", _ctd4, dict(n_critics=3, **_DELAYED), "gaussian"),
    # the CTD4 authors' own learning rates (actor 1e-4, critic 1e-3) instead of Table 2's 3e-4
    "ctd4_authors": AgentSpec(
        "ctd4_authors",
        "Valencia et al. 2024 (CTD4, authors' lrs)",
        _ctd4,
        dict(n_critics=3, actor_lr=1e-4, critic_lr=1e-3, **_DELAYED),
        "gaussian",
    ),
}


def get_agent_spec(name: str) -> AgentSpec:
    if name not in AGENTS:
        raise QbinsError(f"unknown agent {name!r}: allowed {', '.join(AGENTS)}")
    return AGENTS[name]


def build_agent(cfg: Config, obs_dim: int, act_dim: int) -> Agent:
    """Build the agent named by ``cfg.agent`` for the given observation/action sizes.

    ``compile=true`` compiles its update here; ``compile=auto`` is resolved by the training loop,
    which knows the run's length (``qbins.fastpath.decide_compile``). ``precision=bf16`` falls
    back to fp32, with a warning, where bf16 matmuls are slower than fp32 ones."""
    agent = get_agent_spec(cfg.agent).build(cfg, obs_dim, act_dim).to(cfg.device)
    agent.precision, agent.precision_reason = decide_precision(cfg.precision, cfg.device)
    if agent.precision != cfg.precision:
        warnings.warn(agent.precision_reason, stacklevel=2)
    if cfg.compile is True:
        agent.enable_compile()
    return agent
