"""The one training loop shared by every agent: collect, update, evaluate, record, summarise.

``train(config, out)`` is what ``qbins train`` runs; a single run is a population of one
(``train_population``). Timings in the summary exclude evaluation and compilation. Every
``checkpoint_every`` steps, at the next episode end, and on SIGINT or SIGTERM at the step it is at,
the whole state of the run (networks, optimizers, replay buffer, every RNG, counters, metrics so
far) is written atomically to ``out/resume.pt``; ``train(config, out, resume=True)`` continues from
it and ends bit-identical to the uninterrupted run (timings aside).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from qbins import compile_costs
from qbins.config import Config, check_device_available
from qbins.errors import QbinsError
from qbins.fastpath import ThreadShare, decide_compile
from qbins.training.callbacks import CallbackInfo, check_callbacks, run_callbacks
from qbins.training.episodes import (
    Episode,
    check_finite_episode,
    check_finite_step,
    collect,
    evaluate,
    schedule,
    set_auto_support,
    updates,
)
from qbins.training.members import Member, episode_state, make_member, own_rng
from qbins.training.recording import Progress, compile_time, import_wandb, sample_load, summarise
from qbins.training.rundir import checkpoint, load_into, write_run, write_snapshot
from qbins.training.signals import Interrupted, Signals
from qbins.training.state import Clock, generator_state, load_resume, save_resume


def train(
    cfg: Config,
    out: str | Path | None = None,
    *,
    progress: bool | None = None,
    overwrite: bool = False,
    resume: bool = False,
    callbacks=(),
    wandb_group: str | None = None,
    on_start: Callable[[], None] | None = None,
) -> tuple[dict[str, Any], Any]:
    """Train ``cfg.agent`` on ``cfg.env`` for ``cfg.steps`` steps (or ``cfg.episodes`` episodes);
    write the run to ``out``. It is ``train_population([cfg], [out])``: a population of one.

    ``out`` must not already hold a run unless ``overwrite`` (start again) or ``resume``
    (continue from ``out/resume.pt``). Returns ``(summary, agent)``; the summary is also
    written to ``out/summary.json``, last and atomically. A run that fails raises. ``on_start``:
    called once everything is built and loaded, before the first step (an extension reopens
    the finished run there, so that a run that cannot start changes no file).
    """
    [(result, agent)] = train_population(
        [cfg],
        [out],
        progress=progress,
        overwrite=overwrite,
        resume=resume,
        callbacks=callbacks,
        wandb_group=wandb_group,
        on_start=on_start,
    )
    if isinstance(result, BaseException):
        raise result
    return result, agent


def train_population(
    cfgs: Sequence[Config],
    outs: Sequence[str | Path | None] | None = None,
    *,
    progress: bool | None = None,
    overwrite: bool = False,
    resume: bool = False,
    callbacks=(),
    wandb_group: str | None = None,
    on_start: Callable[[], None] | None = None,
) -> list[tuple[dict[str, Any] | BaseException, Any]]:
    """Train S seeds of one (task, agent) config in one process: a population.

    ``cfgs`` must differ only in ``seed``. Each seed has its own env, replay buffer, RNG streams
    (its torch stream is swapped in whenever it draws), episode bookkeeping, evaluation and run
    directory ``outs[k]``, written exactly as ``train`` writes a single run. For S >= 2 the
    updates of all seeds are one ``torch.func.vmap``-ed function over stacked networks
    (``qbins.agents.compiled.PopulationUpdate``): seed k's results do not depend on which seeds
    share its population (bit for bit among populations of one size; across sizes, up to the
    rounding of differently shaped matmul kernels). A seed that fails (e.g. diverges) stops
    alone. ``callbacks``: called at every seed's episode ends and evaluations
    (``qbins.training.callbacks``). ``wandb_group``: the W&B group of the seeds' runs (``wandb``
    names the project; a study passes its own name). Returns ``(summary or the exception, agent)`` per seed, in order.
    """
    cfgs = list(cfgs)
    outs = [None] * len(cfgs) if outs is None else [Path(o) if o is not None else None for o in outs]
    if not cfgs or len(outs) != len(cfgs):
        raise QbinsError(f"a population needs one out per config: got {len(cfgs)} configs, {len(outs)} outs")
    base = cfgs[0]
    for c in cfgs[1:]:
        if c.replace(seed=base.seed) != base:
            diff = next(k for k, v in c.to_dict().items() if k != "seed" and v != base.to_dict()[k])
            raise QbinsError(f"a population's configs may differ only in seed: {diff} differs")
    seeds = [c.seed for c in cfgs]
    if len(set(seeds)) != len(seeds):
        raise QbinsError(f"a population's seeds must differ: got {seeds}")
    check_device_available(base.device)
    if base.wandb:
        import_wandb()  # missing: one line before anything is written
    callbacks = check_callbacks(callbacks)
    saved = [load_resume(c, o) if resume else None for c, o in zip(cfgs, outs)]
    if resume and len({s["loop"]["step"] for s in saved}) > 1:
        steps = ", ".join(f"seed {c.seed}: {s['loop']['step']}" for c, s in zip(cfgs, saved))
        raise QbinsError(f"cannot resume the population: its checkpoints are at different steps ({steps})")
    if resume and progress is not False:
        at = ", ".join(f"{str(o)!r} from step {s['loop']['step']:,}" for o, s in zip(outs, saved))
        print(f"qbins: resuming {at}", file=sys.stderr, flush=True)
    torch.set_flush_denormal(True)  # Adam moments of dead ReLUs decay into slow subnormal floats
    pinned = saved[0]["loop"].get("threads") if resume and base.threads == 0 else None
    threads = ThreadShare(pinned or base.threads)  # resumed with threads=0: the count it had when it saved
    try:
        return _train(cfgs, outs, saved, threads, progress, overwrite, resume, callbacks, wandb_group, on_start)
    finally:
        threads.close()


def _train(
    cfgs, outs, saved, threads: ThreadShare, progress, overwrite: bool, resume: bool, callbacks=(), group=None,
    on_start=None,
):  # fmt: skip
    members = [make_member(c, o, s, overwrite, resume, group) for c, o, s in zip(cfgs, outs, saved)]
    for m in members:
        m.callbacks = callbacks
    first, cfg = members[0], cfgs[0]
    cost_key, compiled, compile_reason = _choose_compile(members, cfg)
    population = _set_up_update(members, compiled)
    _say_compile(cfg, first, compiled, compile_reason, progress)
    seeds = ",".join(str(c.seed) for c in cfgs)
    label = f"{cfg.agent}/{cfg.env}/seed{seeds}" if len(cfgs) == 1 else f"{cfg.agent}/{cfg.env}/seeds {seeds}"
    compile_s = (lambda: population.compile_time_s) if population is not None else (lambda: compile_time(first.agent))
    bound = max(m.bound for m in members)
    bar = Progress(
        bound, label, progress, initial=first.state.step, warmup=cfg.warmup_steps, compile_s=compile_s,
        eval_every=cfg.eval_every,
    )  # fmt: skip
    clock = Clock(first.state, compile_s)
    for m in members:
        _start_episode(m, clock)
    extra = dict(compiled=compiled, compile_reason=compile_reason, population_size=len(members))
    if on_start is not None:
        on_start()
    with Signals() as signals:
        _loop(members, population, clock, extra, threads, bar, signals)
    bar.close()
    if isinstance(first.result, dict):  # what this setup's steps cost, for later runs' compile=auto
        learn_steps = first.state.step - min(cfg.warmup_steps, first.state.step)
        compile_costs.record(cost_key, first.result, learn_steps)
    return [_hand_back(m, population) for m in members]


def _choose_compile(members: list[Member], cfg: Config) -> tuple[tuple, bool, str]:
    """Whether the update is compiled, and why: a resumed run keeps what it decided when it started;
    a new one decides from ``cfg.compile`` and, for ``auto``, the known costs of this setup (under
    the returned cost key). Every member gets the decision and its saved precision."""
    first = members[0]
    cost_key = compile_costs.cost_key(
        cfg, first.agent.obs_dim, first.agent.act_dim, torch.get_num_threads(), len(members)
    )
    if first.state.compiled is not None:  # resumed: as the run decided when it started
        compiled, compile_reason = first.state.compiled, first.state.compile_reason
    else:
        costs = compile_costs.known_costs(cost_key) if cfg.compile == "auto" else {}
        learn_steps = first.bound - min(cfg.warmup_steps, first.bound)
        compiled, compile_reason = decide_compile(cfg.compile, cfg.device, learn_steps, costs, cfg.updates_per_step)
    for m in members:
        m.state.compiled, m.state.compile_reason = compiled, compile_reason
        if m.state.precision is not None:
            m.agent.precision = m.state.precision
    return cost_key, compiled, compile_reason


def _set_up_update(members: list[Member], compiled: bool):
    """One seed: its agent's own (compiled or eager) update on the global RNG stream, and None.
    Several: a ``PopulationUpdate`` over their stacked networks, which it returns."""
    if len(members) == 1:
        first = members[0]
        first.rng = None  # the global stream is its own
        if compiled and getattr(first.agent, "compiled", None) is None:
            first.agent.enable_compile()
        return None
    from qbins.agents.compiled import PopulationUpdate

    for m in members:
        m.agent.compiled = None
    return PopulationUpdate([m.agent for m in members], compile=compiled)


def _say_compile(cfg: Config, first: Member, compiled: bool, compile_reason: str, progress) -> None:
    """Under ``compile=auto``, one line on stderr where the update runs eager, and one where an
    extended run keeps the decision made for its earlier budget."""
    if progress is not False and cfg.compile == "auto" and not compiled:
        print(f"qbins: eager update: {compile_reason}", file=sys.stderr, flush=True)
    if first.state.extended_from and cfg.compile == "auto" and progress is not False:
        how = "compiled" if compiled else "eager"
        print(
            f"qbins: the {how} update was chosen by compile=auto for the earlier budget of "
            f"{first.state.extended_from[0]:,} steps and is kept (the extended run continues as one run; "
            "compile=true or false in a new run decides it for the whole budget)",
            file=sys.stderr,
            flush=True,
        )


def _start_episode(m: Member, clock: Clock) -> None:
    """The member's episode bookkeeping from now, or from the mid-episode state it was saved in."""
    m.ep = Episode(clock.now())
    if m.saved_episode is not None:
        e = m.saved_episode
        m.ep.start_s, m.ep.ret, m.ep.length, m.ep.sums = e["start_s"], e["ret"], e["length"], dict(e["sums"])
        m.ep.counts.update(e["counts"])
    _guard(m, lambda: check_finite_step(m.state.step, m.state.episode + 1, m.obs, 0.0))


