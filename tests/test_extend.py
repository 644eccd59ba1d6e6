"""Extending a finished run to more steps (SB3's ``learn(..., reset_num_timesteps=False)``):
``qbins.resume(dir, steps=N)`` and ``qbins train --resume DIR --steps N``."""

import pytest
import torch

import qbins
from qbins import io
from qbins.buffer import ReplayBuffer
from qbins.cli import main
from qbins.errors import QbinsError
from tests.helpers import assert_same_run

BASE = dict(
    warmup_steps=100,
    batch_size=16,
    hidden=(16, 16),
    test_episodes=2,
    q_episodes=1,
    eval_every=200,
    checkpoint_every=300,
    threads=1,
    compile=False,
)
EXTENDED_ONLY = ("extended_from_steps",)


@pytest.mark.parametrize(
    "agent, first, extra",
    [
        ("ce", 650, {}),  # ends mid-episode (Pendulum's episodes are 200 steps): the episode is replayed
        pytest.param("sac", 600, {}, marks=pytest.mark.slow),  # ends on an episode end
        # a buffer smaller than the budget (it wrapped), running statistics of observations and returns
        pytest.param(
            "sac_ce", 650, {"buffer_size": 300, "obs_norm": True, "support": "scaled"}, marks=pytest.mark.slow
        ),
    ],
)
def test_extending_a_finished_run_equals_the_longer_run_from_the_start(tmp_path, agent, first, extra):
    sets = {**BASE, **extra}
    whole = qbins.train(agent, "Pendulum-v1", seed=3, steps=1000, out=tmp_path / "whole", progress=False, **sets)
    short = qbins.train(agent, "Pendulum-v1", seed=3, steps=first, out=tmp_path / "ext", progress=False, **sets)
    assert short.summary["total_steps"] == first and (tmp_path / "ext" / "resume.pt").is_file()
    extended = qbins.resume(tmp_path / "ext", steps=1000)
    assert extended.summary["total_steps"] == 1000 and extended.summary["extended_from_steps"] == [first]
    assert extended.config.steps == 1000 and io.read_json(tmp_path / "ext" / "config.json")["steps"] == 1000
    assert extended.summary["eval_return_mean"] == whole.summary["eval_return_mean"]
    assert_same_run(tmp_path / "whole", tmp_path / "ext", skip=EXTENDED_ONLY)


def test_an_extension_says_that_compile_auto_was_decided_for_the_earlier_budget(tmp_path, capsys):
    sets = {**BASE, "compile": "auto"}
    qbins.train("ce", "Pendulum-v1", steps=300, out=tmp_path / "r", progress=False, **sets)
    capsys.readouterr()
    run = qbins.resume(tmp_path / "r", steps=500, progress=True)
    err = capsys.readouterr().err
    assert "chosen by compile=auto for the earlier budget of 300 steps and is kept" in err
    assert run.summary["compiled"] is False and run.summary["total_steps"] == 500


def test_extend_errors(tmp_path):
    qbins.train("ce", "Pendulum-v1", steps=300, out=tmp_path / "r", progress=False, **BASE)
    with pytest.raises(QbinsError, match=r"finished run of 300 steps: nothing to resume; .*--steps N"):
        qbins.resume(tmp_path / "r")
    with pytest.raises(QbinsError, match=r"steps=300 does not extend .* trained 300 steps already"):
        qbins.resume(tmp_path / "r", steps=300)
    for bad in (0, 2.5, "1k", True):
        with pytest.raises(QbinsError, match=r"steps=.* is invalid: give a positive integer"):
            qbins.resume(tmp_path / "r", steps=bad)
    assert (tmp_path / "r" / "summary.json").is_file()  # a refused extension touches nothing
    qbins.train("ce", "Pendulum-v1", steps=300, out=tmp_path / "n", progress=False, **{**BASE, "keep_resume": False})
    assert not (tmp_path / "n" / "resume.pt").exists()
    with pytest.raises(QbinsError, match=r"resume.pt was not kept .*keep_resume=false.*train a new run with steps=400"):
        qbins.resume(tmp_path / "n", steps=400)


