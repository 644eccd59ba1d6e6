"""The Python API: everything the CLI does is one call here.

import qbins
run = qbins.train("ce", "Pendulum-v1", seed=1, steps=20_000, out="runs/ce")
runs = qbins.train_population("ce", "Pendulum-v1", seeds=range(1, 9), out="runs/ce8")  # runs/ce8/seed_<n>
run = qbins.load("runs/ce")
action = run.predict(obs)            # in the env's own action bounds
returns = run.evaluate(episodes=100)  # deterministic test episodes
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from qbins import io
from qbins.agents import Agent, build_agent
from qbins.config import Config, load_config, resolve, whole_number
from qbins.envs import announce_import, make_env
from qbins.errors import QbinsError, QbinsWarning
from qbins.evaluation import evaluate_agent
from qbins.training import RESUME_FILE, TEST_SEED_OFFSET, load_into, load_torch
from qbins.training import train as _train
from qbins.training import train_population as _train_population
from qbins.training.rundir import reopen_finished_run, snapshot_path, snapshot_steps


@dataclass
class Run:
    """A trained agent with its config, summary and (if saved) run directory."""

    config: Config
    agent: Agent
    summary: dict[str, Any]
    path: Path | None = None
    env: str | None = None  # the env id to act and evaluate on, when not the config's (``load(..., env=)``)

    def _env_id(self, env: EnvLike | None = None) -> str:
        """The id to make the task from: ``env`` if given, else the Run's, else the config's; a
        factory or instance id of another process is refused with how to pass the env."""
        if env is not None:
            return env_id(env)
        chosen = self.env or self.config.env
        if chosen.startswith("qbins-user/") and chosen not in gym.registry:
            where = f"run {str(self.path)!r}" if self.path is not None else "this run"
            raise QbinsError(
                f"{where} was trained on an env factory or instance ({chosen!r} exists only in the process that "
                "trained it): pass the env, e.g. qbins.load(run_dir, env=MyEnv), run.evaluate(env=...) or "
                "qbins evaluate RUN_DIR --env ID"
            )
        return chosen

    @property
    def finished(self) -> bool:
        """False for a run loaded while unfinished (interrupted or killed): its policy is the one of its
        last resume point (``summary["total_steps"]`` of ``config.steps``)."""
        return not self.summary.get("unfinished", False)

    def __repr__(self) -> str:
        s = self.summary
        ret = s.get("eval_return_mean")
        test = f", test return {ret:.1f} over {s.get('eval_episodes')} episodes" if isinstance(ret, float) else ""
        where = f", path={str(self.path)!r}" if self.path is not None else ""
        steps = s.get("total_steps", self.config.steps)
        target = s.get("target_steps", self.config.steps)
        done = f"{steps:,} steps" if self.finished else f"unfinished at step {steps:,} of {target:,}"
        if "snapshot_step" in s:
            done = f"snapshot at step {steps:,} of {self.config.steps:,}"
        return f"Run({self.config.agent} on {self.config.env}, seed {self.config.seed}, {done}{test}{where})"

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Action for ``obs`` in the env's action bounds (like SB3's ``predict``, without state)."""
        low, high = self.action_bounds
        a = self.agent.act(obs, deterministic=deterministic)
        return low + (a + 1.0) * 0.5 * (high - low)

    @cached_property
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) of the env's own action space."""
        env = make_env(self._env_id())
        space = env.unwrapped.action_space
        env.close()
        return space.low, space.high

    def export(self, out: str | Path) -> Path:
        """Write the deterministic policy as a standalone torch.export program (``.pt2``:
        ``torch.export.load`` runs it without qbins or gymnasium; ONNX where ``out`` ends in ``.onnx``),
        the observation normaliser and the action bounds inside: float32 observations (B, obs_dim) ->
        actions (B, act_dim) in the env's bounds, as ``predict`` gives them."""
        from qbins.export import export_policy

        return export_policy(self, out)

    def evaluate(self, episodes: int = 100, seed: int | None = None, env: EnvLike | None = None) -> np.ndarray:
        """Returns of ``episodes`` deterministic test episodes (on ``env`` if given: an id, an instance
        or a factory, e.g. for a run trained on a factory, loaded in another process)."""
        n = whole_number(episodes)
        if n is None or n <= 0:
            raise QbinsError(f"episodes={episodes!r} is invalid: must be a positive whole number (e.g. 100 or 1e2)")
        episodes = n
        seed = self.config.seed + TEST_SEED_OFFSET if seed is None else seed
        return evaluate_agent(self.agent, self._env_id(env), episodes, seed)


