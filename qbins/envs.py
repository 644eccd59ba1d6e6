"""Env construction: id aliases, Box-action check, rescaling of actions from [-1, 1], seeding."""

from __future__ import annotations

import difflib
import functools
import importlib
import os
import sys
import warnings

import gymnasium as gym
import numpy as np

from qbins.errors import QbinsError

ALIASES = {"LunarLanderContinuous-v2": "LunarLanderContinuous-v3"}
PAPER_TASKS = ("Pendulum-v1", "MountainCarContinuous-v0", "LunarLanderContinuous-v3", "BipedalWalker-v3")


def canonical_env_id(env_id: str) -> str:
    """Map deprecated ids to their Gymnasium 1.x successor (with a warning)."""
    if env_id in ALIASES:
        new = ALIASES[env_id]
        warnings.warn(f"{env_id} is deprecated in Gymnasium 1.x; using {new}", stacklevel=2)
        return new
    return env_id


DMC_PREFIX = "dm_control/"  # DeepMind Control tasks as shimmy registers them: dm_control/DOMAIN-TASK-v0


def is_dmc(env_id: str) -> bool:
    """Whether ``env_id`` names a DeepMind Control task (the ``[dmc]`` extra: dm_control and shimmy)."""
    return isinstance(env_id, str) and env_id.startswith(DMC_PREFIX)


def _register_dmc(env_id: str) -> None:
    """Import shimmy, which registers every DeepMind Control task; headless (``MUJOCO_GL=disable``
    unless set: qbins never renders); an unknown id is refused naming the nearest ones."""
    os.environ.setdefault("MUJOCO_GL", "disable")
    try:
        import dm_control.mujoco  # noqa: F401 (sets its own MuJoCo warning handler, replaced below)
        import shimmy  # noqa: F401
    except ImportError:
        raise QbinsError(
            f'cannot make env {env_id!r}: DeepMind Control tasks need dm_control and shimmy: pip install -e ".[dmc]"'
        ) from None
    if env_id not in gym.registry:
        known = [k for k in gym.registry if k.startswith(DMC_PREFIX) and "compatibility" not in k]
        near = difflib.get_close_matches(env_id, known, n=3, cutoff=0.5)
        hint = f"did you mean {', '.join(near)}?" if near else f"e.g. {DMC_PREFIX}cheetah-run-v0"
        raise QbinsError(f"unknown DeepMind Control id {env_id!r}: {hint} (ids as shimmy registers them)")


def task_name(env_id: str) -> str:
    """The task an id names, as analyses group runs: "Hopper" for Hopper-v4, "cheetah-run" for
    dm_control/cheetah-run-v0."""
    if is_dmc(env_id):
        return env_id[len(DMC_PREFIX) :].rsplit("-v", 1)[0]
    return env_id.split("-")[0]


