"""A run a user can trust: interrupts keep work, settings an agent ignores are said, files honour
the umask, and temporary files of a killed write do not stay."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings

import pytest
import torch

import qbins
from qbins import io
from qbins.errors import QbinsError, QbinsWarning
from tests.helpers import at_a_terminal, cli_sets, in_the_background
from tests.test_population import assert_same_run

QBINS = [sys.executable, "-m", "qbins.cli"]
SMALL = dict(
    steps=400, warmup_steps=100, batch_size=32, hidden=(32, 32), eval_every=100, eval_episodes=1,
    test_episodes=2, q_episodes=1, threads=1, checkpoint_every=10_000,
)  # fmt: skip


def _train(env, out, marker, *extra, agent="ce", started=at_a_terminal):
    cmd = [*QBINS, "train", "--agent", agent, "--env", env, "--seed", "2", "--out", str(out), *cli_sets(SMALL), *extra]
    env_vars = {**os.environ, "QBINS_TEST_SIGNAL_MARKER": marker}
    return subprocess.run(cmd, capture_output=True, text=True, env=env_vars, preexec_fn=started)


@pytest.mark.parametrize(
    "fault,rc,agent",
    [
        ("Interrupted", 130, "ce"),
        ("Terminated", 143, "sac"),  # each signal and each agent once in the fast suite, the other pairs slow
        pytest.param("Terminated", 143, "ce", marks=pytest.mark.slow),
        pytest.param("Interrupted", 130, "sac", marks=pytest.mark.slow),
    ],
)
def test_a_signal_mid_episode_saves_and_resume_is_bit_identical(tmp_path, fault, rc, agent):
    env = f"tests.faulty_envs:{fault}Pendulum-v0"  # the signal comes at step 150, mid-episode (200 steps)
    done = tmp_path / "fired"
    done.touch()  # the reference run: the marker exists, so no signal
    ref = _train(env, tmp_path / "ref", str(done), agent=agent)
    assert ref.returncode == 0, ref.stderr
    p = _train(env, tmp_path / "run", str(tmp_path / "marker"), agent=agent)
    assert p.returncode == rc, p.stderr
    assert "at step 150: resume.pt written; continue with qbins train --resume" in p.stderr
    assert (tmp_path / "run" / "resume.pt").is_file() and not (tmp_path / "run" / "summary.json").exists()
    r = subprocess.run([*QBINS, "train", "--resume", str(tmp_path / "run")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert_same_run(tmp_path / "ref", tmp_path / "run")
    a, b = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("ref", "run"))
    assert a["eval_return_mean"] == b["eval_return_mean"] and a["update_steps"] == b["update_steps"]


def test_a_run_started_ignoring_sigint_keeps_ignoring_it(tmp_path):
    # a script's background job (`qbins train ... &`) starts with SIGINT ignored: the run leaves it so,
    # as Python and a study's parent do; SIGTERM still saves and stops it (the test above)
    env = "tests.faulty_envs:InterruptedPendulum-v0"
    p = _train(env, tmp_path / "run", str(tmp_path / "m"), started=in_the_background)
    assert (tmp_path / "m").exists(), "the env did not send its SIGINT"
    assert p.returncode == 0 and "interrupted" not in p.stderr, p.stderr
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    kept = torch.load(tmp_path / "run" / "resume.pt", weights_only=True)  # kept at the end, not written at the signal
    assert kept["loop"]["step"] == summary["total_steps"] > 150


def test_support_auto_is_refused_for_agents_without_a_support():
    for agent in ("sac", "td3", "ctd4"):
        with pytest.raises(QbinsError, match=rf"support=auto is invalid for {agent}: only categorical critics"):
            qbins.make_config(agent, "Pendulum-v1", support="auto")
    assert qbins.make_config("ce_plus", "Pendulum-v1", support="auto").support == "auto"


@pytest.mark.parametrize(
    "agent,key,value,why",
    [
        ("sac", "noise_clip", 0.3, "used by"),
        ("sac", "target_noise", 0.2, "used by"),
        ("sac", "exploration", "ou", "used by"),
        ("td3", "alpha_lr", 1e-3, "used by"),
        ("td3", "num_atoms", 101, "used by"),
        ("ce", "twin_reduce", "mean", "switched off"),  # one critic
        ("ce", "hl_gauss_sigma", 0.5, "switched off"),  # the c51 target
        ("ce", "fusion", "kalman", "used by ctd4"),
    ],
)
def test_a_setting_the_agent_ignores_is_warned_about_in_one_line(agent, key, value, why):
    with pytest.warns(QbinsWarning, match=rf"{key}=.* is ignored by {agent} \({why}"):
        qbins.make_config(agent, "Pendulum-v1", **{key: value})


def test_settings_the_agent_uses_are_not_warned_about():
    with warnings.catch_warnings():
        warnings.simplefilter("error", QbinsWarning)
        qbins.make_config("ce_plus", "Pendulum-v1", twin_reduce="mean", hl_gauss_sigma=0.5)
        qbins.make_config("sac", "Pendulum-v1", alpha_lr=1e-3, n_critics=2)
        qbins.make_config("ctd4", "Pendulum-v1", fusion="kalman", policy_delay=3)


def test_a_task_without_a_preset_gets_the_automatic_support_for_categorical_critics():
    import tests.faulty_envs  # noqa: F401

    cfg = qbins.make_config("ce", "tests.faulty_envs:CustomPendulum-v0")
    assert cfg.support == "auto" and cfg.support_reach == 4.0
    assert qbins.make_config("sac", "tests.faulty_envs:CustomPendulum-v0").support == "fixed"
    fixed = qbins.make_config("ce", "tests.faulty_envs:CustomPendulum-v0", v_min=-10.0, v_max=10.0)
    assert fixed.support == "fixed"  # a support the user gave is kept
    assert qbins.make_config("ce", "Pendulum-v1").support == "fixed"  # a preset's support is kept


def test_a_task_without_a_preset_says_which_budget_it_guessed():
    import tests.faulty_envs  # noqa: F401

    guess = r"CustomPendulum-v0 has no task preset: it trains with qbins's defaults steps=20,000, warmup_steps="
    # from Python the warning speaks Python ...
    with pytest.warns(
        QbinsWarning, match=guess + r".*\(change them with qbins\.train\(\.\.\., steps=N, warmup_steps=N"
    ):
        qbins.make_config("sac", "tests.faulty_envs:CustomPendulum-v0")
    with pytest.warns(
        QbinsWarning, match=r"defaults eval_every=[\d,]+ \(change them with qbins\.train\(\.\.\., eval_every=N\)"
    ):
        qbins.make_config("ce", "tests.faulty_envs:CustomPendulum-v0", steps=500, warmup_steps=100)
    # ... and from the command line, the CLI's syntax
    p = _cli("train", "--env", "tests.faulty_envs:CustomPendulum-v0", "--steps", "0", "--dry-run")
    assert "(change them with --set warmup_steps=N --set eval_every=N)" in p.stderr, p.stderr
    with warnings.catch_warnings():
        warnings.simplefilter("error", QbinsWarning)  # nothing guessed, nothing said; a preset's task says nothing
        qbins.make_config("ce", "tests.faulty_envs:CustomPendulum-v0", steps=500, warmup_steps=100, eval_every=0)
        qbins.make_config("ce", "Pendulum-v1")


def test_run_files_honour_the_umask_and_stale_temporaries_are_removed(tmp_path):
    io.write_json(tmp_path / "a.json", {"x": 1})
    mask = os.umask(0)
    os.umask(mask)
    with open(tmp_path / "b.json", "w") as fh:  # what open() gives a new file here
        fh.write("{}")
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o666 & ~mask == (tmp_path / "b.json").stat().st_mode & 0o777
    (tmp_path / ".resume.pt.abc123.tmp").write_bytes(b"half")
    assert io.remove_stale_temps(tmp_path) == [tmp_path / ".resume.pt.abc123.tmp"]
    assert not list(tmp_path.glob(".*.tmp"))


def test_an_interrupted_study_saves_its_runs_in_flight_and_its_rerun_continues_them(tmp_path):
    env = "tests.faulty_envs:StudyInterruptedPendulum-v0"  # seed 2's worker sends the study SIGINT at step 150
    sets = {**SMALL, "steps": 300}

    def study(out, marker):
        cmd = [*QBINS, "study", "--envs", env, "--agents", "ce", "--seeds", "2", "--out", str(out), "--workers", "1"]
        env_vars = {**os.environ, "QBINS_TEST_SIGNAL_MARKER": marker}
        return subprocess.run(
            [*cmd, *cli_sets(sets)], capture_output=True, text=True, env=env_vars, timeout=600, preexec_fn=at_a_terminal
        )

    done = tmp_path / "fired"
    done.touch()
    assert study(tmp_path / "ref", str(done)).returncode == 0
    p = study(tmp_path / "run", str(tmp_path / "marker"))
    assert p.returncode == 130 and "rerun the same command to continue" in p.stderr, p.stderr
    [run] = (tmp_path / "run").glob("*/ce/seed_2")
    assert (run / "resume.pt").is_file() and not (run / "summary.json").exists()
    again = study(tmp_path / "run", str(tmp_path / "marker"))
    assert again.returncode == 0, again.stderr
    import pandas as pd

    assert pd.read_csv(tmp_path / "run" / "results.csv").resumed.tolist() == [True]
    [ref] = (tmp_path / "ref").glob("*/ce/seed_2")
    assert_same_run(ref, run)


def _cli(*args):
    return subprocess.run([*QBINS, *args], capture_output=True, text=True)


def test_a_relative_module_env_id_is_one_line():
    p = _cli("train", "--env", ".foo:Bar-v0", "--steps", "10")
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and "unknown env id '.foo:Bar-v0'" in lines[0], p.stderr


def test_a_mistyped_set_key_suggests_the_key():
    p = _cli("train", "--set", "actor_l=1", "--dry-run", "--steps", "0")
    assert p.returncode == 2 and "did you mean actor_lr" in p.stderr and "alpha_lr, batch_size" not in p.stderr


def test_cli_warnings_are_one_line_and_box2d_is_quiet():
    p = _cli(
        "train", "--agent", "sac", "--env", "BipedalWalker-v3", "--set", "target_noise=0.2", "--dry-run", "--steps", "0"
    )
    assert p.returncode == 0, p.stderr
    assert "qbins: warning: target_noise=0.2 is ignored by sac" in p.stderr
    assert "Swig" not in p.stderr and "swigvarlink" not in p.stderr and "DeprecationWarning" not in p.stderr


def test_torch_compiles_deprecation_warning_is_filtered_by_the_cli():
    # inductor imports this module while compiling; it warns at import (torch's own use of torch.jit.script_method)
    imp = "import torch.fx.experimental.optimization"
    plain = subprocess.run([sys.executable, "-W", "default", "-c", imp], capture_output=True, text=True)
    assert "script_method` is deprecated" in plain.stderr  # the cause is still there: the filter is not idle
    code = f"from qbins.cli import main; main(['train', '--dry-run', '--steps', '0']); {imp}"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0 and "DeprecationWarning" not in p.stderr, p.stderr


def test_evaluate_has_threads_and_shows_its_defaults():
    h = _cli("evaluate", "--help").stdout
    h = " ".join(h.split())  # argparse wraps lines
    assert "--threads" in h and "default: 100" in h and "default: the run's own test seeds" in h


def test_resume_keeps_what_the_run_decided_at_its_start(tmp_path, monkeypatch):
    import torch

    from qbins import fastpath
    from qbins.training import loop

    p = _train("tests.faulty_envs:InterruptedPendulum-v0", tmp_path / "run", str(tmp_path / "m"), "--set", "threads=0")
    assert p.returncode == 130, p.stderr
    saved = torch.load(tmp_path / "run" / "resume.pt", weights_only=True)["loop"]
    assert saved["compiled"] is False and "too few" in saved["compile_reason"]
    assert saved["precision"] == "fp32" and saved["threads"] >= 1
    # another process would decide otherwise (e.g. a longer measured compile break-even): the run does not
    monkeypatch.setattr(loop, "decide_compile", lambda *a: (True, "changed"))
    monkeypatch.setattr(fastpath.ThreadShare, "refresh", lambda self: None)
    run = qbins.resume(tmp_path / "run")
    assert run.summary["compiled"] is False and run.summary["torch_threads"] == saved["threads"]


def test_train_accepts_what_sb3_users_pass():
    import gymnasium as gym
    from gymnasium.envs.classic_control import PendulumEnv
    from gymnasium.wrappers import TimeLimit

    tiny = dict(steps=300, warmup_steps=100, hidden=(16, 16), batch_size=16, test_episodes=1, q_episodes=1)
    tiny.update(eval_every=0, threads=1, progress=False)
    assert qbins.train("ce", gym.make("Pendulum-v1"), **tiny).config.env == "Pendulum-v1"  # its preset applies
    by_factory = qbins.train("ce", lambda: TimeLimit(PendulumEnv(), 200), **tiny)
    by_instance = qbins.train("ce", TimeLimit(PendulumEnv(), 200), **tiny)
    assert by_factory.config.env.startswith("qbins-user/") and by_instance.config.env.startswith("qbins-user/")
    assert by_factory.summary["eval_return_mean"] == by_instance.summary["eval_return_mean"]
    assert by_instance.evaluate(episodes=1).shape == (1,)  # fresh envs for evaluation

    class NoCopy(TimeLimit):
        def __deepcopy__(self, memo):
            raise TypeError("holds a socket")

    with pytest.raises(QbinsError, match="cannot be made again .* pass a zero-argument factory"):
        qbins.train("ce", NoCopy(PendulumEnv(), 200), **tiny)
    with pytest.raises(QbinsError, match="expected a Gymnasium id"):
        qbins.train("ce", 3, **tiny)


def test_python_train_shows_progress_unless_told_not_to(capfd):
    tiny = dict(steps=300, warmup_steps=100, hidden=(16, 16), batch_size=16, test_episodes=1, q_episodes=1)
    qbins.train("ce", "Pendulum-v1", eval_every=0, threads=1, **tiny)
    assert "step 300/300" in capfd.readouterr().err
    qbins.train("ce", "Pendulum-v1", eval_every=0, threads=1, progress=False, **tiny)
    assert "step 300/300" not in capfd.readouterr().err


def test_importing_a_users_module_is_said(tmp_path):
    (tmp_path / "my_tasks.py").write_text(
        "import gymnasium as gym\n"
        "gym.register(id='MyPendulum-v0', entry_point='gymnasium.envs.classic_control:PendulumEnv', "
        "max_episode_steps=200)\n"
    )
    train = [*QBINS, "train", "--env", "my_tasks:MyPendulum-v0", "--out", "run", *cli_sets(SMALL), "--steps", "300"]
    p = subprocess.run(train, capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 0 and "importing module" not in p.stderr, p.stderr  # the user named it: no notice
    p = subprocess.run([*QBINS, "evaluate", "run", "--episodes", "1"], capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert (
        "qbins: importing module 'my_tasks' for env 'my_tasks:MyPendulum-v0' (named by run/checkpoint.pt)" in p.stderr
    )


def test_the_docs_example_of_a_users_own_loop_runs():
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "docs" / "usage.md").read_text()
    [block] = [b for b in re.findall(r"```python\n(.*?)```", readme, re.S) if "CategoricalCritic(" in b]
    assert len(block.strip().splitlines()) <= 40
    namespace: dict = {}
    exec(compile(block, "docs/usage.md", "exec"), namespace)  # noqa: S102 (our own docs)
    q = namespace["critic"].q_value(namespace["o"], namespace["actor"](namespace["o"]))
    assert torch_isfinite(q)


def test_the_readme_first_run_runs_as_written(tmp_path, monkeypatch, capsys):
    """README's first run, with a budget of 300 steps instead of 10,000 (the calls as written)."""
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    [block] = [b for b in re.findall(r"```python\n(.*?)```", readme, re.S) if 'out="runs/first"' in b]
    assert "steps=10_000" in block
    monkeypatch.chdir(tmp_path)
    short = block.replace("steps=10_000", "steps=300, warmup_steps=100, batch_size=16, q_episodes=1")
    namespace: dict = {}
    exec(compile(short, "README.md", "exec"), namespace)  # noqa: S102 (our own README)
    assert namespace["returns"].shape == (10,) and namespace["action"].shape == (1,)
    assert capsys.readouterr().out.startswith("Run(ce_plus on Pendulum-v1, seed 1, 300 steps, test return")
    assert namespace["run"].summary["total_steps"] == 300 and (tmp_path / "runs" / "first" / "summary.json").is_file()


