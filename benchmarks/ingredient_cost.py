"""What the MuJoCo recipe's ingredients cost per step, against ``sac``: one process, one thread.

An env step after the warm-up costs: acting (``Agent.act``), the env, the buffer, the running
statistics (``Agent.observe`` / ``observe_reward``: obs_norm and the reward scale), and
``updates_per_step`` updates, each of which prepares its sampled batch (``Agent.prepare``: the
normalisation and the division by the scale) and runs the (compiled) update. This script times
each piece apart on HalfCheetah-v4's sizes (17 observations, 6 actions) with a filled buffer, as the
median of ``--repeats`` blocks of ``--n`` calls, and prints per variant the ms of a learning step and
the ingredients' share of it. The env's own step (MuJoCo) is timed too, so the share is of a whole
env step as a run pays it.

``--variants level`` times instead the cheap ingredients of the best one-update-per-step agents
(docs/mujoco.md, "Level with the best UTD-1 agents") each on top of the recipe, and the recipe at
two updates per env step (its learning step pays both updates). ``--json PATH`` also writes each
level variant's learning step in ms under its study label (the file ``qbins compare`` reads as
``ingredient_cost.json`` in the study's folder, for the screening's cost clause). ``--labels`` adds
recipe-study labels of ingredient combinations (``sac_ce_scaled_obs_gamma_n3_flash``, their matched
controls ``sac_ln_...``) to the level variants, so that the chosen combination is timed in the same
invocation as the recipe it is compared with.

Usage: python benchmarks/ingredient_cost.py [--n 300] [--repeats 5] [--compile|--no-compile] [--variants recipe|level]
       [--labels LABEL ...] [--json PATH]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

VARIANTS = {
    "sac": ("sac", {}),
    "sac+reward_scale=auto": ("sac", dict(reward_scale="auto")),
    "sac+obs_norm": ("sac", dict(obs_norm=True)),
    "sac+reward_scale+obs_norm": ("sac", dict(reward_scale="auto", obs_norm=True)),
    "sac_ce (support=auto)": ("sac_ce", {}),
    "sac_ce+support=scaled": ("sac_ce", dict(support="scaled")),
    "sac_ce+scaled+obs_norm": ("sac_ce", dict(support="scaled", obs_norm=True)),
}


def _combinations(labels) -> dict[str, tuple[str, dict]]:
    """Each of ``labels`` (recipe-study labels of ingredient combinations and their controls) with
    its agent and settings; an unknown label raises naming the allowed ones."""
    from qbins.errors import QbinsError
    from qbins.study.grid import RECIPE_INGREDIENTS, RECIPE_INGREDIENTS_SETS

    bad = [lab for lab in labels if lab not in RECIPE_INGREDIENTS]
    if bad:
        raise QbinsError(
            f"--labels {' '.join(bad)} is not an ingredient combination of the recipe study: allowed "
            "sac_ce_scaled_obs_gamma_<ingredients> or sac_ln_scaled_obs_gamma_<ingredients>, <ingredients> "
            f"one or more of {', '.join(RECIPE_INGREDIENTS_SETS)} joined by _ in that order"
        )
    return {lab: (RECIPE_INGREDIENTS[lab][0], dict(RECIPE_INGREDIENTS[lab][1])) for lab in labels}


def level_variants(labels=()) -> dict[str, tuple[str, dict]]:
    """``sac``, the recipe, each ingredient of ``qbins.study.grid.RECIPE_INGREDIENTS_SETS`` on top of
    it, the recipe at ``updates_per_step=2``, then the combinations ``labels`` (``_combinations``)."""
    from qbins.study.grid import _RECIPE, RECIPE_INGREDIENTS_SETS

    out = {"sac": ("sac", {}), "recipe (sac_ce_recipe)": ("sac_ce", dict(_RECIPE))}
    out.update({f"recipe+{k}": ("sac_ce", dict(_RECIPE, **v)) for k, v in RECIPE_INGREDIENTS_SETS.items()})
    out["recipe+updates_per_step=2"] = ("sac_ce", dict(_RECIPE, updates_per_step=2))
    named = set(level_labels().values())  # a single ingredient's label is its row above
    out.update({lab: v for lab, v in _combinations(labels).items() if lab not in named})
    return out


def level_labels(labels=()) -> dict[str, str]:
    """The recipe study's label of each ``level_variants(labels)`` row that has one (every row but ``sac``)."""
    from qbins.analysis.ingredients import UPS2_LABEL
    from qbins.analysis.recipe import ABLATION_LABELS
    from qbins.study.grid import RECIPE_INGREDIENTS_SETS, ingredient_label

    out = {"recipe (sac_ce_recipe)": ABLATION_LABELS["C"], "recipe+updates_per_step=2": UPS2_LABEL}
    out.update({f"recipe+{k}": ingredient_label([k]) for k in RECIPE_INGREDIENTS_SETS})
    out.update({lab: lab for lab in _combinations(labels) if lab not in out.values()})
    return out


def _median_time(fn, n: int, repeats: int) -> float:
    """Median seconds per call over ``repeats`` blocks of ``n`` calls."""
    blocks = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        blocks.append((time.perf_counter() - t0) / n)
    return statistics.median(blocks)