EnvLike = str | gym.Env | Callable[[], gym.Env]


def env_id(env: EnvLike) -> str:
    """The Gymnasium id qbins makes its envs from (training, evaluation, tests all need fresh ones).

    - a string: a registered id or ``module:EnvId`` (as ``gym.make`` takes it);
    - a zero-argument factory (``lambda: MyEnv()``): registered under ``qbins-user/<Name>-v0``;
    - a ``gymnasium.Env`` instance: made again from its spec (``gym.make(env.spec)``, wrappers
      recorded in the spec included) when it has one, else a deep copy of it per env; an instance
      that can do neither is refused (pass a factory).

    An id registered here exists only in this process: to load the run elsewhere, register it there."""
    if isinstance(env, str):
        return env
    if isinstance(env, gym.Env):
        instance = env
        spec = instance.spec
        registered = gym.registry.get(spec.id) if spec is not None else None
        if registered is not None and _same_training_env(spec, registered):
            return spec.id  # gym.make(id) as it came: its task preset applies
        name = type(instance.unwrapped).__name__
        remade = _register_spec(spec, name) if spec is not None else None
        if remade is not None:
            return remade
        try:
            copy.deepcopy(instance)
        except Exception as e:
            raise QbinsError(
                f"env {type(instance).__name__} cannot be made again (no spec it can be made from, and a deep copy "
                f"fails: {type(e).__name__}): qbins needs fresh envs for evaluation; pass a zero-argument factory "
                f"such as lambda: {type(instance).__name__}(...)"
            ) from None

        def factory(**kwargs):
            return copy.deepcopy(instance)

    elif callable(env):
        factory, name = (lambda **kwargs: env()), getattr(env, "__name__", "Env").strip("<>") or "Env"
    else:
        raise QbinsError(f"env {env!r} is invalid: expected a Gymnasium id, module:EnvId, a gymnasium.Env or a factory")
    new_id = _user_id(name)
    gym.register(id=new_id, entry_point=factory)
    return new_id


def _same_training_env(spec, registered) -> bool:
    """Whether an instance's spec makes the env its registered id makes, in everything that changes
    training: the entry point, the time limit, the kwargs and the wrappers."""
    keys = ("entry_point", "max_episode_steps", "kwargs")
    return all(getattr(spec, k) == getattr(registered, k) for k in keys) and not spec.additional_wrappers


def _user_id(name: str) -> str:
    """A new id ``qbins-user/<Name><n>-v0`` for an env qbins registers (``name`` made id-safe)."""
    name = "".join(c if c.isalnum() else "_" for c in name)
    return f"qbins-user/{name}{sum(1 for k in gym.registry if k.startswith(f'qbins-user/{name}'))}-v0"


REMAKE_FAILURES = (gym.error.Error, TypeError, ValueError, ImportError, AttributeError, KeyError)
_WARNED: set[str] = set()