def torch_isfinite(x) -> bool:
    import torch

    return bool(torch.isfinite(x).all())


def _cuda() -> bool:
    import torch

    return torch.cuda.is_available()


@pytest.mark.skipif(not _cuda(), reason="needs a CUDA GPU")
def test_cuda_populations_give_each_seed_its_own_device_stream(tmp_path):
    from qbins.training import train_population

    kw = dict(steps=400, warmup_steps=100, hidden=(32, 32), batch_size=32, eval_every=0, test_episodes=1)
    kw.update(q_episodes=1, threads=1, compile=False, device="cuda")
    cfgs = [qbins.make_config("td3", "Pendulum-v1", seed=s, **kw) for s in (1, 2, 3)]
    a = train_population([cfgs[0], cfgs[1]], [tmp_path / "a1", tmp_path / "a2"])
    b = train_population([cfgs[0], cfgs[2]], [tmp_path / "b1", tmp_path / "b3"])
    assert a[0][0]["eval_return_mean"] == b[0][0]["eval_return_mean"]  # seed 1 does not depend on its neighbour
    assert_same_run(tmp_path / "a1", tmp_path / "b1")


@pytest.mark.slow
def test_a_task_without_a_preset_learns_with_the_default_automatic_support():
    # also the slow suite's learning test of ce_plus, the agent recommended for the paper's small tasks
    # (on Pendulum's preset support it reached -134 to -162 at 10k, seeds 1-5, docs/studies/critic-ablation)
    import tests.faulty_envs  # noqa: F401  (CustomPendulum-v0: Pendulum without qbins's preset)

    run = qbins.train("ce_plus", "tests.faulty_envs:CustomPendulum-v0", seed=1, steps=10_000, test_episodes=20)
    assert run.config.support == "auto" and float(run.agent.critic.atoms[-1]) > 1_000  # widened by the reach
    assert run.summary["eval_return_mean"] >= -250, run.summary  # measured: -134.4 (seed 1, 20 test episodes)


@pytest.mark.parametrize("kind", ["object", "junk", "truncated"])
def test_a_bad_checkpoints_error_is_whole_and_gives_no_unsafe_advice(tmp_path, kind):
    from qbins.training.state import load_torch

    path = tmp_path / "checkpoint.pt"
    if kind == "object":
        torch.save({"a": QbinsWarning("x")}, path)  # a pickled object of a class: refused, never run
    elif kind == "junk":
        path.write_bytes(os.urandom(300))
    else:
        torch.save({"a": torch.ones(3)}, path)
        path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(QbinsError) as e:
        load_torch(path)
    msg = str(e.value)
    assert msg.startswith(f"cannot load {str(path)!r}: not a valid qbins checkpoint (") and msg.endswith(")")
    assert "weights_only" not in msg and "safe_globals" not in msg and "trust" not in msg and "\n" not in msg
    assert "\x1b" not in msg
    if kind == "object":
        assert "qbins.errors.QbinsWarning" in msg
