"""``qbins bench`` end to end on a tiny setting: the table, its machine line and the markdown."""

import json

from qbins.bench import parse_variant, run_bench, to_markdown


def test_parse_variant_flags():
    assert parse_variant("ce") == ("ce", {})
    assert parse_variant("ce+eager+bf16") == ("ce", {"compile": False, "precision": "bf16"})
    assert parse_variant("sac+compile+hidden=16,16") == ("sac", {"compile": True, "hidden": (16, 16)})
    assert parse_variant("ce+pop8") == ("ce", {"population": 8})


def test_bad_variant_flag_is_one_line():
    import pytest

    from qbins.errors import QbinsError

    with pytest.raises(QbinsError, match="unknown flag 'pop0'"):
        parse_variant("ce+pop0")


def test_bench_population_row(tmp_path):
    table = run_bench(
        agents=("ce+eager+pop3+hidden=16,16+batch_size=16",), steps=40, warmup=40, repeats=1, updates=3, peers=False
    )
    assert table.env_steps_per_s.iloc[0] > 0 and table.updates_per_s.iloc[0] > 0


def test_bench_writes_table_with_matmul_rates_and_each_precisions_roofline(tmp_path):
    variants = ("ce+eager+hidden=16,16+batch_size=16", "ce+eager+bf16+hidden=16,16+batch_size=16")
    table = run_bench(agents=variants, steps=60, warmup=40, repeats=1, updates=3, peers=False, out=tmp_path)
    assert list(table.contender) == [f"qbins {v}" for v in variants]
    assert (table.env_steps_per_s > 0).all() and (table.updates_per_s > 0).all()
    meta = json.loads((tmp_path / "bench.json").read_text())["meta"]
    assert meta["matmul256_fp32_gflops"] > 0 and meta["matmul256_bf16_gflops"] > 0
    assert meta["peak_gflops"] > 0 and meta["peak_bf16_gflops"] > 0
    for row, peak in zip(table.itertuples(), (meta["peak_gflops"], meta["peak_bf16_gflops"])):  # bf16 row: bf16 peak
        expected = 100 * row.mflop_per_update * 1e6 * row.updates_per_s / (peak * 1e9)
        assert abs(row.roofline_pct - expected) < 1e-9 * max(1.0, expected)
    md = to_markdown(table, "qbins bench --test")
    assert "bf16" in md and "Command: `qbins bench --test`" in md and meta["machine"] in md


def test_x_sb3_sac_is_relative_to_sb3_sac_on_the_same_env():
    import math

    import pandas as pd

    from qbins.bench import with_x_sb3_sac

    table = pd.DataFrame(
        {
            "env": ["A", "A", "B", "B", "C"],
            "contender": ["qbins ce", "SB3 SAC", "qbins ce", "SB3 SAC", "qbins ce"],
            "env_steps_per_s": [300.0, 100.0, 90.0, 30.0, 50.0],
        }
    )
    x = with_x_sb3_sac(table).x_sb3_sac.tolist()
    assert x[:4] == [3.0, 1.0, 3.0, 1.0] and math.isnan(x[4])  # env C has no SB3 SAC row
    no_peer = with_x_sb3_sac(table[table.contender != "SB3 SAC"])
    assert "x_sb3_sac" not in no_peer


def test_bench_times_each_env_with_its_own_sizes(tmp_path):
    variant = "ce+eager+hidden=16,16+batch_size=16"
    envs = ("Pendulum-v1", "MountainCarContinuous-v0")  # obs 3 / act 1 and obs 2 / act 1
    table = run_bench(agents=(variant,), steps=40, warmup=40, repeats=1, updates=3, peers=False, envs=envs)
    assert list(table.env) == list(envs) and (table.env_steps_per_s > 0).all() and (table.updates_per_s > 0).all()
    assert "MountainCarContinuous-v0" in to_markdown(table, "qbins bench --test")


def test_bench_rejects_an_unknown_env_before_timing():
    import pytest

    from qbins.errors import QbinsError

    with pytest.raises(QbinsError, match="NoSuchEnv-v0"):
        run_bench(agents=("ce",), steps=1, warmup=1, repeats=1, peers=False, envs=("NoSuchEnv-v0",))
