"""The fast path, decided once per run: compiled updates (``compile=auto``) and bf16 that pays.

``decide_compile`` compiles wherever a working compiler exists and the run makes enough
updates to repay compiling; ``decide_precision`` keeps ``precision=bf16`` only where this
machine's bf16 matmuls are not slower than its fp32 ones (CPUs without AVX512-BF16 or AMX
emulate bf16 matmuls, tens of times slower). Both return the choice and a one-line reason,
which the run prints and records in its summary (``compiled``, ``precision_used``).
"""

from __future__ import annotations

import functools
import os
import shutil
import tempfile
import time
from pathlib import Path

import torch

from qbins.compile_costs import cache_home, decide_from_costs

# Compiling the update costs ~1-2 s with a warm inductor cache and 10-30 s cold (measured on a
# 2-core AMD EPYC, torch 2.13); per `ce` update of the default 2x256 networks it saves ~0.5 ms at
# one thread and 2.2 ms at two there (161 -> 251 updates/s), 1.2 ms on an Intel Xeon with AMX.
# 10,000 updates repay a cold compile at two threads and a warm one everywhere; shorter runs
# (smoke tests, the test suite) stay eager.
COMPILE_MIN_UPDATES = 10_000
# bf16 is kept when its matmuls run at least this fraction of the fp32 rate.
BF16_MIN_RATIO = 1.0


def compiler_problem(device: str) -> str | None:
    """Why ``torch.compile`` cannot run the update on ``device`` here, or None when it can."""
    import torch._dynamo

    if not torch._dynamo.is_dynamo_supported():
        return "torch.compile does not support this Python"
    if torch.device(device).type == "cpu":
        try:
            from torch._inductor.cpp_builder import get_cpp_compiler

            cxx = get_cpp_compiler()
        except Exception:  # private API moved or no compiler found: look for one ourselves
            cxx = next((c for c in ("g++", "c++", "clang++") if shutil.which(c)), None)
        if not cxx or not shutil.which(cxx):
            return "no C++ compiler (g++ or clang++) on PATH for torch.compile's CPU backend"
    return None


def inductor_cache_dir() -> Path:
    """Where compiled updates are cached between runs: ``$TORCHINDUCTOR_CACHE_DIR`` when set, else
    ``$XDG_CACHE_HOME/qbins/inductor`` (``~/.cache/qbins/inductor``). Torch's own default lies under
    the temporary directory, which a reboot empties: a cold compile costs 10-30 s, a warm one 1-2 s."""
    if os.environ.get("TORCHINDUCTOR_CACHE_DIR"):
        return Path(os.environ["TORCHINDUCTOR_CACHE_DIR"])
    return cache_home() / "inductor"


def use_inductor_cache() -> Path:
    """Point torch's inductor at ``inductor_cache_dir()`` (a user's ``TORCHINDUCTOR_CACHE_DIR`` wins)."""
    path = inductor_cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:  # e.g. a read-only home: torch's default stays
        return Path(tempfile.gettempdir())
    os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", str(path))
    return path


def decide_compile(
    compile: bool | str,
    device: str,
    learn_steps: int,
    costs: dict[str, float] | None = None,
    updates_per_step: int = 1,
) -> tuple[bool, str]:
    """``compile`` resolved for a run of ``learn_steps`` learning steps (env steps after the warm-up)
    of ``updates_per_step`` gradient updates each: (use it, why).

    ``auto`` decides from ``costs``, this machine's recorded seconds per learning step eager and
    compiled and seconds of compiling for the run's setup (``qbins.compile_costs``), when both speeds
    are known; otherwise it compiles from ``COMPILE_MIN_UPDATES`` updates. A run that compiles uses
    the cache of earlier runs' compiled updates (``use_inductor_cache``)."""
    use, why = _decide_compile(compile, device, learn_steps, costs or {}, updates_per_step)
    if use:
        use_inductor_cache()
    return use, why


def _decide_compile(compile, device: str, learn_steps: int, costs: dict[str, float], ups: int) -> tuple[bool, str]:
    if compile is True:
        return True, "compile=true"
    if compile is False:
        return False, "compile=false"
    decision = decide_from_costs(learn_steps, costs)  # the costs are per learning step of this setup
    if decision is None:  # this setup's costs not measured both ways yet: the fixed rule
        updates = learn_steps * ups
        n = f"{updates} updates" + (f" ({learn_steps} learning steps x {ups})" if ups != 1 else "")
        if updates < COMPILE_MIN_UPDATES:
            return False, (
                f"{n} are too few to repay compiling (auto compiles from {COMPILE_MIN_UPDATES} "
                "until this machine has run the setup both eager and compiled)"
            )
        decision = True, f"compile=auto: {n} repay compiling"
    problem = compiler_problem(device) if decision[0] else None
    return (False, problem) if problem is not None else decision


