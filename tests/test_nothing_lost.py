"""Nothing lost, nothing silently different: a failed extension changes no file, an interrupted run
or extension can be loaded and evaluated, ``--resume`` refuses the flags it would ignore."""

import os
import signal

import numpy as np
import pytest
import torch

import qbins
from qbins import io
from qbins.cli import main
from qbins.errors import QbinsError
from tests.test_extend import BASE


def _files(run_dir):
    """Every file of the run (TensorBoard's too) by relative path, with its bytes."""
    return {str(p.relative_to(run_dir)): p.read_bytes() for p in sorted(run_dir.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("fin") / "r"
    qbins.train("ce", "Pendulum-v1", steps=300, out=out, progress=False, **BASE)
    return out


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def _corrupt(path):
    path.write_bytes(b"not a checkpoint at all")


def _other_version(path):
    saved = torch.load(path, weights_only=True)
    sd = saved["agent"]["state_dict"]
    sd.pop(next(iter(sd)))  # a network without one of its tensors: a file from another qbins
    torch.save(saved, path)


@pytest.mark.parametrize("spoil", [_corrupt, _other_version])
def test_a_failed_extension_leaves_every_file_of_the_finished_run_byte_identical(finished, tmp_path, spoil):
    run = _copy(finished, tmp_path / "r")
    spoil(run / "resume.pt")
    before = _files(run)
    with pytest.raises(QbinsError, match="resume.pt"):
        qbins.resume(run, steps=600)
    assert _files(run) == before
    assert qbins.load(run).summary["total_steps"] == 300  # still the finished run


def test_a_failed_extension_from_the_cli_is_one_line_and_changes_nothing(finished, tmp_path, capsys):
    run = _copy(finished, tmp_path / "r")
    _corrupt(run / "resume.pt")
    before = _files(run)
    assert main(["train", "--resume", str(run), "--steps", "600"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "resume.pt" in err and "not a valid qbins checkpoint" in err
    assert _files(run) == before


def _interrupt_at(step):
    """A callback that sends one SIGINT (Ctrl-C) at the first event at or after ``step`` (a second
    one would stop the run at once, unsaved)."""
    sent = []

    def callback(info):
        if info.step >= step and not sent:
            sent.append(info.step)
            os.kill(os.getpid(), signal.SIGINT)

    return callback


def test_an_interrupted_extension_keeps_the_finished_model_and_is_evaluable_at_the_interruption(finished, tmp_path):
    run = _copy(finished, tmp_path / "r")
    old_ckpt, old_summary = (run / "checkpoint.pt").read_bytes(), (run / "summary.json").read_bytes()
    with pytest.raises(KeyboardInterrupt):
        qbins.resume(run, steps=1000, callbacks=[_interrupt_at(450)])
    # the extension is unfinished: summary.json is gone (so studies and --resume continue it), the
    # finished run's model and summary are kept beside its newer resume point
    assert not (run / "summary.json").exists()
    assert (run / "checkpoint.pt").read_bytes() == old_ckpt
    assert (run / "previous_summary.json").read_bytes() == old_summary
    loaded = qbins.load(run)
    at = loaded.summary["total_steps"]
    assert not loaded.finished and 450 <= at < 1000 and "unfinished at step" in repr(loaded)
    old = torch.load(run / "checkpoint.pt", weights_only=True)["state_dict"]
    new = loaded.agent.state_dict()
    assert any(not torch.equal(old[k], new[k]) for k in old)  # the policy at the interruption, not the old one
    assert loaded.evaluate(episodes=1).shape == (1,)
    # continuing it finishes the extension: its own model and summary replace the kept ones
    done = qbins.resume(run)
    assert done.summary["total_steps"] == 1000 and not (run / "previous_summary.json").exists()
    assert (run / "checkpoint.pt").read_bytes() != old_ckpt and qbins.load(run).finished


def test_an_interrupted_run_is_evaluable_from_the_cli_and_says_it_is_unfinished(tmp_path, capsys):
    out = tmp_path / "r"
    with pytest.raises(KeyboardInterrupt):
        qbins.train("ce", "Pendulum-v1", steps=2000, out=out, progress=False, callbacks=[_interrupt_at(350)], **BASE)
    assert not (out / "checkpoint.pt").exists() and (out / "resume.pt").is_file()
    capsys.readouterr()
    assert main(["evaluate", str(out), "--episodes", "2"]) == 0
    captured = capsys.readouterr()
    assert "is unfinished: evaluating its policy at step" in captured.err
    result = io.read_json(out / "evaluation.json")
    assert result["unfinished"] is True and result["step"] >= 350 and len(result["returns"]) == 2
    run = qbins.load(out)
    assert np.array_equal(run.evaluate(episodes=2), np.asarray(result["returns"]))


def test_a_run_with_no_policy_yet_is_refused_in_one_line(tmp_path):
    (tmp_path / "r").mkdir()
    io.write_json(tmp_path / "r" / "config.json", qbins.make_config("ce").to_dict())
    with pytest.raises(QbinsError, match="neither checkpoint.pt nor resume.pt"):
        qbins.load(tmp_path / "r")


@pytest.mark.parametrize(
    "extra, named",
    [
        (["--set", "gamma=0.9"], "--set gamma=0.9"),
        (["--agent", "sac"], "--agent sac"),
        (["--env", "MountainCarContinuous-v0"], "--env MountainCarContinuous-v0"),
        (["--seed", "7"], "--seed 7"),
        (["--out", "elsewhere"], "--out elsewhere"),
        (["--no-compile", "--force"], "--no-compile, --force"),
    ],
)
def test_resume_refuses_every_flag_it_would_ignore(finished, tmp_path, capsys, extra, named):
    run = _copy(finished, tmp_path / "r")
    before = _files(run)
    assert main(["train", "--resume", str(run), "--steps", "600", *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and named in err and "only --steps may change" in err
    assert _files(run) == before


def test_an_env_instance_with_its_own_time_limit_is_used_as_given():
    import gymnasium as gym

    from qbins.envs import make_env

    cfg = qbins.make_config("sac", gym.make("Pendulum-v1", max_episode_steps=50), gamma="auto")
    assert cfg.env != "Pendulum-v1" and cfg.gamma == pytest.approx(0.95)  # clip((50/5 - 1) / (50/5)) = 0.9 -> 0.95
    env = make_env(cfg.env)
    env.reset(seed=0)
    steps = 1
    while not any(env.step(env.action_space.sample())[2:4]):
        steps += 1
    assert steps == 50
    # equal in everything that changes training: the registered id, its preset applies
    assert qbins.make_config("sac", gym.make("Pendulum-v1", max_episode_steps=200)).env == "Pendulum-v1"
    assert qbins.make_config("sac", gym.make("Pendulum-v1")).env == "Pendulum-v1"
    assert qbins.make_config("sac", gym.make("Pendulum-v1", g=9.0)).env != "Pendulum-v1"


@pytest.mark.parametrize("agent", ["sac", "td3", "ctd4"])
def test_lower_bound_vmin_is_divided_by_the_reward_scale_as_the_rewards_are(agent):
    from qbins.agents import build_agent
    from tests.test_agents import batch

    cfg = qbins.make_config(agent, "Pendulum-v1", reward_scale="auto", lower_bound="vmin", v_min=-50.0, hidden=(8,))
    a = build_agent(cfg, 3, 1)
    b = a.prepare(batch(seed=0))
    a.value_scale.fill_(1132.0)
    assert torch.allclose(a.lower_bound(b), torch.full_like(b.reward, -50.0 / 1132.0))
    plain = build_agent(qbins.make_config(agent, "Pendulum-v1", lower_bound="vmin", v_min=-50.0, hidden=(8,)), 3, 1)
    assert torch.equal(plain.lower_bound(b), torch.full_like(b.reward, -50.0))  # unscaled: in task units


def test_lower_bound_vmin_of_a_scaled_categorical_critic_is_its_lowest_atom():
    from qbins.agents import build_agent
    from tests.test_agents import batch

    a = build_agent(qbins.make_config("sac_ce", "Pendulum-v1", support="scaled", lower_bound="vmin", hidden=(8,)), 3, 1)
    a.value_scale.fill_(1132.0)
    assert torch.equal(a.lower_bound(batch(seed=0)), torch.full((batch(seed=0).reward.shape[0],), -5.0))


def test_the_same_number_rules_everywhere(finished, capsys):
    assert qbins.make_config("ce", steps=1e5, eval_every=np.int64(500)).steps == 100_000
    for bad in (2.5, "100k", True):
        with pytest.raises(QbinsError, match="steps=.* is invalid: expected an integer"):
            qbins.make_config("ce", steps=bad)
    assert main(["evaluate", str(finished), "--episodes", "2e0"]) == 0
    assert len(io.read_json(finished / "evaluation.json")["returns"]) == 2
    assert qbins.load(finished).evaluate(episodes=1.0).shape == (1,)
    with pytest.raises(QbinsError, match="episodes=1.5 is invalid"):
        qbins.load(finished).evaluate(episodes=1.5)
    with pytest.raises(SystemExit):
        main(["evaluate", str(finished), "--episodes", "1.5"])
    assert "is not a whole number of episodes" in capsys.readouterr().err


def test_mistyped_names_and_values_say_what_is_allowed():
    with pytest.raises(QbinsError, match="unknown agent 'sac-ce': did you mean sac_ce"):
        qbins.make_config("sac-ce")
    with pytest.raises(QbinsError, match=r"gamma='autoo' is invalid: expected a number, .* or auto"):
        qbins.make_config("sac", gamma="autoo")
    from qbins.config import parse_value

    with pytest.raises(QbinsError, match=r"hidden='256x256' is invalid: .* e\.g\. 256,256"):
        parse_value("hidden", "256x256")


# loads the file in a process where importing qbins or gymnasium fails, and no torch warning passes
_LOADERS = {
    "pt2": "p = torch.export.load(sys.argv[1]).module(); act = lambda o: p(torch.from_numpy(o)).detach().numpy()",
    "onnx": "import onnxruntime as rt; s=rt.InferenceSession(sys.argv[1]); act = lambda x: s.run(None, {'obs': x})[0]",
}


def _act_elsewhere(policy, obs, tmp_path) -> np.ndarray:
    import subprocess
    import sys

    np.save(tmp_path / "obs.npy", obs)
    code = (
        "import sys, warnings; warnings.simplefilter('error', DeprecationWarning); "
        "sys.modules['qbins'] = sys.modules['gymnasium'] = None; import numpy as np, torch; "
        + _LOADERS[policy.suffix[1:]]
        + "; np.save(sys.argv[3], act(np.load(sys.argv[2])))"
    )
    args = [sys.executable, "-c", code, str(policy), str(tmp_path / "obs.npy"), str(tmp_path / "a.npy")]
    subprocess.run(args, check=True, cwd=tmp_path)
    return np.load(tmp_path / "a.npy")


@pytest.mark.parametrize("agent, sets", [("sac_ce", dict(obs_norm=True, support="scaled")), ("td3", {})])
def test_an_exported_policy_acts_as_predict_without_qbins(tmp_path, agent, sets, capsys):
    """A torch.export program with the normaliser and the action bounds inside: loaded with plain
    torch.export.load in a process that cannot import qbins or gymnasium, its actions on any batch
    size equal ``run.predict``'s; written without a warning."""
    import warnings

    out = tmp_path / "r"
    run = qbins.train(agent, "MountainCarContinuous-v0", steps=300, out=out, progress=False, **{**BASE, **sets})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert main(["export", str(out), "--out", str(tmp_path / "policy.pt2")]) == 0
    obs = (np.random.default_rng(0).normal(size=(64, 2)) * [0.5, 0.05] + [-0.5, 0.0]).astype(np.float32)
    for batch in (obs, obs[:1]):
        got = _act_elsewhere(tmp_path / "policy.pt2", batch, tmp_path)
        assert np.array_equal(got, run.predict(batch))
    assert -1.0 <= got.min() and got.max() <= 1.0  # MountainCar's bounds
    assert main(["export", str(out), "--out", str(tmp_path / "policy.pt")]) == 2
    assert "TorchScript is no longer written" in capsys.readouterr().err


def test_an_onnx_policy_acts_as_predict_without_qbins(tmp_path):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    run = qbins.train("sac_ce", "Pendulum-v1", steps=300, progress=False, **{**BASE, "obs_norm": True})
    path = run.export(tmp_path / "policy.onnx")
    obs = np.random.default_rng(1).normal(size=(32, 3)).astype(np.float32)
    for batch in (obs, obs[:1]):
        assert np.allclose(_act_elsewhere(path, batch, tmp_path), run.predict(batch), atol=1e-5)


def test_snapshots_keep_the_policy_of_each_evaluation(tmp_path, capsys):
    out = tmp_path / "r"
    sets = {**BASE, "eval_every": 100, "eval_episodes": 1, "keep_snapshots": True}
    run = qbins.train("sac", "Pendulum-v1", steps=400, out=out, progress=False, **sets)
    from qbins.training.rundir import snapshot_steps

    assert snapshot_steps(out) == [100, 200, 300, 400]
    at200 = qbins.load(out, step=200)
    assert "snapshot at step 200" in repr(at200)
    obs = np.random.default_rng(0).normal(size=(8, 3)).astype(np.float32)
    assert not np.array_equal(at200.predict(obs), run.predict(obs))  # the policy then, not the final one
    assert np.array_equal(qbins.load(out, step=400).predict(obs), run.predict(obs))  # the last evaluation's
    # evaluated as it was then: its evaluation's return is the periodic evaluation's at that step
    import pandas as pd

    m = pd.read_csv(out / "metrics.csv")
    periodic = m[(m.split == "eval") & (m.metric == "return_mean") & (m.step == 200)].value.item()
    from qbins.training.episodes import eval_seed

    assert at200.evaluate(episodes=1, seed=eval_seed(1, 200))[0] == pytest.approx(periodic)
    assert main(["evaluate", str(out), "--step", "0.2k", "--episodes", "1"]) == 0
    assert io.read_json(out / "evaluation_step_200.json")["snapshot_step"] == 200
    with pytest.raises(QbinsError, match="no snapshot at step 250: its snapshots are at 100, 200, 300, 400"):
        qbins.load(out, step=250)


def test_without_keep_snapshots_no_snapshot_is_written(finished):
    assert not (finished / "snapshots").exists()
    with pytest.raises(QbinsError, match="none \\(train with keep_snapshots=true"):
        qbins.load(finished, step=200)


def _saved_mid_run(out, at=400):
    """A callback recording whether ``out`` held a resume.pt at the first episode end at or after ``at``."""
    seen = []

    def callback(info):
        if info.event == "episode" and info.step >= at and not seen:
            seen.append((out / "resume.pt").is_file())

    return seen, callback


def test_saving_by_wall_time_saves_mid_run_and_changes_nothing_in_the_run(tmp_path):
    sets = {**BASE, "checkpoint_every": 10_000}
    seen_a, cb_a = _saved_mid_run(tmp_path / "a")
    qbins.train("ce", "Pendulum-v1", steps=600, out=tmp_path / "a", progress=False, checkpoint_minutes=0,
                callbacks=[cb_a], **sets)  # fmt: skip
    seen_b, cb_b = _saved_mid_run(tmp_path / "b")
    qbins.train("ce", "Pendulum-v1", steps=600, out=tmp_path / "b", progress=False, checkpoint_minutes=1e-9,
                callbacks=[cb_b], **sets)  # fmt: skip
    assert seen_a == [False] and seen_b == [True]  # by steps alone a 600-step run saves nothing before its end
    from tests.helpers import assert_same_run

    assert_same_run(tmp_path / "a", tmp_path / "b")


def test_a_short_run_killed_with_sigkill_resumes_from_its_wall_time_save(tmp_path):
    import subprocess
    import sys
    import time

    from tests.helpers import assert_same_run

    sets = {**BASE, "checkpoint_every": 10_000, "checkpoint_minutes": 1e-9, "eval_every": 0}
    qbins.train("ce", "Pendulum-v1", steps=1200, out=tmp_path / "ref", progress=False, **sets)
    out = str(tmp_path / "k")
    code = f"import qbins; qbins.train('ce', 'Pendulum-v1', steps=1200, out={out!r}, progress=False, **{sets!r})"
    proc = subprocess.Popen([sys.executable, "-c", code])
    deadline = time.monotonic() + 120
    while not (tmp_path / "k" / "resume.pt").is_file() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (tmp_path / "k" / "summary.json").exists()  # killed before it finished
    qbins.resume(tmp_path / "k", progress=False)
    assert_same_run(tmp_path / "ref", tmp_path / "k")


def test_resume_without_a_resume_point_says_how_to_start_again(tmp_path, capsys):
    out = tmp_path / "r"
    out.mkdir()
    cfg = qbins.make_config("ce", "Pendulum-v1", steps=300, **BASE)
    io.write_json(out / "config.json", cfg.to_dict())
    assert main(["train", "--resume", str(out)]) == 2
    err = capsys.readouterr().err
    assert "has no resume.pt" in err and "--force" in err and len(err.strip().splitlines()) == 1