class FlattenDictObservation(gym.ObservationWrapper):
    """A Dict observation as one float32 vector: its entries in sorted key order, each flattened in
    C order (DeepMind Control's cheetah: position (8), then velocity (9))."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        spaces = env.observation_space.spaces
        bad = [k for k, v in spaces.items() if not isinstance(v, gym.spaces.Box)]
        if bad:
            raise QbinsError(
                f"env {env.spec.id if env.spec else env!r}: observation entries {bad} are not Box "
                "(qbins flattens Box entries only)"
            )
        self.keys = tuple(sorted(spaces))
        size = sum(int(np.prod(spaces[k].shape)) for k in self.keys)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (size,), np.float32)

    def observation(self, obs):
        return np.concatenate([np.asarray(obs[k], dtype=np.float32).ravel() for k in self.keys])


def check_env_id(env_id: str) -> None:
    """Raise QbinsError unless ``gym.make`` can find ``env_id``: a registered id, or
    ``module:EnvId`` where importing ``module`` registers ``EnvId`` (as ``gym.make`` accepts)."""
    if not isinstance(env_id, str) or not env_id:
        raise QbinsError(f"env id {env_id!r} is invalid: expected a Gymnasium id such as {PAPER_TASKS[0]}")
    if is_dmc(env_id):
        _register_dmc(env_id)
    if env_id in gym.registry:
        return
    module, _, name = env_id.rpartition(":")
    try:
        if module:  # gym.make("module:EnvId") imports module, which registers EnvId
            importlib.import_module(module)
        gym.spec(name)
    except (gym.error.Error, ImportError, ValueError, AssertionError, TypeError) as e:  # TypeError: ".mod:Id"
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise QbinsError(
            f"unknown env id {env_id!r} ({reason}): allowed any Gymnasium id with a Box action space that "
            f"gym.make accepts, e.g. {', '.join(PAPER_TASKS)} or my_module:MyEnv-v0"
        ) from None


def announce_import(env_id: str, source: str) -> None:
    """Say which module a ``module:EnvId`` task named by ``source`` (a run's config.json) will import:
    importing runs that module's code, and the run directory may be someone else's."""
    module = env_id.rpartition(":")[0] if isinstance(env_id, str) else ""
    if module and module not in sys.modules and not module.startswith("gymnasium"):
        print(f"qbins: importing module {module!r} for env {env_id!r} (named by {source})", file=sys.stderr, flush=True)


def is_mujoco(env_id: str) -> bool:
    """Whether ``env_id`` is one of Gymnasium's MuJoCo tasks (they need the ``[mujoco]`` extra)."""
    spec = gym.registry.get(env_id)
    entry = getattr(spec, "entry_point", "") if spec is not None else ""
    return isinstance(entry, str) and entry.startswith("gymnasium.envs.mujoco")


# Gymnasium's HalfCheetah v4/v5 XML still uses this compiler attribute; MuJoCo >= 3.3 warns on every load
_MUJOCO_NOISE = ("compiler attribute 'settotalmass' is deprecated",)


def _mujoco_warning(message: str) -> None:
    if not message.startswith(_MUJOCO_NOISE):
        print(f"WARNING: {message}", file=sys.stderr, flush=True)  # as MuJoCo's own handler prints it


def _quiet_mujoco() -> None:
    """Route MuJoCo's warnings through a handler that drops the deprecation notices of Gymnasium's own
    model files (not the user's to fix) and prints every other warning as MuJoCo would."""
    import mujoco

    if mujoco.get_mju_user_warning() is not _mujoco_warning:
        mujoco.set_mju_user_warning(_mujoco_warning)


def make_env(env_id: str, seed: int | None = None) -> gym.Env:
    """Make ``env_id`` with actions rescaled from [-1, 1] to its bounds; float32 observations."""
    env_id = canonical_env_id(env_id)
    check_env_id(env_id)
    try:
        with warnings.catch_warnings():
            if is_mujoco(env_id) or is_dmc(env_id):
                _quiet_mujoco()
                # the v4 tasks are chosen on purpose (the published curves use them): not worth a warning per env
                warnings.filterwarnings("ignore", r".*The environment \S+-v4 is out of date", DeprecationWarning)
            env = gym.make(env_id)
    except (gym.error.Error, ImportError) as e:  # e.g. missing extra dependency
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        if is_mujoco(env_id) and isinstance(e, gym.error.DependencyNotInstalled | ImportError):
            reason = 'MuJoCo is not installed: pip install -e ".[mujoco]" (or pip install "gymnasium[mujoco]")'
        raise QbinsError(f"cannot make env {env_id!r}: {reason}") from None
    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        env.close()
        raise QbinsError(f"env {env_id!r} has action space {space}: qbins needs a continuous Box action space")
    if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        env.close()
        raise QbinsError(f"env {env_id!r} has an unbounded action space {space}: qbins needs finite bounds")
    if isinstance(env.observation_space, gym.spaces.Dict):
        env = FlattenDictObservation(env)
    # DeepMind Control's actions are float64: bounds of its own dtype (float32 ones make Gymnasium warn of
    # an overflow while casting); every other task keeps the float32 bounds its runs were made with
    ones = np.ones(space.shape, dtype=space.dtype if is_dmc(env_id) else np.float32)
    env = gym.wrappers.RescaleAction(env, -ones, ones)
    if seed is not None:
        env.action_space.seed(seed)
    return env


@functools.cache
def check_usable(env_id: str) -> None:
    """Raise QbinsError unless ``make_env`` can make ``env_id`` (found, Box actions, finite bounds); a
    task is made once per process for this check, however often its configs are resolved."""
    make_env(env_id).close()


def dims(env: gym.Env) -> tuple[int, int]:
    """(observation size, action size) of a flat Box/Box env."""
    return int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))


@functools.cache
def _dmc_step_limit(env_id: str) -> int | None:
    """A DeepMind Control task's own time limit in steps (its time limit over its control step: 1,000
    for the suite's tasks), which shimmy enforces by truncating, not by a TimeLimit wrapper."""
    env = make_env(env_id)
    limit = getattr(getattr(env.unwrapped, "_env", None), "_step_limit", None)
    env.close()
    return int(limit) if limit is not None and np.isfinite(limit) else None


def time_limit(env_id: str) -> int | None:
    """The time limit (``max_episode_steps``) ``gym.make(env_id)`` wraps the task in, or None (a
    DeepMind Control task: its own step limit)."""
    check_env_id(env_id)
    if is_dmc(env_id):
        return _dmc_step_limit(env_id)
    spec = gym.spec(env_id.rpartition(":")[2] if env_id not in gym.registry else env_id)
    return spec.max_episode_steps
