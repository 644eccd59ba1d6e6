"""Published MuJoCo curves (provenance, nearest evaluation step) and rliable's aggregates by hand."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from qbins.analysis import published
from qbins.errors import QbinsError


def test_the_committed_reference_table_has_its_provenance():
    table, prov = published.load_published()
    assert {p["algorithm"] for p in prov} == {"SAC", "SimbaV2 (UTD 2)", "TD3"}
    for p in prov:
        assert p["repository"].startswith("https://github.com/") and len(p["commit"]) == 40 and p["seeds"] >= 5
    at = published.at_step(table[table.algorithm == "SAC"], 100_000)
    assert set(at.step) == {99_996}  # SimbaV2 evaluates SAC every 16,666 steps
    assert at.groupby("task").seed.nunique().to_dict() == {t: 10 for t in ("Ant", "HalfCheetah", "Hopper", "Walker2d")}


def _write(tmp_path, prov):
    rows = pd.DataFrame(
        dict(source="S", algorithm="A", task="Hopper", env="Hopper-v4", seed=[0, 1], step=100_000, value=[1.0, 3.0])
    )
    rows.to_csv(tmp_path / "mujoco-published.csv", index=False)
    (tmp_path / "mujoco-published.json").write_text(json.dumps({"curves": prov}))


def test_the_loader_refuses_curves_without_provenance(tmp_path):
    full = dict(source="S", algorithm="A", repository="https://github.com/x/y", path="p", commit="a" * 40)
    full.update(seeds=2, protocol="every 5k steps")
    _write(tmp_path, [full])
    assert len(published.load_published(tmp_path)[0]) == 2
    for field in ("repository", "commit", "protocol", "seeds"):
        _write(tmp_path, [{k: v for k, v in full.items() if k != field}])
        with pytest.raises(QbinsError, match=f"lack provenance fields \\['{field}'\\]"):
            published.load_published(tmp_path)
    _write(tmp_path, [{**full, "commit": "abc"}])
    with pytest.raises(QbinsError, match="no full commit"):
        published.load_published(tmp_path)
    _write(tmp_path, [{**full, "algorithm": "B"}])
    with pytest.raises(QbinsError, match="curves without provenance"):
        published.load_published(tmp_path)


def test_rliable_aggregates_equal_a_hand_computation():
    # 4 runs x 2 tasks of normalised scores
    x = np.array([[0.2, 1.4], [0.6, 0.9], [1.0, 0.1], [0.4, 0.7]])
    y = np.array([[0.1, 0.5], [0.3, 0.6], [0.5, 0.2], [0.2, 0.8]])
    agg = published.aggregates({"x": x, "y": y}, reps=200).set_index("algorithm")
    flat = np.sort(x.ravel())  # 8 scores: IQM = mean of the middle 4 (trimmed 25% each side)
    assert np.isclose(agg.loc["x", "iqm"], flat[2:6].mean())
    assert np.isclose(agg.loc["x", "optimality_gap"], np.mean(1 - np.minimum(x, 1.0)))
    assert agg.loc["x", "iqm_lo"] <= agg.loc["x", "iqm"] <= agg.loc["x", "iqm_hi"]
    p, lo, hi = published.probability_of_improvement(x, y, reps=200)
    by_task = [np.mean([(a > b) + 0.5 * (a == b) for a in x[:, t] for b in y[:, t]]) for t in range(2)]
    assert np.isclose(p, np.mean(by_task)) and lo <= p <= hi


def test_normalise_maps_random_to_0_and_the_reference_to_1():
    s = pd.DataFrame(dict(task=["Hopper", "Hopper"], value=[18.0, 3018.0]))
    n = published.normalise(s, {"Hopper": 18.0}, {"Hopper": 3018.0})
    assert n.value.tolist() == [0.0, 1.0]
    with pytest.raises(QbinsError, match="no random or reference score for tasks \\['Hopper'\\]"):
        published.normalise(s, {}, {"Hopper": 1.0})