def matmul_rate(dtype: torch.dtype = torch.float32, device: str = "cpu", n: int = 256, seconds: float = 0.1) -> float:
    """Measured GFLOP/s of an n x n x n matmul in ``dtype`` on ``device`` (current threads)."""
    d = torch.device(device)
    g = torch.Generator(device=d).manual_seed(0)  # its own stream: measuring never moves a run's RNG
    a = torch.randn(n, n, device=d, generator=g).to(dtype)
    b = torch.randn(n, n, device=d, generator=g).to(dtype)
    a @ b  # warm-up (kernel selection, first-touch)
    sync = torch.cuda.synchronize if d.type == "cuda" else (lambda: None)
    sync()
    k, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a @ b
        k += 1
        if k % 8 == 0:
            sync()
    sync()
    return 2.0 * n**3 * k / max(time.perf_counter() - t0, 1e-9) / 1e9


@functools.cache
def matmul_rates(device: str = "cpu", n: int = 256, seconds: float = 0.1) -> dict[str, float]:
    """Measured GFLOP/s of one n x n x n matmul in fp32 and bf16 on ``device`` (current threads)."""
    return {
        "fp32": matmul_rate(torch.float32, device, n, seconds),
        "bf16": matmul_rate(torch.bfloat16, device, n, seconds),
    }


def decide_precision(precision: str, device: str) -> tuple[str, str]:
    """``precision`` resolved for this machine: (``fp32`` or ``bf16``, why)."""
    if precision != "bf16" or torch.device(device).type != "cpu":
        return precision, f"precision={precision}"
    rates = matmul_rates(device)
    if rates["bf16"] < BF16_MIN_RATIO * rates["fp32"]:
        return "fp32", (
            f"precision=bf16 would be slower here: bf16 matmuls run at {rates['bf16']:.1f} GFLOP/s vs "
            f"{rates['fp32']:.1f} fp32 (no AVX512-BF16/AMX), so the run uses fp32"
        )
    return "bf16", f"precision=bf16: bf16 matmuls {rates['bf16']:.1f} GFLOP/s vs {rates['fp32']:.1f} fp32"


class ThreadShare:
    """``threads=0`` (auto): this process's torch threads follow how many qbins trainers share the CPUs
    when the run starts.

    Each training process holds an exclusive ``flock`` on its own file in one per-user directory,
    which holds its thread count when it was given one (``threads=N``: a study's workers) and 0
    otherwise; ``refresh`` (once, when the run starts) reads the files still locked and sets
    ``torch.set_num_threads(max(1, (cpus - fixed) // auto))``: ``cpus`` the CPUs this process may
    run on (``taskset`` respected, capped at torch's default), ``fixed`` the threads of the trainers
    that were given a count, ``auto`` the trainers that share the rest (this one included). A run
    started beside a 2-worker study on 2 cores takes one thread, not two that spin-wait. The count
    is kept for the run's life and its resume: one that changed mid-run would change the matmuls'
    rounding and so the run's numbers;
    it is in summary.json as ``torch_threads`` (pass it as ``threads=N`` to reproduce the run). A run
    started alone keeps every core; two started side by side each take half instead of spin-waiting
    on each other's threads (OpenMP busy-waits between parallel regions: on a 2-core machine two
    2-thread processes ran 3x slower than two 1-thread ones). An explicit ``threads=N`` is kept.
    """

    def __init__(self, threads: int, directory: str | None = None):
        self.fixed = threads > 0
        self.file = None
        if self.fixed:
            torch.set_num_threads(threads)
        self.cpus = max(1, min(torch.get_num_threads(), len(os.sched_getaffinity(0))))
        self.dir = Path(directory or tempfile.gettempdir()) / f"qbins-trainers-{os.getuid()}"
        try:
            import fcntl

            self.dir.mkdir(parents=True, exist_ok=True)
            self.file = open(self.dir / f"{os.getpid()}-{id(self)}", "w")  # noqa: SIM115 (held for the run)
            fcntl.flock(self.file, fcntl.LOCK_EX | fcntl.LOCK_NB)
            self.file.write(str(threads if self.fixed else 0))
            self.file.flush()
        except (OSError, ImportError):  # no flock (or a read-only temp dir): keep torch's default
            self.file = None
        self.refresh()

    def others(self) -> list[int]:
        """The thread counts of the qbins trainers holding a lock in the directory (this one included;
        0 for a trainer that shares what the fixed ones leave)."""
        import fcntl

        counts = []
        for path in self.dir.iterdir():
            try:
                with open(path) as fh:
                    try:
                        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    except BlockingIOError:  # held: a live trainer
                        text = fh.read().strip()
                        counts.append(int(text) if text.isdigit() else 0)
                        continue
                    fcntl.flock(fh, fcntl.LOCK_UN)
                path.unlink(missing_ok=True)  # nobody holds it: a finished or killed trainer's file
            except OSError:
                continue
        return counts or [0]

    def trainers(self) -> int:
        """qbins training processes holding a lock in the directory (this one included)."""
        return len(self.others())

    def refresh(self) -> int:
        """Set and return the thread count for the trainers running now."""
        if self.fixed or self.file is None:
            return torch.get_num_threads()
        counts = self.others()
        auto = max(1, sum(1 for c in counts if c == 0))
        threads = max(1, (self.cpus - sum(counts)) // auto)
        if threads != torch.get_num_threads():
            torch.set_num_threads(threads)
        return threads

    def close(self) -> None:
        if self.file is not None:
            path = Path(self.file.name)
            self.file.close()  # releases the lock
            path.unlink(missing_ok=True)
            self.file = None
            if not self.fixed:
                torch.set_num_threads(self.cpus)