def _hand_back(m: Member, population) -> tuple[Any, Any]:
    """(result, agent) of a finished member; out of a population, the agent gets its own tensors
    again, as they were when it finished."""
    if population is not None:
        for t in [*m.agent.parameters(), *m.agent.buffers()]:
            t.data = t.data.clone()
        if m.final is not None:
            load_into(m.agent, m.final)
    return m.result, m.agent


def _loop(members: list[Member], population, clock: Clock, extra, threads: ThreadShare, bar, signals) -> None:
    """Step every unfinished seed in lockstep until all are done (or a signal stops them)."""
    # ``threads`` was decided when the run started and is kept for its life (and its resume): a count
    # that followed the other trainers would change the matmuls' rounding, and so the run's numbers.
    first = members[0]
    while True:
        if signals.signum is not None:
            bar.close()
            raise _interrupt(members, clock, signals.signum)
        for m in members:
            if m.result is None and not m.wants_more():
                _finish(m, clock, extra)
        active = [m for m in members if m.result is None]
        if not active:
            break
        for m in active:
            _guard(m, lambda m=m: _collect_step(m, clock))
        _update_step([m for m in active if m.result is None], members, population)
        running = [m for m in active if m.result is None]
        due = bool(running) and all(_checkpoint_due(m) for m in running)
        save = due and all(m.ended for m in running)
        for m in running:
            _guard(m, lambda m=m, save=save: _after_step(m, clock, save))
        if due and not save and len(members) > 1:  # a population's episodes seldom end together: save mid-episode
            _save_mid_episode([m for m in running if m.result is None], clock)
        bar.update(max(m.state.step for m in active), first.state.last_return, first.last_eval)


