"""The compiled (pure-function) update gives the eager update's parameters on the same batches."""

import pytest
import torch

import qbins
from qbins.agents import build_agent
from tests.test_agents import batch


def pair(name, compile, **sets):
    torch.manual_seed(0)
    cfg = qbins.make_config(name, "Pendulum-v1", hidden=(32, 32), **sets)
    eager, fn = build_agent(cfg, 3, 1), build_agent(cfg, 3, 1)
    fn.load_state_dict(eager.state_dict())
    fn.enable_compile(compile=compile)
    return eager, fn


def run(agent, n=4):
    torch.manual_seed(123)
    return [agent.update(batch(seed=i)) for i in range(n)]


def assert_same(eager, fn, m_eager, m_fn, atol):
    for (n, p), q in zip(eager.named_parameters(), fn.parameters()):
        assert torch.allclose(p, q, atol=atol, rtol=1e-4), n
    for a, b in zip(m_eager, m_fn):
        assert set(a) == set(b)
        for k in a:
            assert torch.allclose(a[k], b[k], atol=atol, rtol=1e-4), k
    for pe, pf in zip(list(eager.critic_opt.state.values()), list(fn.critic_opt.state.values())):
        assert torch.allclose(pe["exp_avg_sq"], pf["exp_avg_sq"], atol=1e-8) and pe["step"] == pf["step"]


@pytest.mark.parametrize("name", ["ce", "kl", "td3", "ctd4", "sac"])
def test_functional_update_matches_eager(name):
    eager, fn = pair(name, compile=False)
    assert_same(eager, fn, run(eager), run(fn), atol=1e-6)


@pytest.mark.parametrize("name", ["td3", "sac"])
def test_functional_update_applies_the_episodic_lower_bound(name):
    """The pure update hands the batch's return-to-go to the target (a bound of 5 above every raw
    target where the test batch has one)."""

    def bound_run(agent, n=4):
        torch.manual_seed(123)
        out = []
        for i in range(n):
            b = batch(seed=i)
            out.append(
                agent.update(b._replace(return_to_go=torch.where(torch.isfinite(b.return_to_go), 5.0, -float("inf"))))
            )
        return out

    eager, fn = pair(name, compile=False, lower_bound="episodic")
    m_eager, m_fn = bound_run(eager), bound_run(fn)
    assert_same(eager, fn, m_eager, m_fn, atol=1e-6)
    assert m_fn[0]["target_q_mean"] > run(pair(name, compile=False)[1])[0]["target_q_mean"] + 1.0


# td3 and sac in the slow phase (each compiles twice, ~30 s on 2 cores): ce keeps the fast suite honest
@pytest.mark.parametrize(
    "name", ["ce", pytest.param("td3", marks=pytest.mark.slow), pytest.param("sac", marks=pytest.mark.slow)]
)
def test_compiled_update_matches_eager(name):
    eager, fn = pair(name, compile=True)
    assert_same(eager, fn, run(eager), run(fn), atol=1e-5)
    assert fn.compiled.compile_time_s > 0


def test_compiled_checkpoint_resumes_eagerly(tmp_path):
    eager, fn = pair("ce", compile=False)
    run(fn, 2)
    other = build_agent(fn.cfg, 3, 1)
    other.load_state_dict(fn.state_dict())
    other.load_extra_state(fn.extra_state())
    assert other.critic_opt.state_dict()["state"][0]["step"] == 2


@pytest.mark.parametrize("name", ["ce", "sac", "ctd4"])
def test_bf16_autocast_update_keeps_float32_state(name):
    torch.manual_seed(0)
    a = build_agent(qbins.make_config(name, "Pendulum-v1", hidden=(32, 32), precision="bf16"), 3, 1)
    b = batch()
    m = a.update(b)
    assert all(torch.isfinite(v) for v in m.values())
    assert all(p.dtype == torch.float32 for p in a.parameters())
    if name == "ce":
        with torch.autocast("cpu", dtype=torch.bfloat16):
            target = a.critic_target.target(b.next_obs, a.actor_target(b.next_obs), b.reward, b.terminated, 0.99)
        assert target.dtype == torch.float32
        assert torch.allclose(target.sum(-1), torch.ones(len(target)), atol=1e-5)  # mass still conserved


