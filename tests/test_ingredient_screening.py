"""The cheap-ingredient screening's rule (docs/mujoco.md, "Level with the best UTD-1 agents") on
hand-built normalised scores: paired gains, the third seed where two disagree, the cost clause."""

import numpy as np
import pandas as pd
import pytest

from qbins.analysis.ingredients import (
    UPS2_LABEL,
    ingredient_gain,
    ingredient_labels,
    ingredient_lines,
    read_ingredient,
)

C = "sac_ce_scaled_obs_gamma"
N3, FLASH = f"{C}_n3", f"{C}_flash"


def _scores(rows):
    return pd.DataFrame(rows, columns=["task", "label", "seed", "value"])


def _base(seeds=(1, 2, 3)):
    return [(t, C, s, 1.0) for t in ("HalfCheetah", "Walker2d") for s in seeds]


def _all_run(rows, value=1.0):
    """``rows`` with seeds 1-2 on both tasks of every ingredient that has no run there, at ``value``
    (C's 1.0: no gain), so that the rule, which waits for every ingredient, can be read."""
    have = {r[1] for r in rows}
    return rows + [
        (t, lab, s, value)
        for lab in ingredient_labels()
        if lab not in have
        for t in ("HalfCheetah", "Walker2d")
        for s in (1, 2)
    ]


def test_every_ingredient_of_the_grid_is_screened():
    assert ingredient_labels() == [f"{C}_{n}" for n in ("ent_half", "crossq", "n3", "flash", "b512")]


def test_gains_are_paired_by_task_and_seed():
    rows = _base() + [
        ("HalfCheetah", N3, 1, 1.1),
        ("HalfCheetah", N3, 2, 1.2),
        ("Walker2d", N3, 1, 1.05),
        ("Walker2d", N3, 2, 1.1),
    ]
    gains, missing = ingredient_gain(_scores(rows), N3)
    assert not missing
    assert gains["HalfCheetah"] == pytest.approx([0.1, 0.2]) and gains["Walker2d"] == pytest.approx([0.05, 0.1])
    delta, verdict = read_ingredient(gains, None, None)
    assert delta == pytest.approx(0.1125) and verdict.startswith("helps if its cost allows")
    assert read_ingredient(gains, 1.2, None) == (pytest.approx(0.1125), "helps")
    assert "beats two updates" in read_ingredient(gains, 2.0, None)[1]
    assert read_ingredient(gains, 2.0, 0.2)[1].startswith("does not help for its cost")
    assert read_ingredient(gains, 2.0, 0.1)[1] == "helps"


def test_two_seeds_that_disagree_call_for_the_third():
    rows = _base() + [
        ("HalfCheetah", N3, 1, 1.3),
        ("HalfCheetah", N3, 2, 0.9),  # +0.3 and -0.1: seed 3 decides
        ("Walker2d", N3, 1, 1.1),
        ("Walker2d", N3, 2, 1.1),
    ]
    gains, missing = ingredient_gain(_scores(rows), N3)
    assert missing == [f"{N3} on HalfCheetah seed 3"] and "HalfCheetah" not in gains
    gains, missing = ingredient_gain(_scores(rows + [("HalfCheetah", N3, 3, 1.0)]), N3)
    assert not missing and gains["HalfCheetah"] == pytest.approx([0.3, -0.1, 0.0])


def test_a_gain_on_one_task_only_does_not_help():
    gains = {"HalfCheetah": [0.4, 0.3], "Walker2d": [-0.05, -0.02]}  # Delta 0.1575 > 0.05, Walker2d below
    assert read_ingredient(gains, 1.0, None)[1] == "does not help"
    assert read_ingredient({"HalfCheetah": [0.04, 0.05], "Walker2d": [0.05, 0.04]}, 1.0, None)[1] == "does not help"