def _save_mid_episode(members: list[Member], clock: Clock) -> None:
    """Each seed's resume.pt at this step, its episode unfinished (the resumed run replays it).

    A single run checkpoints at an episode end; a population's seeds end their episodes on different
    steps (varying lengths), so waiting for a step where all of them do would lose far more work
    than their single runs lose, and the seeds of a population must resume at one step."""
    for m in members:
        if m.out is not None:
            m.state.last_checkpoint, m.last_save_s = m.state.step, time.monotonic()
            _guard(
                m,
                lambda m=m: save_resume(
                    m.out, m.cfg, m.state, clock, m.agent, m.buffer, m.env, m.sampler, episode_state(m)
                ),
            )


def _interrupt(members: list[Member], clock: Clock, signum: int) -> Interrupted:
    """Write every unfinished seed's resume.pt at the step it is at (mid-episode); the error to raise."""
    saved = []
    running = [m for m in members if m.result is None and m.out is not None]
    _save_mid_episode(running, clock)
    for m in running:
        if m.result is None:
            if m.tb is not None:
                m.tb.flush()
            if m.wb is not None:  # the resumed run continues this W&B run (its id is in resume.pt)
                m.wb.finish(exit_code=128 + signum)
            saved.append(m.out)
    return Interrupted(signum, max(m.state.step for m in members), saved)