def _fake_compile(monkeypatch, calls, fail=False, first_call_s=0.0):
    """Replace torch.compile: record its options and return the function (after a pause on its first
    call), or one that raises as a missing compiler does."""
    import time

    def fake(fn, **options):
        calls.append(options)
        state = {"first": True}

        def wrapped(*args):
            if fail:
                raise RuntimeError("no compiler")
            if state.pop("first", False):
                time.sleep(first_call_s)
            return fn(*args)

        return wrapped

    monkeypatch.setattr(torch, "compile", fake)


def test_compile_false_never_calls_torch_compile(monkeypatch):
    calls = []
    _fake_compile(monkeypatch, calls)
    eager, fn = pair("td3", compile=False)
    run(fn)
    assert calls == [] and fn.compiled.compile is False


def test_compile_true_compiles_each_flags_step_whole_and_static_and_times_it(monkeypatch):
    calls = []
    _fake_compile(monkeypatch, calls, first_call_s=0.05)
    eager, fn = pair("td3", compile=True)  # td3: a critic-only and a critic+actor step
    assert_same(eager, fn, run(eager), run(fn), atol=1e-6)
    assert calls == [{"fullgraph": True, "dynamic": False}] * 2
    assert 0.1 <= fn.compiled.compile_time_s < 60  # both first calls, each paused 0.05 s


@pytest.mark.parametrize("name, sets", [("sac", {}), ("td3", {"policy_delay": 1})])  # td3: the actor at every update
def test_a_failing_compiler_warns_once_and_runs_the_same_update_eagerly(monkeypatch, name, sets):
    calls = []
    _fake_compile(monkeypatch, calls, fail=True)
    eager, fn = pair(name, compile=True, **sets)
    with pytest.warns(UserWarning) as caught:
        m_fn = run(fn)
    msgs = [str(w.message) for w in caught if "torch.compile" in str(w.message)]
    assert msgs == ["torch.compile is unavailable (RuntimeError: no compiler); running the update eagerly"]
    assert fn.compiled.compile is False
    assert_same(eager, fn, run(eager), m_fn, atol=1e-6)


@pytest.mark.parametrize("name", ["td3", "sac"])
def test_enable_compile_compiles_unless_told_not_to(name):
    agent = build_agent(qbins.make_config(name, "Pendulum-v1", hidden=(8,)), 3, 1)
    agent.enable_compile()
    assert agent.compiled is not None and agent.compiled.compile is True
    agent.enable_compile(compile=False)
    assert agent.compiled is not None and agent.compiled.compile is False
    assert type(agent.compiled)(agent).compile is True  # the update classes compile by default


def test_a_population_refuses_agents_of_other_configs():
    from qbins.agents.compiled import PopulationUpdate
    from qbins.errors import QbinsError

    def make(name, **sets):
        return build_agent(qbins.make_config(name, "Pendulum-v1", hidden=(8,), **sets), 3, 1)

    msg = "^a population needs agents of one config that differ only in their seed$"
    with pytest.raises(QbinsError, match=msg):
        PopulationUpdate([make("td3"), make("td3", critic_lr=1e-3)], compile=False)
    with pytest.raises(QbinsError, match=msg):
        PopulationUpdate([make("td3"), make("ce")], compile=False)


@pytest.mark.parametrize("compile, compiled", [(True, True), (False, False), ("auto", False)])
def test_build_agent_compiles_only_at_compile_true(compile, compiled):
    # compile=auto is the training loop's to resolve (it knows the run's length)
    for name in ("td3", "sac"):
        agent = build_agent(qbins.make_config(name, "Pendulum-v1", hidden=(8,), compile=compile), 3, 1)
        assert (agent.compiled is not None) is compiled, name
        assert not compiled or agent.compiled.compile is True


def test_fp32_builds_without_a_precision_warning(recwarn):
    agent = build_agent(qbins.make_config("ce", "Pendulum-v1", hidden=(8,)), 3, 1)
    assert agent.precision == "fp32" and not [w for w in recwarn if "precision" in str(w.message)]


def test_many_agents_per_process_raise_dynamos_cache_limits_but_never_lower_them():
    from qbins.agents.compiled import _allow_many_graphs

    cfg = torch._dynamo.config  # config.patch restores the process's limits afterwards
    with cfg.patch(cache_size_limit=8, accumulated_cache_size_limit=256):
        _allow_many_graphs()
        assert (cfg.cache_size_limit, cfg.accumulated_cache_size_limit) == (512, 4096)
    with cfg.patch(cache_size_limit=1000, accumulated_cache_size_limit=5000):
        _allow_many_graphs()
        assert (cfg.cache_size_limit, cfg.accumulated_cache_size_limit) == (1000, 5000)
