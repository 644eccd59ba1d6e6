"""DeepMind Control tasks through shimmy: ids as shimmy registers them, Dict observations flattened
in sorted key order, the task's own time limit read by gamma=auto, every agent trains on them."""

import numpy as np
import pytest

import qbins
from qbins.envs import FlattenDictObservation, make_env, task_name, time_limit
from qbins.errors import QbinsError

pytest.importorskip("shimmy")
pytest.importorskip("dm_control")

TINY = dict(steps=120, warmup_steps=60, batch_size=16, hidden=(16, 16), test_episodes=1, q_episodes=0)
TINY |= dict(eval_every=0, threads=1, progress=False, compile=False)


def test_observations_are_flat_float32_in_sorted_key_order_and_stable_across_resets():
    import gymnasium as gym

    raw = gym.make("dm_control/walker-walk-v0")
    env = make_env("dm_control/walker-walk-v0", seed=1)
    keys = sorted(raw.observation_space.spaces)
    assert keys == ["height", "orientations", "velocity"]
    o_raw, _ = raw.reset(seed=3)
    o, _ = env.reset(seed=3)
    want = np.concatenate([np.asarray(o_raw[k], np.float32).ravel() for k in keys])
    assert o.dtype == np.float32 and o.shape == (24,) and np.array_equal(o, want)
    for seed in (4, 5):  # the layout does not depend on the reset
        o_raw, _ = raw.reset(seed=seed)
        o, _ = env.reset(seed=seed)
        assert np.array_equal(o[:1], np.asarray([o_raw["height"]], np.float32).ravel())
        assert np.array_equal(o[-9:], o_raw["velocity"].astype(np.float32))


def test_flattening_is_by_sorted_key_whatever_order_the_space_lists():
    import gymnasium as gym

    class TwoKeys(gym.Env):
        observation_space = gym.spaces.Dict({"b": gym.spaces.Box(-1, 1, (2,)), "a": gym.spaces.Box(-1, 1, (1, 2))})
        action_space = gym.spaces.Box(-1, 1, (1,))

    w = FlattenDictObservation(TwoKeys())
    got = w.observation({"b": np.array([5.0, 6.0]), "a": np.array([[1.0, 2.0]])})
    assert w.keys == ("a", "b") and np.array_equal(got, np.array([1, 2, 5, 6], np.float32))


def test_the_task_time_limit_sets_the_discount():
    assert time_limit("dm_control/cheetah-run-v0") == 1000
    cfg = qbins.make_config("sac_ce_recipe", "dm_control/cheetah-run-v0")
    assert cfg.gamma == pytest.approx(0.995)
    assert task_name("dm_control/cheetah-run-v0") == "cheetah-run" and task_name("Hopper-v4") == "Hopper"


def test_a_bad_dmc_id_is_one_line_naming_the_near_ones():
    with pytest.raises(QbinsError, match=r"unknown DeepMind Control id .*did you mean dm_control/cheetah-run-v0"):
        make_env("dm_control/cheetah-runn-v0")
    with pytest.raises(QbinsError, match="unknown DeepMind Control id"):
        qbins.make_config("sac", "dm_control/nothing-like-it-v0")


@pytest.mark.parametrize(
    "agent, env", [("sac_ce_recipe", "dm_control/cheetah-run-v0"), ("td3", "dm_control/walker-walk-v0")]
)
def test_agents_train_evaluate_and_load_on_dmc_tasks(tmp_path, agent, env):
    run = qbins.train(agent, env, out=tmp_path / "r", **TINY)
    assert run.summary["total_steps"] == 120 and np.isfinite(run.summary["eval_return_mean"])
    again = qbins.load(tmp_path / "r")
    obs, _ = make_env(env).reset(seed=0)
    assert np.array_equal(again.predict(obs), run.predict(obs))
    assert run.evaluate(episodes=1).shape == (1,)


def test_a_study_runs_a_dmc_task_and_compares_it_with_the_published_curves(tmp_path):
    from qbins.study import expand, run_study

    sets = {k: v for k, v in TINY.items() if k != "progress"}
    specs = expand(envs=["dm_control/cheetah-run-v0"], agents=["sac"], seeds=[1], sets=sets)
    result = run_study(specs, tmp_path / "s", workers=1, progress=False)
    assert not result.failed
    assert (tmp_path / "s" / "dm_control" / "cheetah-run-v0" / "sac" / "seed_1" / "summary.json").is_file()
    # qbins compare places the published DeepMind Control curves beside it (no MuJoCo aggregates)
    from qbins.analysis.published import mujoco_report

    text = mujoco_report(tmp_path / "s", step=120)
    assert "| cheetah-run | qbins sac |" in text and "| cheetah-run | TD-MPC2 (TD-MPC2) |" in text
    assert "SimbaV2 (UTD 1) (SimbaV2)" in text and "Not aggregated" in text


def test_an_interrupted_dmc_run_resumes_bit_for_bit(tmp_path):
    """DeepMind Control's tasks draw from a legacy RandomState: its state goes into resume.pt and the
    unfinished episode (the second, after a reset from that state) is replayed exactly."""
    from tests.helpers import assert_same_run
    from tests.test_nothing_lost import _interrupt_at

    sets = {**TINY, "steps": 1100, "eval_every": 350, "eval_episodes": 1}  # evaluations at 350, 700, 1050
    qbins.train("sac", "dm_control/cheetah-run-v0", out=tmp_path / "ref", **sets)
    with pytest.raises(KeyboardInterrupt):
        qbins.train("sac", "dm_control/cheetah-run-v0", out=tmp_path / "k", callbacks=[_interrupt_at(1050)], **sets)
    assert not (tmp_path / "k" / "summary.json").exists()
    qbins.resume(tmp_path / "k", progress=False)
    assert_same_run(tmp_path / "ref", tmp_path / "k")