def test_extend_from_the_cli_with_a_suffixed_budget(tmp_path, capsys):
    text = lambda v: ",".join(map(str, v)) if isinstance(v, tuple) else str(v).lower()  # noqa: E731
    sets = [a for k, v in BASE.items() for a in ("--set", f"{k}={text(v)}")]
    out = tmp_path / "r"
    assert main(["train", "--steps", "300", "--out", str(out), *sets]) == 0
    capsys.readouterr()
    assert main(["train", "--resume", str(out), "--steps", "0.5k"]) == 0
    assert "resuming" in capsys.readouterr().err and io.read_json(out / "summary.json")["total_steps"] == 500
    assert main(["train", "--resume", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "finished run of 500 steps" in err and len(err.splitlines()) == 1


def test_a_study_deletes_finished_runs_resume_points_unless_asked_to_keep_them(tmp_path):
    from qbins.study import expand, run_study

    specs = expand(envs=["Pendulum-v1"], agents=["ce"], seeds=(1,), sets={**BASE, "steps": 300})
    run_study(specs, tmp_path / "dropped", workers=1, progress=False)
    assert not list((tmp_path / "dropped").rglob("resume.pt"))  # a grid of buffers would fill a disk
    run_study(specs, tmp_path / "kept", workers=1, progress=False, keep_resume=True)
    [kept] = list((tmp_path / "kept").rglob("resume.pt"))
    assert qbins.resume(kept.parent, steps=400).summary["total_steps"] == 400


def test_a_study_deletes_the_resume_point_a_kill_left_beside_a_finished_run(tmp_path):
    """Killed after a run's summary.json but before the study deleted its resume.pt: the rerun,
    which skips the finished run, deletes it (and keeps it with keep_resume)."""
    import shutil

    from qbins.study import expand, run_study

    specs = expand(envs=["Pendulum-v1"], agents=["ce"], seeds=(1,), sets={**BASE, "steps": 300})
    run_study(specs, tmp_path / "kept", workers=1, progress=False, keep_resume=True)
    [left] = list((tmp_path / "kept").rglob("resume.pt"))
    shutil.copytree(tmp_path / "kept", tmp_path / "study")
    run_study(specs, tmp_path / "kept", workers=1, progress=False, keep_resume=True)
    assert left.is_file()
    run_study(specs, tmp_path / "study", workers=1, progress=False)
    assert not list((tmp_path / "study").rglob("resume.pt"))


def _filled(capacity: int, n: int) -> ReplayBuffer:
    buf = ReplayBuffer(capacity, 2, 1, 0.99)
    for i in range(n):
        buf.add([i, i], [0.0], float(i), [i + 1, i + 1], False)
    return buf


@pytest.mark.parametrize("n", [3, 5])  # part-filled, and filled exactly (its pointer back at 0)
def test_a_buffer_that_never_wrapped_loads_into_a_larger_one_as_if_it_had_been_larger(n):
    big = ReplayBuffer(8, 2, 1, 0.99)
    big.load_state_dict(_filled(5, n).state_dict())
    ref = _filled(8, n)
    assert (big.ptr, big.size) == (ref.ptr, ref.size) == (n, n)
    for k in ("obs", "act", "reward", "next_obs", "terminated"):
        assert torch.equal(getattr(big, k), getattr(ref, k)), k
    big.add([9, 9], [0.0], 9.0, [9, 9], False)
    assert big.reward[n] == 9.0


def test_a_wrapped_buffer_does_not_load_into_another_capacity():
    with pytest.raises(ValueError, match="wrapped .*capacity 5.* capacity 8"):
        ReplayBuffer(8, 2, 1, 0.99).load_state_dict(_filled(5, 7).state_dict())


@pytest.mark.parametrize("kill", [False, True])
def test_a_run_whose_learning_rate_decays_over_its_budget_is_not_extended(tmp_path, kill):
    """lr_end_scale lays its decay over the budget known at the start: extending 300 -> 500 steps would
    jump the factor back up at step 301, unlike the straight 500-step run; refused, files untouched."""
    sets = {**BASE, "lr_end_scale": 0.5, "keep_resume": True, "eval_every": 0}
    qbins.train("sac", "Pendulum-v1", steps=300, out=tmp_path / "r", progress=False, **sets)
    if kill:  # as if killed before the end: the same refusal for a new budget
        (tmp_path / "r" / "summary.json").unlink()
    before = {p.name: p.read_bytes() for p in (tmp_path / "r").iterdir() if p.is_file()}
    with pytest.raises(QbinsError, match=r"lr_end_scale=0.5\) decays over its 300-step budget"):
        qbins.resume(tmp_path / "r", steps=500, progress=False)
    assert {p.name: p.read_bytes() for p in (tmp_path / "r").iterdir() if p.is_file()} == before


def test_an_extension_killed_before_its_first_checkpoint_reports_the_budget_asked_for(tmp_path):
    from qbins.training.rundir import reopen_finished_run

    qbins.train("sac", "Pendulum-v1", steps=300, out=tmp_path / "r", progress=False, keep_resume=True, **BASE)
    # what resume(steps=500) does before its first step, then killed: resume.pt still holds 300
    reopen_finished_run(tmp_path / "r")
    cfg = io.read_json(tmp_path / "r" / "config.json")
    io.write_json(tmp_path / "r" / "config.json", {**cfg, "steps": 500})
    run = qbins.load(tmp_path / "r")
    assert not run.finished and "unfinished at step 300 of 500" in repr(run)
