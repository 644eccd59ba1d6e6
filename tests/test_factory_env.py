"""A run trained on a factory or an env instance loads and evaluates later, in another process,
given the env; without it, the error says how to pass it."""

import subprocess
import sys

import numpy as np
import pytest

import qbins

TINY = dict(steps=300, warmup_steps=100, batch_size=16, hidden=(16, 16), test_episodes=1, q_episodes=1)
TINY |= dict(eval_every=0, threads=1, progress=False)


def _factory():
    from gymnasium.envs.classic_control import PendulumEnv
    from gymnasium.wrappers import TimeLimit

    return TimeLimit(PendulumEnv(), 200)


def test_a_factory_run_evaluates_in_a_new_process_given_the_env(tmp_path):
    run = qbins.train("ce", _factory, out=tmp_path / "r", **TINY)
    assert run.config.env.startswith("qbins-user/")
    code = (
        "import qbins, sys\n"
        f"run = qbins.load({str(tmp_path / 'r')!r})\n"
        "try:\n    run.evaluate(episodes=1)\nexcept qbins.QbinsError as e:\n    print('ERR', e)\n"
        "from gymnasium.envs.classic_control import PendulumEnv\nfrom gymnasium.wrappers import TimeLimit\n"
        f"again = qbins.load({str(tmp_path / 'r')!r}, env=lambda: TimeLimit(PendulumEnv(), 200))\n"
        "print('RET', again.evaluate(episodes=2, seed=7).round(6).tolist())\n"
        "print('RET2', run.evaluate(episodes=2, seed=7, env='Pendulum-v1').round(6).tolist())\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    err = next(line for line in p.stdout.splitlines() if line.startswith("ERR"))
    assert "exists only in the process that trained it): pass the env" in err and "--env ID" in err
    ret = next(line for line in p.stdout.splitlines() if line.startswith("RET "))
    want = run.evaluate(episodes=2, seed=7).round(6).tolist()
    assert ret == f"RET {want}" and f"RET2 {want}" in p.stdout  # the same task: the same returns


def test_qbins_evaluate_takes_the_env(tmp_path):
    qbins.train("ce", _factory, out=tmp_path / "r", **TINY)
    cmd = [sys.executable, "-m", "qbins.cli", "evaluate", str(tmp_path / "r"), "--episodes", "2"]
    p = subprocess.run(cmd, capture_output=True, text=True)
    assert p.returncode == 2 and "qbins evaluate RUN_DIR --env ID" in p.stderr and "Traceback" not in p.stderr
    p = subprocess.run([*cmd, "--env", "Pendulum-v1"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr


def test_an_instance_run_predicts_with_the_env_given():
    import gymnasium as gym

    run = qbins.train("ce", gym.make("Pendulum-v1"), **TINY)
    obs = np.zeros(3, np.float32)
    assert run.predict(obs).shape == (1,)
    with pytest.raises(qbins.QbinsError, match="episodes=0 is invalid"):
        run.evaluate(episodes=0)