def _register_spec(spec, name: str) -> str | None:
    """Register an instance's spec under a new id (its time limit, kwargs and wrappers, so that
    ``gym.make`` remakes it and ``gamma=auto`` reads its own time limit); None where it cannot be
    made from its spec (e.g. a wrapper whose arguments the spec does not record)."""
    new_id = _user_id(name)
    keep = ("entry_point", "max_episode_steps", "kwargs", "additional_wrappers", "order_enforce", "disable_env_checker")
    gym.register(id=new_id, **{k: getattr(spec, k) for k in keep})
    try:
        gym.make(new_id).close()
    except REMAKE_FAILURES:  # a spec that does not record how to make its env (e.g. a wrapper's arguments)
        del gym.registry[new_id]
        return None
    except Exception as e:  # the env's own code failed: say so once, then fall back to a deep copy
        del gym.registry[new_id]
        msg = f"env {name} could not be made again from its spec ({type(e).__name__}: {e}); qbins deep-copies it"
        if msg not in _WARNED:
            _WARNED.add(msg)
            warnings.warn(msg, QbinsWarning, stacklevel=4)
        return None
    return new_id


def make_config(agent: str = "ce", env: EnvLike = "Pendulum-v1", /, **overrides: Any) -> Config:
    """Resolved config: field defaults < task preset (Table 2) < agent defaults < ``overrides``.
    ``env``: an id, ``module:EnvId``, a ``gymnasium.Env`` or a zero-argument factory (see ``env_id``)."""
    return resolve(agent, env_id(env), overrides)


def train(
    agent: str | Config = "ce",
    env: EnvLike = "Pendulum-v1",
    out: str | Path | None = None,
    progress: bool | None = True,
    overwrite: bool = False,
    callbacks: Sequence[Callable] = (),
    **overrides: Any,
) -> Run:
    """Train an agent (name or full Config) and return the Run; writes ``out`` if given.

    ``callbacks``: functions of a ``qbins.CallbackInfo`` called at every episode end and evaluation;
    one that returns ``False`` stops the run early, which then ends as a normal finished run.

    ``env``: a Gymnasium id, ``module:EnvId``, a ``gymnasium.Env`` or a zero-argument factory
    (``env_id`` says how each is made again for evaluation). Shows the CLI's progress line
    unless ``progress=False``. ``out`` must not hold a run already unless ``overwrite=True``;
    ``resume`` continues one."""
    cfg = agent if isinstance(agent, Config) else make_config(agent, env, **overrides)
    summary, trained = _train(cfg, out, progress=progress, overwrite=overwrite, callbacks=callbacks)
    return Run(cfg, trained, summary, Path(out) if out is not None else None)


def train_population(
    agent: str | Config = "ce",
    env: EnvLike = "Pendulum-v1",
    seeds=(1, 2, 3, 4),
    out: str | Path | None = None,
    progress: bool | None = True,
    overwrite: bool = False,
    callbacks: Sequence[Callable] = (),
    **overrides: Any,
) -> list[Run]:
    """Train several seeds of one config in one process (their updates batched, one matmul per
    layer for all seeds); seed ``n`` is written to ``out/seed_<n>`` exactly as ``train`` writes a
    run. Returns one Run per seed; raises the first seed's error if any seed failed (the others'
    run directories are complete)."""
    base = agent if isinstance(agent, Config) else make_config(agent, env, **overrides)
    seeds = [int(s) for s in seeds]
    cfgs = [base.replace(seed=s) for s in seeds]
    outs = [Path(out) / f"seed_{s}" for s in seeds] if out is not None else None
    results = _train_population(cfgs, outs, progress=progress, overwrite=overwrite, callbacks=callbacks)
    for result, _ in results:
        if isinstance(result, BaseException):
            raise result
    return [
        Run(c, a, r, Path(o) if o is not None else None)
        for c, (r, a), o in zip(cfgs, results, outs or [None] * len(cfgs))
    ]