def _guard(m: Member, fn) -> None:
    """Run one of a seed's steps; an exception stops that seed alone (its result is the exception)."""
    try:
        with own_rng(m):
            fn()
    except Exception as e:  # a diverged or failing seed must not stop the others
        m.result = e
        for env in (m.env, m.eval_env):
            env.close()
        if m.tb is not None:
            m.tb.close()
        if m.wb is not None:
            m.wb.finish(exit_code=1)


def _checkpoint_due(m: Member) -> bool:
    """Every ``checkpoint_every`` steps, or once ``checkpoint_minutes`` of wall time have passed since
    this process last saved (so a short run killed early loses minutes, not everything)."""
    every = m.cfg.checkpoint_every
    if m.out is None or not every:
        return False
    by_time = m.cfg.checkpoint_minutes > 0 and time.monotonic() - m.last_save_s >= 60.0 * m.cfg.checkpoint_minutes
    return by_time or m.state.step - m.state.last_checkpoint >= every


def _collect_step(m: Member, clock: Clock) -> None:
    cfg, state = m.cfg, m.state
    state.step += 1
    step = state.step
    m.obs, reward, terminated, truncated = collect(cfg, m.env, m.agent, m.buffer, m.obs, step, state.episode + 1)
    m.ended, m.terminated = bool(terminated or truncated), bool(terminated)
    m.ep.add_step(reward)
    if cfg.support == "auto" and step <= cfg.warmup_steps:
        set_auto_support(state, m.agent, cfg, step, float(reward), m.ended)
    if step == cfg.warmup_steps:
        state.learn_start_s = clock.now()


def _update_step(active: list[Member], members: list[Member], population) -> None:
    """``updates_per_step`` gradient updates for every seed past its warm-up: its own agent's in a
    population of one, one vmapped update of all seeds otherwise (finished seeds' slices run on,
    discarded)."""
    ready = [m for m in active if m.state.step > m.cfg.warmup_steps and len(m.buffer) >= m.cfg.batch_size]
    if population is None:
        for m in ready:
            updates(m.cfg, m.agent, m.buffer, m.sampler, m.state.step, m.ep)
        return
    for m in ready:
        schedule(m.cfg, m.agent, m.state.step)  # each agent's lr_scale is a view of its slice of the stack
    for _ in range(members[0].cfg.updates_per_step if ready else 0):
        _population_update(ready, members, population)


def _population_update(ready: list[Member], members: list[Member], population) -> None:
    """One vmapped update of the seeds in ``ready``."""
    for m in ready:
        with own_rng(m):
            m.inputs = m.agent.update_inputs(m.buffer.sample(m.cfg.batch_size, m.sampler))
    flags = {m.inputs[1] for m in ready}
    if len(flags) > 1:
        raise QbinsError("the population's seeds are out of step (their policy-delay phases differ)")
    # The running seeds decide the actor flag; a stopped or finished seed's slice runs on a running
    # seed's inputs (its results are discarded), never on its own stale ones.
    filler = ready[0].inputs
    metrics = population([m.inputs if m in ready else filler for m in members], flag=flags.pop())
    for i, m in enumerate(members):
        if m in ready:
            m.ep.add_update(m.agent.task_units({k: v[i] for k, v in metrics.items()}))


