"""``qbins bench`` end to end on a tiny setting: the table, its machine line and the markdown."""

import json

from qbins.bench import parse_variant, run_bench, to_markdown


def test_parse_variant_flags():
    assert parse_variant("ce") == ("ce", {})
    assert parse_variant("ce+eager+bf16") == ("ce", {"compile": False, "precision": "bf16"})
    assert parse_variant("sac+compile+hidden=16,16") == ("sac", {"compile": True, "hidden": (16, 16)})


def test_bench_writes_table_with_matmul_rates(tmp_path):
    table = run_bench(
        agents=("ce+eager+hidden=16,16+batch_size=16",),
        steps=60,
        warmup=40,
        repeats=1,
        updates=3,
        peers=False,
        out=tmp_path,
    )
    assert list(table.contender) == ["qbins ce+eager+hidden=16,16+batch_size=16"]
    assert table.env_steps_per_s.iloc[0] > 0 and table.updates_per_s.iloc[0] > 0
    meta = json.loads((tmp_path / "bench.json").read_text())["meta"]
    assert meta["matmul256_fp32_gflops"] > 0 and meta["matmul256_bf16_gflops"] > 0
    md = to_markdown(table, "qbins bench --test")
    assert "bf16" in md and "Command: `qbins bench --test`" in md and meta["machine"] in md
