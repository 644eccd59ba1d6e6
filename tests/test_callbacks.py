"""Callbacks in the Python API: called at episode ends and evaluations, able to stop a run early
(which then ends as a normal finished run) and to log elsewhere; a failing one stops the run, named."""

import json

import pytest

import qbins

TINY = dict(warmup_steps=100, batch_size=16, hidden=(16, 16), test_episodes=1, q_episodes=1, threads=1)


def test_callbacks_see_every_episode_and_evaluation_and_can_log_elsewhere(tmp_path):
    seen = []
    run = qbins.train(
        "ce", "Pendulum-v1", out=tmp_path / "r", steps=800, eval_every=400, callbacks=[seen.append], **TINY
    )
    events = [(i.event, i.step) for i in seen]
    assert events == [
        ("episode", 200),
        ("episode", 400),
        ("eval", 400),
        ("episode", 600),
        ("episode", 800),
        ("eval", 800),
    ]
    assert seen[0].metrics["return"] < 0 and "return_mean" in seen[2].metrics and seen[0].out == tmp_path / "r"
    assert seen[-1].agent is run.agent and seen[-1].config.agent == "ce" and seen[-1].episode == 4
    assert "stopped_by_callback" not in run.summary


def test_a_callback_returning_false_stops_the_run_as_a_finished_one(tmp_path):
    def enough(info):
        return not (info.event == "episode" and info.episode >= 2)

    run = qbins.train("sac", "Pendulum-v1", out=tmp_path / "r", steps=2000, eval_every=0, callbacks=[enough], **TINY)
    assert run.summary["total_steps"] == 400 and run.summary["episodes"] == 2
    assert run.summary["stopped_by_callback"].endswith("enough")
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["eval_episodes"] == 1 and (tmp_path / "r" / "checkpoint.pt").is_file()
    assert qbins.load(tmp_path / "r").summary["total_steps"] == 400


def test_a_failing_callback_stops_the_run_naming_it_and_writes_no_summary(tmp_path):
    def broken(info):
        if info.step >= 400:
            raise ValueError("disk full")

    with pytest.raises(qbins.CallbackError, match=r"callback .*broken raised ValueError: disk full \(at step 400"):
        qbins.train("ce", "Pendulum-v1", out=tmp_path / "r", steps=800, eval_every=0, callbacks=[broken], **TINY)
    assert not (tmp_path / "r" / "summary.json").exists()


def test_population_callbacks_are_called_per_seed(tmp_path):
    seeds = []
    qbins.train_population(
        "ce",
        "Pendulum-v1",
        seeds=(1, 2),
        steps=400,
        eval_every=0,
        callbacks=[lambda i: seeds.append(i.config.seed)],
        **TINY,
    )
    assert sorted(seeds) == [1, 1, 2, 2]


def test_a_callback_that_is_not_callable_is_one_line():
    with pytest.raises(qbins.QbinsError, match="callbacks: 3 is not callable"):
        qbins.train("ce", "Pendulum-v1", steps=300, callbacks=[3], **TINY)


def test_the_readme_callback_example_stops_at_its_target():
    logged = []

    class Logger:
        def log(self, row, step):
            logged.append((step, row))

    my_logger = Logger()

    def until_solved(info):  # as README's example, with a target a short run reaches
        if info.event == "eval":
            my_logger.log({"eval/return": info.metrics["return_mean"]}, step=info.step)
            return info.metrics["return_mean"] < -1e9  # False stops the run

    run = qbins.train("sac", "Pendulum-v1", steps=2000, eval_every=400, callbacks=[until_solved], **TINY)
    assert run.summary["total_steps"] == 400 and logged[0][0] == 400 and "eval/return" in logged[0][1]