def test_the_lines_order_the_ingredients_that_help_and_wait_for_missing_runs():
    rows = _base()
    for lab, v in ((N3, 1.2), (FLASH, 1.4)):
        rows += [(t, lab, s, v) for t in ("HalfCheetah", "Walker2d") for s in (1, 2)]
    lines = "\n".join(ingredient_lines(_scores(rows), costs={N3: 1.1, FLASH: 1.0}))
    assert f"waiting for runs of {C}_ent_half on HalfCheetah seed 1," in lines  # an ingredient not yet run
    assert f"| `{C}_b512` | not yet |" in lines and "Combination order" not in lines
    lines = "\n".join(ingredient_lines(_scores(_all_run(rows)), costs={N3: 1.1, FLASH: 1.0}))
    assert f"Combination order (the rule): `{FLASH}`, `{N3}`" in lines
    rows_missing = [r for r in rows if not (r[1] == N3 and r[0] == "Walker2d" and r[2] == 2)]
    lines = "\n".join(ingredient_lines(_scores(_all_run(rows_missing))))
    assert f"Not yet read: waiting for runs of {N3} on Walker2d seed 2" in lines
    worse = _base() + [(t, N3, s, 0.9) for t in ("HalfCheetah", "Walker2d") for s in (1, 2)]
    assert "no ingredient helps" in "\n".join(ingredient_lines(_scores(_all_run(worse))))
    ups2 = _all_run(rows) + [(t, UPS2_LABEL, s, 1.3) for t in ("HalfCheetah", "Walker2d") for s in (1, 2)]
    lines = "\n".join(ingredient_lines(_scores(ups2), costs={N3: 2.0, FLASH: 1.0}))
    assert f"Combination order (the rule): `{FLASH}`." in lines  # n3 at 2x does not beat two updates (+0.3)
    ref = f"| `{UPS2_LABEL}` | HalfCheetah +0.300, +0.300; Walker2d +0.300, +0.300 | +0.300 | 2.50x | the reference"
    costs = {N3: 2.0, FLASH: 1.0, UPS2_LABEL: 2.5}
    assert ref in "\n".join(ingredient_lines(_scores(ups2), costs))  # its own gains and cost beside the others'
    assert ingredient_lines(_scores(_base())) == []


def test_the_bench_times_the_screenings_ingredients_as_the_study_runs_them():
    """``qbins bench --agents *LEVEL_VARIANTS`` builds, for each ingredient, the config its study label runs."""
    import warnings

    import qbins
    from qbins.bench import LEVEL_VARIANTS, parse_variant
    from qbins.study.grid import RECIPE_INGREDIENTS, RECIPE_VARIANTS

    benched = []
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no setting of a variant may be ignored
        for v in LEVEL_VARIANTS:
            agent, sets = parse_variant(v)
            benched.append(qbins.make_config(agent, "HalfCheetah-v4", **sets))
    labels = [C] + [f"{C}_{n}" for n in ("ent_half", "crossq", "n3", "flash", "b512")]
    table = {**RECIPE_VARIANTS, **RECIPE_INGREDIENTS}
    for cfg, label in zip(benched[1:], labels):
        agent, sets = table[label]
        assert cfg == qbins.make_config(agent, "HalfCheetah-v4", **sets), label
    assert benched[-1].updates_per_step == 2 and benched[0].agent == "sac"


def test_the_cost_file_gives_each_label_its_step_over_the_recipes(tmp_path):
    import json

    from qbins.analysis.ingredients import INGREDIENT_COST_FILE, load_ingredient_costs
    from qbins.errors import QbinsError

    assert load_ingredient_costs(tmp_path) == {}  # no file: the cost clause waits
    (tmp_path / INGREDIENT_COST_FILE).write_text(json.dumps({"learning_step_ms": {C: 10.0, N3: 25.0, FLASH: 9.0}}))
    costs = load_ingredient_costs(tmp_path)
    assert costs == pytest.approx({C: 1.0, N3: 2.5, FLASH: 0.9})
    rows = _base() + [(t, lab, s, 1.2) for lab in (N3, FLASH) for t in ("HalfCheetah", "Walker2d") for s in (1, 2)]
    lines = "\n".join(ingredient_lines(_scores(_all_run(rows)), costs))
    assert f"| `{N3}` | HalfCheetah +0.200, +0.200; Walker2d +0.200, +0.200 | +0.200 | 2.50x |" in lines
    assert "it costs 2.50x; those runs are missing" in lines and "Combination order" not in lines
    assert f"Not yet read: waiting for the cost clause of `{N3}`." in lines  # the rule is not read without it
    for bad in ({"learning_step_ms": {N3: 1.0}}, {"ms": {}}, {"learning_step_ms": {C: 0.0}}, [1]):
        (tmp_path / INGREDIENT_COST_FILE).write_text(json.dumps(bad))
        with pytest.raises(QbinsError, match=INGREDIENT_COST_FILE):
            load_ingredient_costs(tmp_path)