def _pieces(agent, buf, batch, x, g, n: int, repeats: int) -> tuple[float, float, float, float]:
    """Seconds per call of acting, the running statistics, preparing a batch and one whole update."""
    act = _median_time(lambda: agent.act(x, deterministic=False), n, repeats)
    stats = _median_time(lambda: (agent.observe(x), agent.observe_reward(0.5, False)), n, repeats)
    prep = _median_time(lambda: agent.prepare(batch), n, repeats)
    upd = _median_time(lambda: agent.update(buf.sample(agent.cfg.batch_size, g)), n, repeats)
    return act, stats, prep, upd


def main() -> None:
    import qbins
    from qbins.agents import build_agent
    from qbins.buffer import ReplayBuffer
    from qbins.envs import make_env
    from qbins.errors import QbinsError
    from qbins.evaluation import cpu_model

    p = argparse.ArgumentParser()
    p.add_argument("--n", type=int, default=300)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--variants", choices=("recipe", "level"), default="recipe")
    p.add_argument("--labels", nargs="+", default=[], help="also time these ingredient combinations (study labels)")
    p.add_argument("--json", default=None, help="also write the level variants' ms per learning step here")
    args = p.parse_args()
    if args.json and args.variants != "level":
        p.error(f"--json {args.json!r} needs --variants level (got {args.variants!r})")
    if args.labels and args.variants != "level":
        p.error(f"--labels {' '.join(args.labels)} needs --variants level (got {args.variants!r})")
    try:
        variants = VARIANTS if args.variants == "recipe" else level_variants(args.labels)
    except QbinsError as e:
        p.error(str(e))
    torch.set_num_threads(1)
    env = make_env("HalfCheetah-v4", seed=0)
    obs, _ = env.reset(seed=0)
    n_obs, n_act = env.observation_space.shape[0], env.action_space.shape[0]
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (1000, n_act)).astype(np.float32)
    state = {"i": 0, "obs": obs}

    def env_step():
        o, r, term, trunc, _ = env.step(actions[state["i"] % 1000])
        state["i"] += 1
        state["obs"] = env.reset()[0] if term or trunc else o

    env_s = _median_time(env_step, args.n, args.repeats)
    print(f"machine: {cpu_model()}, 1 torch thread, update {'compiled' if args.compile else 'eager'}")
    print(f"HalfCheetah-v4 env.step: {1000 * env_s:.3f} ms")
    print("| variant | act ms | statistics ms | prepare ms | update ms | learning step ms | ingredients % |")
    print("|---|---|---|---|---|---|---|")
    base = None
    step_ms = {}
    for name, (agent_name, sets) in variants.items():
        cfg = qbins.make_config(agent_name, "HalfCheetah-v4", compile=args.compile, **sets)
        agent = build_agent(cfg, n_obs, n_act)
        buf = ReplayBuffer(10_000, n_obs, n_act, cfg.gamma, n_step=cfg.n_step)
        for _ in range(10_000):
            buf.add(rng.normal(size=n_obs), rng.uniform(-1, 1, n_act), rng.normal(), rng.normal(size=n_obs), False)
            agent.observe(rng.normal(size=n_obs))
            agent.observe_reward(float(rng.normal()), False)
        if cfg.support == "auto":
            agent.set_support(-1000.0, 1000.0)
        g = torch.Generator().manual_seed(0)
        x = rng.normal(size=n_obs).astype(np.float32)
        for _ in range(30):  # warm (and compile) the update
            agent.update(buf.sample(cfg.batch_size, g))
        batch = buf.sample(cfg.batch_size, g)
        act_s, stats_s, prep_s, upd_s = _pieces(agent, buf, batch, x, g, args.n, args.repeats)
        uses = agent.obs_normaliser is not None or agent.reward_scaler is not None
        ingredient = (stats_s + prep_s) if uses else 0.0  # what the ingredients add to a step
        upd_s *= cfg.updates_per_step  # a learning step pays every update of its env step
        step = env_s + act_s + upd_s + (stats_s if uses else 0.0)  # update() already includes prepare()
        base = base or step
        step_ms[name] = 1000 * step
        print(
            f"| {name} | {1000 * act_s:.3f} | {1000 * stats_s * uses:.3f} | {1000 * prep_s * uses:.3f} | "
            f"{1000 * upd_s:.2f} | {1000 * step:.2f} ({step / base:.2f}x sac) | {100 * ingredient / step:.1f} |"
        )

    if args.json:
        from qbins.io import write_json

        labels = level_labels(args.labels)
        write_json(
            args.json,
            {
                "cpu": cpu_model(),
                "torch": torch.__version__,
                "torch_threads": 1,
                "compiled": args.compile,
                "command": f"python benchmarks/ingredient_cost.py --n {args.n} --repeats {args.repeats} "
                f"--{'' if args.compile else 'no-'}compile --variants level"
                + (f" --labels {' '.join(args.labels)}" if args.labels else ""),
                "env_step_ms": 1000 * env_s,
                "learning_step_ms": {labels[k]: v for k, v in step_ms.items() if k in labels},
                "sac_learning_step_ms": step_ms["sac"],
            },
        )


if __name__ == "__main__":
    main()