def _after_step(m: Member, clock: Clock, save: bool) -> None:
    """Episode end (record, checkpoint, reset) and periodic evaluation of one seed."""
    cfg, state, step = m.cfg, m.state, m.state.step
    if m.ended:  # record the episode
        ep_time = clock.now() - m.ep.start_s
        state.train_time_s += ep_time
        state.episode += 1
        metrics = m.ep.metrics(ep_time, state.train_time_s)
        check_finite_episode(step, state.episode, metrics, m.agent)
        m.record("train", step, state.episode, state.train_time_s, metrics)
        m.buffer.end_episode(m.terminated)
        state.last_return = m.ep.ret
        if step > cfg.warmup_steps:
            sample_load(state)
        _call_back(m, "episode", metrics)
    if cfg.eval_every and step % cfg.eval_every == 0:
        t0 = time.perf_counter()
        metrics = evaluate(cfg, m.agent, m.eval_env, step)
        if cfg.keep_snapshots and m.out is not None:  # the policy evaluated here (its time counts as evaluation)
            write_snapshot(m.out, m.agent, cfg, step)
        clock.eval_s += time.perf_counter() - t0
        m.record("eval", step, state.episode, state.train_time_s, metrics)
        m.last_eval = float(metrics["return_mean"])
        _call_back(m, "eval", metrics)
    if m.ended:  # checkpoint before the reset (the env's RNG is then all its state)
        if save:
            state.last_checkpoint, m.last_save_s = step, time.monotonic()
            save_resume(m.out, cfg, state, clock, m.agent, m.buffer, m.env, m.sampler)
        m.reset_seed, m.reset_env_rng = None, generator_state(m.env.unwrapped.np_random)
        m.obs, _ = m.env.reset()
        check_finite_step(step, state.episode + 1, m.obs, 0.0)
        m.agent.reset_noise()
        m.ep = Episode(clock.now())


def _call_back(m: Member, event: str, metrics: dict[str, float]) -> None:
    """The callbacks of one event of one seed; one that returns False stops the seed (normally)."""
    if not m.callbacks:
        return
    info = CallbackInfo(event, m.state.step, m.state.episode, dict(metrics), m.agent, m.cfg, m.out)
    m.stopped_by = m.stopped_by or run_callbacks(m.callbacks, info)


def _finish(m: Member, clock: Clock, extra: dict[str, Any]) -> None:
    """Final test, summary and run files of one seed (its test episodes count as evaluation time)."""
    t0 = time.perf_counter()

    def finish() -> None:
        cfg, agent = m.cfg, m.agent
        if m.out is not None and cfg.keep_resume:  # before the final test: an extension continues from here
            save_resume(m.out, cfg, m.state, clock, agent, m.buffer, m.env, m.sampler, episode_state(m))
        if m.ep.length:
            m.state.train_time_s += clock.now() - m.ep.start_s
        summary = summarise(cfg, m.state, clock, agent, m.eval_env)
        summary.update(**extra, precision_used=agent.precision)
        if m.stopped_by is not None:
            summary["stopped_by_callback"] = m.stopped_by
        if m.state.extended_from:
            summary["extended_from_steps"] = list(m.state.extended_from)
        if agent.precision != cfg.precision:
            summary["warnings"] = [*summary.get("warnings", []), agent.precision_reason]
        m.env.close()
        m.eval_env.close()
        m.final = checkpoint(agent, cfg)
        if m.out is not None:
            write_run(m.out, m.state.rows, summary, m.final, keep_resume=cfg.keep_resume)
        if m.tb is not None:
            m.tb.close()
        if m.wb is not None:
            m.wb.summary.update(summary)
            m.wb.finish()
        m.result = summary

    _guard(m, finish)
    clock.eval_s += time.perf_counter() - t0
