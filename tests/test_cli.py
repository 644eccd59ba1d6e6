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
        and "allowed ce, kl, hlgauss, ce_plus, sac_ce, sac_ce_recipe, sac, td3, ctd4" in p.stderr
    )


@pytest.mark.parametrize(
    "text, value", [("20000", 20_000), ("20_000", 20_000), ("1e5", 100_000), ("100k", 100_000), ("1.5M", 1_500_000)]
)
def test_step_counts_accept_floats_and_suffixes(text, value):
    from qbins.config import parse_count, parse_value

    assert parse_count(text) == value and parse_value("steps", text) == value


@pytest.mark.parametrize("text", ["1.5", "1.0001k", "ten", "", "inf", "1e400"])
def test_step_counts_refuse_fractions_and_words(text, capsys):
    from qbins.config import QbinsError, parse_value

    with pytest.raises(QbinsError, match="expected an integer"):
        parse_value("steps", text)
    with pytest.raises(SystemExit) as e:
        main(["train", "--steps", text, "--dry-run"])
    assert e.value.code == 2 and "is not a whole number of steps" in capsys.readouterr().err


def test_cli_steps_suffix_reaches_every_command():
    from qbins.bench import parse_variant
    from qbins.cli import build_parser

    p = build_parser()
    assert p.parse_args(["train", "--steps", "1e5"]).steps == 100_000
    assert p.parse_args(["study", "--steps", "100k"]).steps == 100_000
    assert p.parse_args(["bench", "--steps", "2k"]).steps == 2_000
    assert parse_variant("sac+updates_per_step=2") == ("sac", {"updates_per_step": 2})


def test_train_ends_with_where_the_run_is_and_a_short_summary(tmp_path, capsys):
    import qbins

    out = tmp_path / "run"
    assert main(["train", "--steps", "300", "--out", str(out), *TINY]) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    summary = json.loads((out / "summary.json").read_text())
    assert len(printed) == 4 and printed[0] == f"run: {out} (ce on Pendulum-v1, seed 1)"
    assert f"test return: {summary['eval_return_mean']:.1f}" in printed[2] and printed[3].endswith("summary.json")
    text = repr(qbins.load(out))
    assert text.startswith("Run(ce on Pendulum-v1, seed 1, 300 steps, test return") and "\n" not in text
    assert len(text) < 200


def test_a_resumed_run_says_from_which_step(tmp_path, capsys, monkeypatch):
    import torch

    import qbins.training.loop as loop

    out, real = tmp_path / "run", loop._update_step

    def stop(active, members, population):  # the run dies after its step-200 checkpoint
        if active[0].state.step == 250:
            raise KeyboardInterrupt
        real(active, members, population)

    monkeypatch.setattr(loop, "_update_step", stop)
    assert main(["train", "--out", str(out), *TINY, "--set", "checkpoint_every=100", "--set", "steps=400"]) != 0
    monkeypatch.setattr(loop, "_update_step", real)
    step = torch.load(out / "resume.pt", weights_only=True)["loop"]["step"]
    assert step == 200
    capsys.readouterr()
    assert main(["train", "--resume", str(out)]) == 0
    assert f"qbins: resuming {str(out)!r} from step 200" in capsys.readouterr().err


def test_reproduce_runs_the_preset_study_then_its_report(tmp_path, monkeypatch):
    """The quick start's main job, `qbins reproduce --preset quick`, wired end to end with the training
    and the report stood in for: it expands the preset's grid, runs it into --out and reports that
    directory (a new `qbins study` option once broke it: its namespace lacked the attribute)."""
    from types import SimpleNamespace

    import qbins.cli
    import qbins.study
    from qbins.study import expand

    calls = {}

    def run_study(specs, out, **kw):
        calls["study"] = (specs, out)
        return SimpleNamespace(failed=[])

    def report(args):
        calls["report"] = args
        return 0

    monkeypatch.setattr(qbins.study, "run_study", run_study)
    monkeypatch.setattr(qbins.cli, "_report", report)
    out = str(tmp_path / "q")
    assert main(["reproduce", "--preset", "quick", "--out", out]) == 0
    specs, where = calls["study"]
    assert specs == expand(preset="quick") and where == out
    assert calls["report"].study_dir == out and calls["report"].out == str(tmp_path / "q" / "report")


def test_bad_flags_and_unwritable_outs_are_one_line_and_exit_2(tmp_path, capsys):
    """argparse's usage block is not printed before the error; an --out the system refuses (no such
    parent under /proc, a file as parent) is named in one line, with nothing written."""
    for argv in (["train", "--steps", "1e5x", "--out", str(tmp_path / "a")], ["frob"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        err = capsys.readouterr().err
        assert e.value.code == 2 and len(err.strip().splitlines()) == 1 and "usage:" not in err
    (tmp_path / "f").write_text("")
    for out in ("/proc/qbins-nope/run", str(tmp_path / "f" / "run")):
        assert main(["train", "--steps", "300", "--set", "warmup_steps=100", "--out", out]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"qbins: error: --out {out!r} cannot be written") and len(err.strip().splitlines()) == 1
        assert main(["study", "--preset", "smoke", "--out", out]) == 2
        assert "cannot be created" in capsys.readouterr().err


def test_evaluate_names_a_truncated_run_file(tmp_path, capsys):
    import qbins

    qbins.train("ce", "Pendulum-v1", steps=300, warmup_steps=100, batch_size=16, hidden=(16,), test_episodes=1,
                q_episodes=0, eval_every=0, out=tmp_path / "r", progress=False)  # fmt: skip
    for name in ("config.json", "summary.json"):
        f = tmp_path / "r" / name
        whole = f.read_text()
        f.write_text(whole[: len(whole) // 2])
        assert main(["evaluate", str(tmp_path / "r"), "--episodes", "1"]) == 2
        err = capsys.readouterr().err
        assert f"{str(f)!r} cannot be read" in err and len(err.strip().splitlines()) == 1
        f.write_text(whole)
