"""Property-based tests (Hypothesis) of the categorical maths and of config parsing.

Training (in the same test process) flushes denormals to zero, a process-wide CPU setting under
which Hypothesis cannot draw floats; these tests switch it off while they run."""

import dataclasses

import pytest
import torch
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from qbins.config import Config, parse_sets, parse_value
from qbins.errors import QbinsError
from qbins.functional import categorical as cat


@pytest.fixture(autouse=True)
def ieee_floats():
    torch.set_flush_denormal(False)
    yield
    torch.set_flush_denormal(True)


SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
DTYPES = st.sampled_from([torch.float32, torch.float64])


@st.composite
def projection_case(draw, inside: bool):
    dtype = draw(DTYPES)
    v_min = draw(st.floats(-1000, 100, allow_nan=False, allow_subnormal=False))
    width = draw(st.floats(1e-2, 2000, allow_nan=False, allow_subnormal=False))
    v_max = v_min + width
    k = draw(st.integers(2, 101))
    b = draw(st.integers(1, 8))
    gamma = draw(st.floats(0.0, 1.0, exclude_min=True, allow_subnormal=False))
    done = torch.tensor(draw(st.lists(st.booleans(), min_size=b, max_size=b)), dtype=dtype)
    if inside:  # every shifted atom r + gamma z_i (or r itself when done) lies in [v_min, v_max]
        lo, hi = v_min * (1 - gamma), v_max * (1 - gamma)
        rewards = [
            draw(st.floats(v_min, v_max, allow_subnormal=False) if d else st.floats(lo, hi, allow_subnormal=False))
            for d in done
        ]
    else:
        rewards = draw(st.lists(st.floats(-1e4, 1e4, allow_nan=False, allow_subnormal=False), min_size=b, max_size=b))
    logits = torch.tensor(
        draw(st.lists(st.floats(-20, 20, allow_subnormal=False), min_size=b * k, max_size=b * k)), dtype=dtype
    )
    probs = torch.softmax(logits.reshape(b, k), -1)  # (B, K)
    atoms = cat.support(v_min, v_max, k, dtype=dtype)
    return probs, torch.tensor(rewards, dtype=dtype), done, gamma, atoms


@SETTINGS
@given(projection_case(inside=False))
def test_projection_conserves_mass_and_stays_on_the_support(case):
    probs, rewards, done, gamma, atoms = case
    out = cat.project(probs, rewards, done, gamma, atoms)
    assert out.dtype == probs.dtype and out.shape == probs.shape
    tol = 1e-5 if probs.dtype == torch.float32 else 1e-10
    assert torch.all(out >= -tol)
    torch.testing.assert_close(out.sum(-1), torch.ones_like(rewards), atol=tol, rtol=0)
    mean = out @ atoms  # (B,)
    assert torch.all(mean >= atoms[0] - tol * abs(atoms[0]) - tol)
    assert torch.all(mean <= atoms[-1] + tol * abs(atoms[-1]) + tol)


@SETTINGS
@given(projection_case(inside=True))
def test_projection_keeps_the_mean_for_targets_inside_the_support(case):
    probs, rewards, done, gamma, atoms = case
    out = cat.project(probs, rewards, done, gamma, atoms)
    expected = rewards + gamma * (1 - done) * (probs @ atoms)  # the Bellman target's mean
    scale = float(atoms.abs().max()) + 1.0
    tol = 2e-5 * scale if probs.dtype == torch.float32 else 1e-9 * scale
    torch.testing.assert_close(out @ atoms, expected, atol=tol, rtol=0)


@SETTINGS
@given(
    v_min=st.floats(-1000, 0, allow_nan=False, allow_subnormal=False),
    width=st.floats(1.0, 2000, allow_nan=False, allow_subnormal=False),
    k=st.integers(2, 101),
    at_max=st.booleans(),
)
def test_float32_target_exactly_on_an_end_atom_keeps_all_its_mass_there(v_min, width, k, at_max):
    atoms = cat.support(v_min, v_min + width, k, dtype=torch.float32)
    target = atoms[-1] if at_max else atoms[0]
    probs = torch.softmax(torch.randn(3, k), -1)
    out = cat.project(probs, target.expand(3).clone(), torch.ones(3), 0.99, atoms)
    idx = k - 1 if at_max else 0
    others = torch.cat([out[:, :idx], out[:, idx + 1 :]], -1)
    assert torch.all(others == 0)  # not a grain of mass leaks to a neighbour
    torch.testing.assert_close(out[:, idx], probs.sum(-1), atol=1e-6, rtol=0)


KEYS = [f.name for f in dataclasses.fields(Config)]


@SETTINGS
@given(key=st.sampled_from(KEYS), text=st.text(max_size=30))
def test_set_values_raise_only_qbins_errors(key, text):
    try:
        value = parse_value(key, text)
        Config().replace(**{key: value})
    except QbinsError:
        pass


@SETTINGS
@given(items=st.lists(st.text(max_size=30), max_size=4))
def test_set_items_raise_only_qbins_errors(items):
    try:
        parse_sets(items)
    except QbinsError:
        pass


JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_subnormal=False) | st.text(max_size=10),
    lambda children: st.lists(children, max_size=3) | st.dictionaries(st.text(max_size=5), children, max_size=3),
    max_leaves=8,
)


@SETTINGS
@given(changes=st.dictionaries(st.sampled_from(KEYS + ["bogus"]), JSON, max_size=4))
def test_config_from_dict_raises_only_qbins_errors(changes):
    d = {**Config().to_dict(), **changes}
    try:
        cfg = Config.from_dict(d)
    except QbinsError:
        return
    assume(True)
    assert Config.from_dict(cfg.to_dict()) == cfg  # what it accepts round-trips


@SETTINGS
@given(d=JSON)
def test_config_from_anything_raises_only_qbins_errors(d):
    try:
        Config.from_dict(d)
    except QbinsError:
        pass
