"""compile=auto and the bf16 check: what they choose, why, and that a run records it."""

import json
import subprocess
import sys

import pytest

import qbins
from qbins import fastpath
from qbins.agents import build_agent
from qbins.config import Config, parse_value
from qbins.errors import QbinsError
from tests.helpers import TINY_RUN


def test_compile_field_accepts_true_false_auto_only():
    assert Config().compile == "auto"
    for v in (True, False, "auto"):
        assert Config(compile=v).compile == v
    for bad in ("yes", "false", 1, None):
        with pytest.raises(QbinsError, match="compile=.*expected true, false or auto"):
            Config(compile=bad)
    assert parse_value("compile", "auto") == "auto"
    assert parse_value("compile", "false") is False and parse_value("compile", "1") is True
    with pytest.raises(QbinsError, match="compile='maybe' is invalid"):
        parse_value("compile", "maybe")


def test_decide_compile_rules(monkeypatch):
    n = fastpath.COMPILE_MIN_UPDATES
    assert fastpath.decide_compile(True, "cpu", 10) == (True, "compile=true")
    assert fastpath.decide_compile(False, "cpu", 10**7) == (False, "compile=false")
    use, why = fastpath.decide_compile("auto", "cpu", n - 1)
    assert not use and f"{n - 1} updates are too few" in why
    monkeypatch.setattr(fastpath, "compiler_problem", lambda device: None)
    assert fastpath.decide_compile("auto", "cpu", n)[0]
    # updates, not env steps: 700 learning steps at 2 updates per step make 1,400 updates
    use, why = fastpath.decide_compile("auto", "cpu", 700, None, 2)
    assert not use and "1400 updates (700 learning steps x 2) are too few" in why
    assert fastpath.decide_compile("auto", "cpu", n // 2, None, 2)[0]  # n updates at half the steps
    monkeypatch.setattr(fastpath, "compiler_problem", lambda device: "no C++ compiler")
    assert fastpath.decide_compile("auto", "cpu", 10 * n) == (False, "no C++ compiler")


def test_auto_decides_from_recorded_costs_when_both_speeds_are_known(monkeypatch):
    """U x (eager - compiled s/step) against the recorded compile seconds, by hand: 2,000 x 1.5 ms = 3 s."""
    monkeypatch.setattr(fastpath, "compiler_problem", lambda device: None)
    costs = {"eager_step_s": 0.004, "compiled_step_s": 0.0025, "compile_s": 2.0}
    use, why = fastpath.decide_compile("auto", "cpu", 2_000, costs)
    assert use and "2,000 learning steps x 1.50 ms saved per step = 3.0 s against 2.0 s compiling" in why
    use, why = fastpath.decide_compile("auto", "cpu", 1_000, costs)  # 1.5 s saved < 2 s: eager, though long enough
    assert not use and "1.5 s against 2.0 s" in why
    slower = {**costs, "compiled_step_s": 0.005}  # compiling does not pay here at any length
    assert not fastpath.decide_compile("auto", "cpu", 10**7, slower)[0]
    half = {"eager_step_s": 0.004, "compile_s": 2.0}  # compiled speed unknown: the fixed rule
    assert fastpath.decide_compile("auto", "cpu", 2_000, half)[0] is False
    assert fastpath.decide_compile(False, "cpu", 10**7, costs) == (False, "compile=false")


def test_runs_record_their_costs_and_a_later_auto_run_uses_them(tmp_path, monkeypatch):
    from qbins import compile_costs, io

    ledger = tmp_path / "costs.json"
    monkeypatch.setenv("QBINS_COMPILE_COSTS", str(ledger))
    monkeypatch.setattr(compile_costs, "MIN_LEARN_STEPS", 100)
    run = qbins.train("ce", "Pendulum-v1", **{**TINY_RUN, "compile": False})
    [(key, entry)] = io.read_json(ledger).items()
    assert entry["eager_step_s"] == pytest.approx(1 / run.summary["learn_steps_per_s"])
    assert "compiled_step_s" not in entry and entry["agent"] == "ce"
    # a faster compiled speed and a cheap compile recorded for the same setup: auto now compiles
    io.write_json(ledger, {key: {**entry, "compiled_step_s": entry["eager_step_s"] / 2, "compile_s": 1e-6}})
    monkeypatch.setattr(fastpath, "compiler_problem", lambda device: None)
    monkeypatch.setattr(fastpath, "use_inductor_cache", lambda: None)
    monkeypatch.setattr("qbins.agents.deterministic.DeterministicAgent.enable_compile", lambda self: None)
    again = qbins.train("ce", "Pendulum-v1", **{**TINY_RUN, "seed": 5})  # the seed is not part of the setup
    assert again.summary["compiled"] is True and "this machine's earlier runs" in again.summary["compile_reason"]
    other = qbins.train("ce", "Pendulum-v1", **{**TINY_RUN, "hidden": (8, 8)})  # another setup: the fixed rule
    assert other.summary["compiled"] is False and "too few" in other.summary["compile_reason"]


def test_recording_off_and_unreadable_records_are_harmless(tmp_path, monkeypatch):
    from qbins import compile_costs

    monkeypatch.setenv("QBINS_COMPILE_COSTS", "")
    assert compile_costs.ledger_path() is None and compile_costs.known_costs("k") == {}
    compile_costs.record("k", {"learn_steps_per_s": 100.0, "compiled": False}, 10**6)  # off: nothing written
    bad = tmp_path / "costs.json"
    bad.write_text("{not json")
    monkeypatch.setenv("QBINS_COMPILE_COSTS", str(bad))
    assert compile_costs.known_costs("k") == {}
    compile_costs.record("k", {"learn_steps_per_s": 100.0, "compiled": False}, 10**6)
    assert compile_costs.known_costs("k") == {"eager_step_s": 0.01}


def test_compiler_problem_without_a_cxx(monkeypatch):
    import shutil

    monkeypatch.setattr(shutil, "which", lambda name: None)
    assert "no C++ compiler" in fastpath.compiler_problem("cpu")


def test_short_auto_run_is_eager_and_says_so(tmp_path):
    run = qbins.train("ce", "Pendulum-v1", out=tmp_path / "r", **TINY_RUN)
    assert run.summary["compiled"] is False and "too few" in run.summary["compile_reason"]
    assert run.agent.compiled is None
    assert run.summary["precision_used"] == "fp32"


def test_cli_prints_why_eager_and_no_compile_flag(tmp_path):
    sets = sum(
        (["--set", f"{k}={','.join(map(str, v)) if isinstance(v, tuple) else v}"] for k, v in TINY_RUN.items()), []
    )
    cmd = [sys.executable, "-m", "qbins.cli", "train", "--out", str(tmp_path / "a"), *sets]
    p = subprocess.run(cmd, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert [line for line in p.stderr.splitlines() if line.startswith("qbins: eager update: ")]
    p = subprocess.run([*cmd[:5], str(tmp_path / "b"), *sets, "--no-compile"], capture_output=True, text=True)
    assert p.returncode == 0 and "eager update" not in p.stderr  # forced eager: nothing to explain
    assert json.loads((tmp_path / "b" / "summary.json").read_text())["compile_reason"] == "compile=false"


def test_bf16_falls_back_to_fp32_where_it_is_slower(monkeypatch):
    monkeypatch.setattr(fastpath, "matmul_rates", lambda device="cpu": {"fp32": 80.0, "bf16": 1.5})
    cfg = qbins.make_config("ce", "Pendulum-v1", precision="bf16", hidden=(16, 16))
    with pytest.warns(UserWarning, match=r"bf16 matmuls run at 1\.5 GFLOP/s vs 80\.0 fp32"):
        agent = build_agent(cfg, 3, 1)
    assert agent.precision == "fp32"
    monkeypatch.setattr(fastpath, "matmul_rates", lambda device="cpu": {"fp32": 40.0, "bf16": 90.0})
    assert build_agent(cfg, 3, 1).precision == "bf16"


def test_matmul_rates_are_positive():
    rates = fastpath.matmul_rates("cpu", n=64, seconds=0.01)
    assert rates["fp32"] > 0 and rates["bf16"] > 0


def test_only_a_process_first_compile_of_a_setup_is_recorded_as_its_cost(tmp_path, monkeypatch):
    """A second compiled run of one setup in one process reuses the compiler's in-memory work (its
    compile_time_s ~0.01 s): recording that would make the next process compile a run too short to
    repay the seconds it really pays."""
    from qbins import compile_costs

    monkeypatch.setenv("QBINS_COMPILE_COSTS", str(tmp_path / "costs.json"))
    monkeypatch.setattr(compile_costs, "_COMPILED_HERE", set())
    first = {"learn_steps_per_s": 50.0, "compiled": True, "compile_time_s": 8.0}
    again = {"learn_steps_per_s": 100.0, "compiled": True, "compile_time_s": 0.01}
    compile_costs.record("k", first, 10**6)
    compile_costs.record("k", again, 10**6)
    assert compile_costs.known_costs("k") == {"compiled_step_s": 0.01, "compile_s": 8.0}  # speed: the latest
    compile_costs.record("other", again, 10**6)  # another setup's first compile in this process is recorded
    assert compile_costs.known_costs("other")["compile_s"] == 0.01
    monkeypatch.setattr(compile_costs, "_COMPILED_HERE", set())  # a new process: its compile counts again
    compile_costs.record("k", {**first, "compile_time_s": 11.0}, 10**6)
    assert compile_costs.known_costs("k")["compile_s"] == 11.0
    # a first compiled run too short to record still makes the next one a reuse
    compile_costs.record("short", {**first, "compile_time_s": 9.0}, compile_costs.MIN_LEARN_STEPS - 1)
    compile_costs.record("short", again, 10**6)
    assert compile_costs.known_costs("short") == {"compiled_step_s": 0.01}
