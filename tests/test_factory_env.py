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


class _BreaksWhenRemade:
    """An env whose own code fails when made a second time (a flag set after the first)."""

    made = 0

    def __new__(cls, *args, **kwargs):
        from gymnasium.envs.classic_control import PendulumEnv

        cls.made += 1
        if cls.made > 1:
            raise RuntimeError("simulator licence already in use")
        return PendulumEnv()


def test_an_env_that_fails_when_remade_from_its_spec_warns_once_and_is_deep_copied():
    import warnings

    import gymnasium as gym

    from qbins.api import env_id
    from qbins.errors import QbinsWarning

    gym.register(id="qbins-test/BreaksWhenRemade-v0", entry_point=_BreaksWhenRemade, max_episode_steps=200)
    env = gym.make("qbins-test/BreaksWhenRemade-v0", max_episode_steps=50)  # a spec unlike the registered one
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        first, second = env_id(env), env_id(env)
    ours = [w for w in caught if issubclass(w.category, QbinsWarning)]
    assert len(ours) == 1 and "RuntimeError: simulator licence already in use" in str(ours[0].message)
    assert first.startswith("qbins-user/") and second.startswith("qbins-user/")
    assert gym.make(first).reset(seed=0)[0].shape == (3,)  # made from a deep copy, not from the spec


def test_an_env_remade_from_its_spec_gives_no_warning():
    import warnings

    import gymnasium as gym

    from qbins.api import env_id

    env = gym.make("Pendulum-v1", max_episode_steps=50)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        new = env_id(env)
    assert gym.make(new).spec.max_episode_steps == 50
