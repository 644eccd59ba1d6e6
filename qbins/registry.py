"""The agent registry as data: each agent's name, source, builder family, default settings, and
which config keys it reads. A leaf module: ``qbins.config`` (which resolves a config from an agent's
defaults) and ``qbins.agents`` (which builds agents) both import it, and it imports neither."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from qbins.errors import QbinsError

# Config keys that only one family of critic or actor reads (every other key is read by all agents).
CATEGORICAL_KEYS = frozenset(
    {
        "num_atoms",
        "v_max",
        "target",
        "loss",
        "hl_gauss_sigma",
        "twin_reduce",
        "support",
        "support_reach",
    }
)
# the neutral start: read by categorical and scalar critics (not by the Gaussian one)
INIT_KEYS = frozenset({"critic_init", "critic_init_value"})
GAUSSIAN_KEYS = frozenset({"fusion"})
DETERMINISTIC_KEYS = frozenset({"exploration", "exploration_noise", "target_noise", "noise_clip"})
SAC_KEYS = frozenset({"alpha_lr", "init_alpha", "target_entropy", "target_entropy_scale", "crossq", "renorm_warmup"})


@dataclass(frozen=True)
class AgentSpec:
    """An agent is composed of a critic and an actor (``qbins.agents.build_agent``): any critic kind
    with either actor, its defaults layered over qbins's (``qbins.config.resolve``)."""

    name: str
    paper: str
    defaults: dict[str, Any] = field(default_factory=dict)
    critic: str = "categorical"  # categorical, scalar or gaussian (qbins.agents.CRITICS)
    actor: str = "deterministic"  # deterministic (TD3-style: delay, smoothing) or sac (squashed Gaussian, entropy)

    def uses(self, key: str, cfg: Any = None) -> bool:
        """Whether this agent reads config ``key`` (given ``cfg``, also the keys one setting switches off)."""
        own = {"categorical": CATEGORICAL_KEYS | INIT_KEYS, "scalar": INIT_KEYS, "gaussian": GAUSSIAN_KEYS}[self.critic]
        own |= DETERMINISTIC_KEYS if self.actor == "deterministic" else SAC_KEYS
        if key in (CATEGORICAL_KEYS | INIT_KEYS | GAUSSIAN_KEYS | DETERMINISTIC_KEYS | SAC_KEYS) - own:
            return False
        if cfg is not None:
            off = {
                "twin_reduce": cfg.n_critics == 1,
                "hl_gauss_sigma": cfg.target != "hl_gauss" or cfg.loss == "mse",
                "target": cfg.loss == "mse",  # a scalar target: the target kind does not enter
                "critic_init_value": cfg.critic_init != "neutral",
                "support_reach": cfg.support != "auto",
                "target_entropy_scale": cfg.target_entropy is not None,
                "noise_clip": cfg.target_noise == 0,
                "reward_g_max": cfg.support != "scaled" and cfg.reward_scale != "auto",
                "renorm_warmup": not cfg.crossq,
                "tau": cfg.crossq and self.actor == "sac",  # no critic target network to average
            }
            return not off.get(key, False)
        return True


def users_of(key: str) -> list[str]:
    """The agents that read config ``key``."""
    return [name for name, spec in AGENTS.items() if spec.uses(key)]


_DELAYED = dict(policy_delay=2, target_noise=0.2, noise_clip=0.5)
_SINGLE = dict(n_critics=1, policy_delay=1, target_noise=0.0)
# The recommended classification agent: see docs/agents.md and docs/critic-ablation.md.
_TWIN_HL_GAUSS = dict(target="hl_gauss", n_critics=2, twin_reduce="min", critic_init="neutral", layer_norm=True)
RECOMMENDED = dict(**_TWIN_HL_GAUSS, **_DELAYED)
_SAC = dict(policy_delay=1, target_noise=0.0)
AGENTS: dict[str, AgentSpec] = {
    "ce": AgentSpec("ce", "Kim 2025 (StopRegressing-CE)", dict(loss="ce", target="c51", **_SINGLE)),
    "kl": AgentSpec("kl", "Kim 2025 (StopRegressing-KL)", dict(loss="kl", target="c51", **_SINGLE)),
    "hlgauss": AgentSpec(
        "hlgauss", "Farebrother et al. 2024 (Stop Regressing, HL-Gauss)", dict(loss="ce", target="hl_gauss", **_SINGLE)
    ),
    "ce_plus": AgentSpec(
        "ce_plus", "qbins: HL-Gauss + twin min + smoothing + neutral start + LayerNorm", dict(loss="ce", **RECOMMENDED)
    ),
    # SAC's actor over the recommended critic (as SimbaV2, XQC and BRC pair them): no delay, no smoothing
    "sac_ce": AgentSpec(
        "sac_ce",
        "qbins: SAC actor + twin categorical critic (HL-Gauss, twin min, neutral start, LayerNorm)",
        dict(
            loss="ce", target="hl_gauss", n_critics=2, twin_reduce="min", critic_init="neutral", layer_norm=True, **_SAC
        ),
        "categorical",
        "sac",
    ),
    # the MuJoCo recipe under one name (docs/mujoco.md): sac_ce with returns scaled into a fixed support,
    # observation normalisation and the discount set by the time limit; the same config as sac_ce with them
    "sac_ce_recipe": AgentSpec(
        "sac_ce_recipe",
        "qbins: sac_ce with the MuJoCo recipe (support=scaled, obs_norm, gamma=auto)",
        dict(
            loss="ce",
            target="hl_gauss",
            n_critics=2,
            twin_reduce="min",
            critic_init="neutral",
            layer_norm=True,
            support="scaled",
            obs_norm=True,
            gamma="auto",
            **_SAC,
        ),  # fmt: skip
        "categorical",
        "sac",
    ),
    "sac": AgentSpec("sac", "Haarnoja et al. 2018 (SAC v2)", dict(n_critics=2, **_SAC), "scalar", "sac"),
    "td3": AgentSpec("td3", "Fujimoto et al. 2018 (TD3)", dict(n_critics=2, **_DELAYED), "scalar"),
    "ctd4": AgentSpec("ctd4", "Valencia et al. 2024 (CTD4)", dict(n_critics=3, **_DELAYED), "gaussian"),
    # the CTD4 authors' own learning rates (actor 1e-4, critic 1e-3) instead of Table 2's 3e-4
    "ctd4_authors": AgentSpec(
        "ctd4_authors",
        "Valencia et al. 2024 (CTD4, authors' lrs)",
        dict(n_critics=3, actor_lr=1e-4, critic_lr=1e-3, **_DELAYED),
        "gaussian",
    ),
}


def get_agent_spec(name: str) -> AgentSpec:
    if name not in AGENTS:
        import difflib

        close = difflib.get_close_matches(str(name).replace("-", "_"), list(AGENTS), n=2, cutoff=0.6)
        hint = f"did you mean {' or '.join(close)}? " if close else ""
        raise QbinsError(f"unknown agent {name!r}: {hint}allowed {', '.join(AGENTS)}")
    return AGENTS[name]