def test_the_cost_benchmark_names_each_row_by_its_study_label():
    import importlib.util
    from pathlib import Path

    from qbins.study.grid import STUDIES

    path = Path(__file__).parents[1] / "benchmarks" / "ingredient_cost.py"
    spec = importlib.util.spec_from_file_location("ingredient_cost", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    labels = mod.level_labels()
    assert set(labels) == set(mod.level_variants()) - {"sac"}
    assert sorted(labels.values()) == sorted([C, UPS2_LABEL, *ingredient_labels()])
    recipe = {lab: (agent, sets) for lab, agent, sets in STUDIES["recipe"](None, "HalfCheetah-v4")}
    for name, lab in labels.items():
        agent, sets = mod.level_variants()[name]
        if lab == UPS2_LABEL:
            assert sets == {**recipe[C][1], "updates_per_step": 2}
        else:
            assert (agent, sets) == recipe[lab], name


def test_the_combination_adds_ingredients_while_delta_grows_by_more_than_the_margin():
    from qbins.analysis.ingredients import combination

    ENT = f"{C}_ent_half"
    rows = _base()
    for lab, v in ((FLASH, 1.4), (N3, 1.2), (ENT, 1.1)):  # Deltas 0.4, 0.2, 0.1: that order
        rows += [(t, lab, s, v) for t in ("HalfCheetah", "Walker2d") for s in (1, 2)]
    order = [FLASH, N3, ENT]
    names, delta, _, waiting = combination(_scores(rows), order)
    assert (names, waiting) == (["flash"], f"{C}_n3_flash")  # the label lists the grid's order
    assert delta == pytest.approx(0.4)  # FLASH's own Delta, read from its runs
    costs = {FLASH: 1.0, N3: 1.0, ENT: 1.0}
    rows = _all_run(rows)
    assert "the cost clause of" in "\n".join(ingredient_lines(_scores(rows)))  # no costs: nothing combined
    lines = "\n".join(ingredient_lines(_scores(rows), costs))
    assert f"The combination so far: `{FLASH}`, Delta +0.400 (next run: `{C}_n3_flash`)" in lines

    def with_runs(extra):
        out = list(rows)
        for lab, v in extra:
            out += [(t, lab, s, v) for t in ("HalfCheetah", "Walker2d") for s in (1, 2)]
        return _scores(out)

    # n3 joins: 0.5 - 0.4 > 0.05, so it stays and ent_half is tried next
    names, delta, _, waiting = combination(with_runs([(f"{C}_n3_flash", 1.5)]), order)
    assert names == ["flash", "n3"] and delta == pytest.approx(0.5) and waiting == f"{C}_ent_half_n3_flash"
    scores = with_runs([(f"{C}_n3_flash", 1.5), (f"{C}_ent_half_n3_flash", 1.52)])  # +0.02: not kept, the end
    names, delta, steps, waiting = combination(scores, order)
    assert names == ["flash", "n3"] and waiting is None and "not kept; the combination ends" in steps[-1]
    lines = "\n".join(ingredient_lines(scores, costs))
    assert f"The chosen combination (the rule): `{C}_n3_flash`, Delta +0.500" in lines
    assert "matched MSE control `sac_ln_scaled_obs_gamma_n3_flash`" in lines
    # a growth under the margin is not enough, and the first failure ends it (ent_half never tried)
    names, _, steps, waiting = combination(with_runs([(f"{C}_n3_flash", 1.44)]), order)
    assert names == ["flash"] and waiting is None and len(steps) == 1


def test_every_combination_of_ingredients_is_a_label_with_its_control():
    import qbins
    from qbins.errors import QbinsError
    from qbins.study.grid import RECIPE_INGREDIENTS, RECIPE_INGREDIENTS_SETS, ingredient_label

    assert len(RECIPE_INGREDIENTS) == 2 * (2 ** len(RECIPE_INGREDIENTS_SETS) - 1)
    assert ingredient_label(["flash", "n3"]) == ingredient_label(["n3", "flash"]) == f"{C}_n3_flash"
    agent, sets = RECIPE_INGREDIENTS[f"{C}_n3_flash"]
    cfg = qbins.make_config(agent, "Hopper-v4", **sets)
    assert (cfg.agent, cfg.n_step, cfg.tau, cfg.policy_delay, cfg.lr_end_scale) == ("sac_ce", 3, 0.01, 2, 0.5)
    assert cfg.support == "scaled" and cfg.batch_size == 256 and not cfg.crossq
    agent, sets = RECIPE_INGREDIENTS["sac_ln_scaled_obs_gamma_n3_flash"]
    ctl = qbins.make_config(agent, "Hopper-v4", **sets)
    assert (ctl.agent, ctl.n_step, ctl.policy_delay, ctl.reward_scale, ctl.layer_norm) == ("sac", 3, 2, "auto", True)
    with pytest.raises(QbinsError, match="'n4'.*allowed one or more of ent_half"):
        ingredient_label(["n4"])


def test_the_best_utd1_agent_is_the_highest_mean_at_the_evaluation_nearest_100k():
    from qbins.analysis.ingredients import best_utd1

    rows = []
    for seed in (0, 1):
        rows += [
            ("FlashSAC", "FlashSAC", "Hopper", seed, 99_000, 2000.0 + 100 * seed),
            ("FlashSAC", "FlashSAC", "Hopper", seed, 120_000, 9e9),
        ]
        rows += [
            ("SimbaV2", "CrossQ", "Hopper", seed, 100_500, 2100.0),
            ("SimbaV2", "SAC", "Hopper", seed, 100_000, 5000.0),
        ]
        rows += [("SimbaV2", "MR.Q", "Walker2d", seed, 100_000, 3000.0 + seed)]
    pub = pd.DataFrame(rows, columns=["source", "algorithm", "task", "seed", "step", "value"])
    # FlashSAC's mean at 99k (nearest 100k) is 2,050 < CrossQ's 2,100; SAC is not a UTD-1 agent of the list
    assert best_utd1(pub) == {"Hopper": ("CrossQ", 2100.0), "Walker2d": ("MR.Q", 3000.5)}


def test_the_verdict_reads_level_and_p_of_x_over_c_on_fresh_seeds_only():
    from qbins.analysis.ingredients import level_lines

    X, XC = f"{C}_n3_flash", "sac_ln_scaled_obs_gamma_n3_flash"
    best = {"HalfCheetah": ("FlashSAC", 10_000.0), "Hopper": ("CrossQ", 3_000.0), "Walker2d": ("DR.Q", 4_000.0)}
    rows = []
    for task, x in (("HalfCheetah", 9_500.0), ("Hopper", 2_600.0), ("Walker2d", 3_600.0)):  # 0.95, 0.87, 0.90
        for s in (4, 5, 6, 7, 8):
            rows += [(task, X, s, x + s), (task, C, s, 0.5 * x + s), (task, XC, s, 0.4 * x + s)]
        rows += [(task, X, 1, 0.0), (task, C, 1, 1e6)]  # screening seeds: never read
    ours = pd.DataFrame(rows, columns=["task", "label", "seed", "value"])
    scores = ours.assign(value=ours.value / 1000.0)
    text = "\n".join(level_lines(ours, scores, best, X))
    assert f"| HalfCheetah | `{X}` | 9,506 " in text and "| FlashSAC 10,000 | 0.95 | yes |" in text
    assert "| CrossQ 3,000 | 0.87 | no |" in text and "| DR.Q 4,000 | 0.90 | yes |" in text  # 3,606 / 4,000
    assert f"| Hopper | `{C}` | 1,306 " in text  # seed 1's 1e6 is not in the mean
    assert f"Hopper, Welch: X vs `{C}` p = " in text and f"X vs `{XC}` p = " in text
    assert "**P(X > C) = 1.00" in text and "above: README's what-to-pick names it" in text
    worse = ours.assign(value=np.where(ours.label == X, ours.value * 0.1, ours.value))
    text = "\n".join(level_lines(worse, worse.assign(value=worse.value / 1000.0), best, X))
    assert "**P(X > C) = 0.00" in text and "below: README names the ingredients tried" in text
    text = "\n".join(level_lines(ours[ours.label == C], scores[scores.label == C], best, None))
    assert f"| Walker2d | `{C}` |" in text and "The combination's verdict: none (it runs once" in text
    assert level_lines(ours[ours.label == "other"], scores[scores.label == "other"], best, None) == []


def test_the_verdict_places_the_runs_beside_every_published_utd1_agent_with_cis():
    from qbins.analysis.ingredients import level_lines, utd1_beside_lines

    rows = []
    for seed in (0, 1, 2):
        rows += [
            ("FlashSAC", "FlashSAC", "HalfCheetah", seed, 99_000, 9_000.0 + 300 * seed),  # mean 9,300
            ("FlashSAC", "FlashSAC", "HalfCheetah", seed, 130_000, 9e9),  # not the evaluation nearest 100k
            ("SimbaV2", "CrossQ", "Hopper", seed, 100_500, 2_700.0 + 30 * seed),  # mean 2,730
            ("SimbaV2", "SAC", "Hopper", seed, 100_000, 5_000.0),  # not a UTD-1 agent
            ("DR.Q", "DR.Q", "Ant", seed, 100_000, 3_800.0),  # not a verdict task: no column
        ]
    pub = pd.DataFrame(rows, columns=["source", "algorithm", "task", "seed", "step", "value"])
    ours = pd.DataFrame(
        [("Hopper", C, s, 3_000.0 + 10 * s) for s in (4, 5, 6)], columns=["task", "label", "seed", "value"]
    )
    text = "\n".join(utd1_beside_lines(ours, pub, [C]))
    assert f"| task | `{C}` | FlashSAC | CrossQ |" in text and "DR.Q" not in text and "MR.Q" not in text
    assert "| HalfCheetah | - | 9,300 [" in text and "] (3) | - |" in text
    assert "| Hopper | 3,050 [" in text and "| 2,730 [" in text
    assert "| Walker2d | - | - | - |" in text
    best = {"Hopper": ("CrossQ", 2_730.0)}
    with_pub = level_lines(ours, ours.assign(value=ours.value / 1000.0), best, None, pub)
    assert "| FlashSAC | CrossQ |" in "\n".join(with_pub)
    assert "FlashSAC" not in "\n".join(level_lines(ours, ours.assign(value=ours.value / 1000.0), best, None))


def test_the_cost_benchmark_times_a_combination_by_its_study_label():
    import importlib.util
    from pathlib import Path

    from qbins.errors import QbinsError
    from qbins.study.grid import STUDIES

    path = Path(__file__).parents[1] / "benchmarks" / "ingredient_cost.py"
    spec = importlib.util.spec_from_file_location("ingredient_cost", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    X, XC = f"{C}_n3_flash", "sac_ln_scaled_obs_gamma_n3_flash"
    variants, labels = mod.level_variants([X, XC, f"{C}_n3"]), mod.level_labels([X, XC, f"{C}_n3"])
    assert list(variants)[-2:] == [X, XC] and list(variants).count("recipe+n3") == 1  # n3 alone: its own row
    assert labels[X] == X and labels[XC] == XC and list(labels.values()).count(f"{C}_n3") == 1
    recipe = {lab: (agent, sets) for lab, agent, sets in STUDIES["recipe"](None, "HalfCheetah-v4")}
    assert variants[X] == recipe[X] and variants[XC] == recipe[XC] and variants[XC][0] == "sac"
    assert variants[X][1]["n_step"] == 3 and variants[X][1]["policy_delay"] == 2
    with pytest.raises(QbinsError, match=f"--labels {C}_flash_n3 is not an ingredient combination.*ent_half, crossq"):
        mod.level_variants([f"{C}_flash_n3"])
