"""CLI: bad input gives one line, exit 2, no traceback, nothing written; train/evaluate work."""

import json
import subprocess
import sys

import pytest

from qbins.cli import main

TINY = [
    "--set",
    "warmup_steps=50",
    "--set",
    "batch_size=16",
    "--set",
    "hidden=16,16",
    "--set",
    "eval_every=0",
    "--set",
    "test_episodes=1",
]


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--agent", "dqn"], "unknown agent 'dqn'"),
        (["--env", "NoSuchEnv-v0"], "unknown env id 'NoSuchEnv-v0'"),
        (["--env", "CartPole-v1"], "Box action space"),
        (["--steps", "0"], "--steps 0"),
        (["--steps", "-5"], "--steps -5"),
        (["--set", "v_min=10", "--set", "v_max=0"], "v_min=10.0 >= v_max=0.0"),
        (["--set", "nope=1"], "unknown config key 'nope'"),
        (["--set", "batch_size=abc"], "batch_size='abc'"),
        (["--set", "lower_bound=max"], "lower_bound='max' is invalid: allowed none, vmin, episodic"),
        (["--set", "novalue"], "expected KEY=VALUE"),
    ],
)
def test_train_bad_input(args, needle, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--steps", "10", "--out", str(out), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not (out / "summary.json").exists()


def test_evaluate_missing_run_dir(tmp_path, capsys):
    assert main(["evaluate", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err.strip()
    assert "does not exist" in err and len(err.splitlines()) == 1


def test_train_then_evaluate(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--agent", "ce", "--steps", "120", "--out", str(out), *TINY]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for key in [
        "agent",
        "env",
        "seed",
        "total_steps",
        "wall_time_s",
        "train_steps_per_s",
        "params_actor",
        "params_critic",
        "eval_return_mean",
        "eval_return_std",
        "eval_episodes",
    ]:
        assert key in summary
    assert summary["total_steps"] == 120 and summary["eval_episodes"] == 1
    assert (out / "config.json").exists() and (out / "metrics.csv").exists() and (out / "checkpoint.pt").exists()
    capsys.readouterr()
    assert main(["evaluate", str(out), "--episodes", "2"]) == 0
    result = json.loads((out / "evaluation.json").read_text())
    assert result["episodes"] == 2 and len(result["returns"]) == 2


def test_dry_run_prints_counts(capsys):
    assert main(["train", "--agent", "ctd4", "--steps", "0", "--dry-run"]) == 0
    assert '"params_critic": 403974' in capsys.readouterr().out


def test_no_eval_skips_evaluation(tmp_path):
    out = tmp_path / "run"
    assert main(["train", "--steps", "100", "--out", str(out), "--no-eval", *TINY[:6]]) == 0
    assert json.loads((out / "summary.json").read_text())["eval_episodes"] == 0


def test_console_script_no_traceback(tmp_path):
    p = subprocess.run([sys.executable, "-m", "qbins.cli", "train", "--agent", "nope"], capture_output=True, text=True)
    assert (
        p.returncode == 2
        and "Traceback" not in p.stderr
        and "allowed ce, kl, hlgauss, ce_plus, sac, td3, ctd4" in p.stderr
    )