def _check_extension(path: Path, cfg: Config, steps: int | None) -> None:
    """Why the finished run in ``path`` (its ``cfg``) cannot be extended to ``steps``, as a
    QbinsError; nothing when it can."""
    done = int(io.read_json(path / "summary.json").get("total_steps", cfg.steps))
    if steps is None:
        raise QbinsError(
            f"run directory {str(path)!r} holds a finished run of {done:,} steps: nothing to resume; "
            f"to train it on, give a larger budget (qbins train --resume {str(path)!r} --steps N, or "
            "qbins.resume(run_dir, steps=N))"
        )
    if steps <= done:
        raise QbinsError(f"steps={steps:,} does not extend {str(path)!r}: it has trained {done:,} steps already")
    if not (path / RESUME_FILE).is_file():
        raise QbinsError(
            f"cannot extend {str(path)!r}: its {RESUME_FILE} was not kept when it finished (keep_resume=false, "
            f"or a run from before qbins kept it): train a new run with steps={steps:,}"
        )
    if cfg.episodes and done < cfg.steps:
        raise QbinsError(
            f"cannot extend {str(path)!r} with more steps: it ended on its episode budget (episodes={cfg.episodes})"
        )


def resume(
    run_dir: str | Path,
    progress: bool | None = True,
    *,
    steps: int | None = None,
    callbacks: Sequence[Callable] = (),
) -> Run:
    """Continue a killed run from its last checkpoint (``run_dir/resume.pt``); the finished run is
    bit-identical to one that was never interrupted (timings aside). Shows the progress line as
    ``train`` does unless ``progress=False``.

    ``steps``: a new step budget. A finished run (one that kept its ``resume.pt``, ``keep_resume``)
    is extended to ``steps`` in all with its replay buffer, optimisers, RNG streams and schedules,
    like SB3's ``learn(..., reset_num_timesteps=False)``: extending a 2,000-step run to 4,000 gives
    the 4,000-step run bit for bit, unless something in its config was decided for the earlier
    budget (``compile="auto"``, which is then kept and said); a run whose learning rate decays over its
    budget (``lr_end_scale`` != 1) is not extended (QbinsError): its decay would restart.

    Nothing in ``run_dir`` changes until the run has loaded and is about to take its first step: a
    resume.pt that cannot be read or does not fit leaves every file as it was. During an extension
    the finished run's summary is ``previous_summary.json`` and its checkpoint.pt stays, so that an
    interrupted extension can still be loaded and evaluated (from its newer resume.pt)."""
    path = Path(run_dir)
    if not path.is_dir():
        raise QbinsError(f"run directory {str(path)!r} does not exist")
    cfg = load_config(str(path / "config.json"))
    announce_import(cfg.env, str(path / "config.json"))
    if steps is not None:
        n = whole_number(steps)
        if n is None or n < 1:
            raise QbinsError(f"steps={steps!r} is invalid: give a positive integer step budget (e.g. 40000 or 4e4)")
        steps = n
    finished = (path / "summary.json").is_file()
    if finished:
        _check_extension(path, cfg, steps)
    if steps is not None and steps != cfg.steps and cfg.lr_end_scale != 1.0:
        raise QbinsError(
            f"cannot extend {str(path)!r} to {steps:,} steps: its learning-rate schedule (lr_end_scale="
            f"{cfg.lr_end_scale}) decays over its {cfg.steps:,}-step budget, so the extension would not be the "
            f"straight {steps:,}-step run; train a new run with steps={steps:,} (or one with lr_end_scale=1)"
        )
    extended = steps is not None and steps != cfg.steps
    cfg = cfg.replace(steps=steps) if extended else cfg

    def reopen() -> None:  # once the run has loaded: a run that cannot start changes no file
        if finished:
            reopen_finished_run(path)
        if extended:
            io.write_json(path / "config.json", cfg.to_dict())

    summary, trained = _train(cfg, path, progress=progress, resume=True, callbacks=callbacks, on_start=reopen)
    return Run(cfg, trained, summary, path)


