"""The paper's claims as data: one ``Claim`` record per quantitative claim (its text, where the paper
makes it, what it measures, the rule that judges it and the rule's parameters) and the scale each
needs. The rules live in ``qbins.analysis.claims``; a new claim adds a record here, not code.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

PAPER_METHODS = ("ce", "kl", "sac", "ctd4")  # the methods the paper compares; qbins's own agents never decide
SOLVED = {"MountainCarContinuous-v0": 90.0, "LunarLanderContinuous-v3": 200.0, "BipedalWalker-v3": 300.0}
TIME_METRICS = frozenset({"s_per_step", "train_time_per_episode_s"})
LEARN_STEPS_FOR_TIME = 3_000  # the timing study's fixed learning steps (compilation and warm-up are off the clock)
PAPER_EPISODES = 100  # the paper's budget: 100 training episodes per task (docs/agents.md)


@dataclass(frozen=True)
class Claim:
    text: str
    source: str
    measures: str
    rule: str
    params: dict[str, Any] = field(default_factory=dict)
    scale: dict[str, Any] | None = None  # the scale it needs, when not the default of its kind (``needs``)

    @property
    def needs(self) -> dict[str, Any]:
        """The scale the claim needs: seeds per agent, and for claims about returns, Q-values or
        losses that the agents learned (every run at the paper's budget); for time claims enough
        learning steps per run that compilation and warm-up do not dominate."""
        if self.scale is not None:
            return self.scale
        metric = self.params.get("metric")
        if metric in TIME_METRICS:
            return {"seeds": 3, "learn_steps": LEARN_STEPS_FOR_TIME, "timing": True}
        if str(metric).startswith("params"):
            return {}
        if self.rule in ("best", "significant", "equal", "solves"):  # these rules count their own seeds
            return {"learned": True}
        return {"seeds": 5, "learned": True}


_STEP = "wall time per training step after the warm-up (evaluation and compilation excluded), same machine and loop"
_EPISODE = "wall time per learning episode; on every task but Pendulum episode length depends on the policy, so an "
_EPISODE += "agent that crashes early looks faster: shown as the paper measures it, judged per step above"
_LOSS = "cross-entropy (nats) vs MSE (squared return units): the ratio mixes units"
_SPIKE = "both are MSE critics (squared return units), so the magnitude is comparable with the paper's; it "
_SPIKE += "depends on how the loss is logged (we log per-episode means, which smooth single-update spikes)"
_QVOL = "std of first differences of the per-episode mean Q estimate (task value units, every agent has it)"

CLAIMS: list[Claim] = [
    *(
        Claim(
            f"{a.upper()} needs 40-60% less training time than {b.upper()} (per step)",
            "abstract, Table 3",
            _STEP,
            "reduction",
            dict(metric="s_per_step", a=a, b=b, lo=40.0, hi=60.0),
        )
        for a in ("ce", "kl")
        for b in ("sac", "ctd4")
    ),
    *(
        Claim(
            f"{a.upper()} needs 40-60% less training time than {b.upper()} (per episode)",
            "abstract, Table 3",
            _EPISODE,
            "reduction",
            dict(metric="train_time_per_episode_s", a=a, b=b, lo=40.0, hi=60.0),
        )
        for a in ("ce", "kl")
        for b in ("sac", "ctd4")
    ),
    *(
        Claim(
            f"{a.upper()} has 75-77% fewer parameters than CTD4",
            "abstract, 4.5.3",
            "online actor + critics, 2x256 MLPs",
            "reduction",
            dict(metric="params_total", a=a, b="ctd4", lo=75.0, hi=77.0, unit="fewer"),
        )
        for a in ("ce", "kl")
    ),
    Claim(
        "CE has >95% lower loss volatility than SAC (raw critic loss)",
        "Table 3, 4.5.5",
        _LOSS,
        "not_comparable",
        dict(metric="critic_loss_volatility", a="ce", b="sac", why=_LOSS),
    ),
    Claim(
        "CE has >95% lower volatility than SAC (in value units)",
        "Table 3, 4.5.5",
        _QVOL,
        "reduction",
        dict(metric="q_volatility", a="ce", b="sac", lo=95.0, unit="lower"),
    ),
    Claim(
        "KL has >98% lower volatility than SAC (in value units)",
        "Table 3, 4.5.5",
        _QVOL,
        "reduction",
        dict(metric="q_volatility", a="kl", b="sac", lo=98.0, unit="lower"),
    ),
    *(
        Claim(
            f"{a.upper()} takes {lo}-{hi} s per training episode",
            "Table 3",
            "mean wall time per learning episode",
            "absolute",
            dict(
                metric="train_time_per_episode_s",
                a=a,
                lo=lo,
                hi=hi,
                note="absolute times depend on the machine and the episode length",
            ),
        )
        for a, (lo, hi) in {"sac": (0.8, 1.2), "ctd4": (0.8, 1.2), "ce": (0.33, 0.7), "kl": (0.31, 0.7)}.items()
    ),
    *(
        Claim(
            f"{a.upper()} has about {lo:,}-{hi:,} parameters",
            "Table 3",
            "online actor + critics",
            "absolute",
            dict(metric="params_total", a=a, lo=lo, hi=hi, note="the paper's counts do not fit its own 2x256 networks"),
        )
        for a, (lo, hi) in {
            "ce": (11_000, 13_000),
            "kl": (11_000, 13_000),
            "sac": (12_000, 14_000),
            "ctd4": (51_000, 60_000),
        }.items()
    ),
    Claim(
        "KL has ~10% lower Q-value MAE on Pendulum than the best baseline",
        "Table 3, 4.5.4",
        "MAE of Q(s, pi(s)) vs the Monte-Carlo return",
        "q_mae_vs_best",
        # the paper's baselines only (td3 is qbins's, not the paper's); "~10%" read as 7.5-12.5% (5% is not ~10%)
        dict(a="kl", env="Pendulum-v1", baselines=("sac", "ctd4"), lo=7.5, hi=12.5),
    ),
    Claim(
        "KL (the proposed method) has the highest final return on LunarLander",
        "Table 3, 4.5.1",
        "mean final deterministic return over seeds",
        "best",
        dict(env="LunarLanderContinuous-v3", winners=("kl",)),
    ),
    Claim(
        "KL's LunarLander return is significantly above SAC's (p < 0.01)",
        "4.5.1",
        "paired t-test over seeds",
        "significant",
        dict(a="kl", b="sac", env="LunarLanderContinuous-v3", alpha=0.01),
    ),
    Claim(
        "KL's LunarLander return is significantly above CTD4's (p < 0.01)",
        "4.5.1",
        "paired t-test over seeds",
        "significant",
        dict(a="kl", b="ctd4", env="LunarLanderContinuous-v3", alpha=0.01),
    ),
    Claim(
        "CTD4 is best on BipedalWalker",
        "Table 3",
        "mean final deterministic return over seeds",
        "best",
        dict(env="BipedalWalker-v3", winners=("ctd4",)),
    ),
    Claim(
        "Every method solves MountainCarContinuous (return >= 90)",
        "4.5.1",
        "final return per seed vs 90",
        "solves",
        dict(env="MountainCarContinuous-v0", threshold=90.0),
    ),
    Claim(
        "CE and KL behave differently (reported as two methods)",
        "Table 3, 4.5",
        "paired final returns",
        "equal",
        dict(a="ce", b="kl"),
    ),
    *(
        Claim(
            f"Pendulum loss spikes: {b.upper()} up to ~{v:,}",
            "Table 3, 4.5.5 (Figure 16a)",
            "max |per-episode mean critic loss| on Pendulum-v1, mean over seeds",
            "absolute",
            dict(metric="critic_loss_max_abs", a=b, lo=0.5 * v, hi=2.0 * v, note=_SPIKE, env="Pendulum-v1"),
        )
        for b, v in (("sac", 7000), ("ctd4", 10000))
    ),
    Claim(
        "Wasserstein adds ~37% training time over CE/KL",
        "3.5.3",
        _STEP,
        "increase",
        dict(metric="s_per_step", a="ce_wasserstein", b="ce", claimed=37.0),
    ),
    Claim(
        "Hellinger adds ~20% training time over CE/KL",
        "3.5.3",
        _STEP,
        "increase",
        dict(metric="s_per_step", a="ce_hellinger", b="ce", claimed=20.0),
    ),
    *(
        Claim(
            f"{a.upper()} final return significantly above {b.upper()} (paired t-test, every task)",
            "4.5.1, 5",
            "paired t-test over seeds, p < 0.05",
            "significant",
            dict(a=a, b=b),
        )
        for a in ("ce", "kl")
        for b in ("sac", "ctd4")
    ),
]