def load(run_dir: str | Path, env: EnvLike | None = None, step: int | None = None) -> Run:
    """Load a run directory written by ``train`` (config.json, checkpoint.pt, summary.json).

    ``env``: the task to act and evaluate on (an id, an instance or a factory), needed for a run
    trained on a factory or an env instance, whose id exists only in the process that trained it.
    ``step``: the policy as it was at that periodic evaluation (a run trained with
    ``keep_snapshots=true``). A run that has not finished loads the policy of its ``resume.pt``
    (``Run.finished`` is then False)."""
    path = Path(run_dir)
    if not path.is_dir():
        raise QbinsError(f"run directory {str(path)!r} does not exist")
    for name in ("config.json", "summary.json"):
        _check_json(path / name)
    if step is not None:
        return _load_snapshot(path, step, env)
    finished = (path / "summary.json").is_file()
    ckpt_path = path / ("checkpoint.pt" if finished or not (path / RESUME_FILE).is_file() else RESUME_FILE)
    if not ckpt_path.is_file():
        raise QbinsError(
            f"run directory {str(path)!r} has neither checkpoint.pt nor {RESUME_FILE}: is it a qbins run "
            "(one killed before its first checkpoint has no policy)?"
        )
    ckpt = load_torch(ckpt_path)
    if not finished:  # an interrupted run: the policy at its last resume point
        saved, ckpt = ckpt, ckpt.get("agent")
        if not isinstance(ckpt, dict) or not isinstance(saved.get("loop"), dict):
            raise QbinsError(f"cannot load {str(ckpt_path)!r}: not a valid qbins checkpoint (no agent in it)")
    cfg, agent = _agent_from(ckpt, ckpt_path)
    if finished:
        summary = io.read_json(path / "summary.json")
    else:
        summary = {"unfinished": True, "total_steps": int(saved["loop"]["step"]), "agent": cfg.agent, "env": cfg.env}
        summary["target_steps"] = _target_steps(path, cfg)
    return Run(cfg, agent, summary, path, env_id(env) if env is not None else None)


def _check_json(file: Path) -> None:
    """A run file that is there but cannot be read (e.g. truncated) is a QbinsError naming it."""
    if not file.is_file():
        return
    try:
        io.read_json(file)
    except (OSError, ValueError) as e:
        raise QbinsError(f"{str(file)!r} cannot be read ({type(e).__name__}: {e}): damaged run directory") from None


def _target_steps(path: Path, cfg: Config) -> int:
    """The budget an unfinished run was asked for: its config.json's (an extension writes the new
    budget there before its first checkpoint, so resume.pt may still hold the earlier one)."""
    try:
        return int(io.read_json(path / "config.json")["steps"])
    except (OSError, ValueError, KeyError, TypeError):
        return cfg.steps


def _agent_from(ckpt: dict[str, Any], where: Path) -> tuple[Config, Agent]:
    """The config and the agent a checkpoint holds, on the CPU; one QbinsError for a file that is not one."""
    try:
        cfg = Config.from_dict(ckpt["config"]).replace(device="cpu")
        announce_import(cfg.env, str(where))
        agent = build_agent(cfg, int(ckpt["obs_dim"]), int(ckpt["act_dim"]))
        load_into(agent, ckpt)
    except (KeyError, TypeError, RuntimeError, ValueError) as e:
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise QbinsError(f"cannot load {str(where)!r}: not a valid qbins checkpoint ({reason[:200]})") from None
    return cfg, agent


def _load_snapshot(path: Path, step: Any, env: EnvLike | None) -> Run:
    n = whole_number(step)
    kept = snapshot_steps(path)
    if n is None or n not in kept:
        have = ", ".join(f"{s:,}" for s in kept) if kept else "none (train with keep_snapshots=true to keep them)"
        raise QbinsError(f"run {str(path)!r} has no snapshot at step {step!r}: its snapshots are at {have}")
    where = snapshot_path(path, n)
    cfg, agent = _agent_from(load_torch(where), where)
    summary = {"snapshot_step": n, "total_steps": n, "agent": cfg.agent, "env": cfg.env}
    return Run(cfg, agent, summary, path, env_id(env) if env is not None else None)
