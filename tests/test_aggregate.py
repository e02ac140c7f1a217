"""mcep table's aggregates (rliable): IQM with stratified-bootstrap intervals and the probability
that the evaluation policy improves on the target, against values worked out by hand."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_report import _fake_run, eval_row

from mcep.cli import main

pytest.importorskip("rliable")

TGT, EV = "td3bc-mcep target (alpha=2.5)", "td3bc-mcep eval (alpha=10)"
# dataset -> seed -> (target score, evaluation score)
SCORES = {
    "hopper-medium-v5": {0: (1.0, 3.0), 1: (2.0, 4.0), 2: (5.0, 5.0), 3: (7.0, 6.0)},
    "walker2d-medium-v5": {0: (10.0, 20.0), 1: (11.0, 30.0), 2: (12.0, 40.0), 3: (13.0, 50.0)},
}


def per_seed_of(scores=SCORES):
    out = {}
    for d, seeds in scores.items():
        out[(d, TGT)] = {s: t for s, (t, _) in seeds.items()}
        out[(d, EV)] = {s: e for s, (_, e) in seeds.items()}
    return out


def test_iqm_and_improvement_by_hand():
    from mcep.aggregate import aggregates

    agg = aggregates(per_seed_of(), list(SCORES), [TGT, EV], reps=200, seed=3)
    target, evaluation = agg["iqm"]
    # 8 scores each; the IQM drops the lowest and highest 2 and averages the middle 4
    assert target["iqm"] == pytest.approx(np.mean([5.0, 7.0, 10.0, 11.0]))
    assert evaluation["iqm"] == pytest.approx(np.mean([5.0, 6.0, 20.0, 30.0]))
    for p in (target, evaluation):
        assert p["ci95"][0] <= p["iqm"] <= p["ci95"][1]
        assert p["ci95"][0] < p["ci95"][1]
        assert p["datasets"] == list(SCORES) and p["seeds_per_dataset"] == 4
    (imp,) = agg["improvement"]
    assert (imp["evaluation"], imp["target"]) == (EV, TGT)
    # hopper: of the 16 (eval, target) pairs, eval wins 9 and ties 1 (5 vs 5): 9.5 / 16;
    # walker2d: eval wins all 16
    assert imp["probability"] == pytest.approx((9.5 / 16 + 1.0) / 2)
    assert imp["ci95"][0] <= imp["probability"] <= imp["ci95"][1] <= 1.0
    # the same bootstrap seed, the same intervals
    again = aggregates(per_seed_of(), list(SCORES), [TGT, EV], reps=200, seed=3)
    assert again == agg


def test_bootstrap_is_stratified_by_dataset():
    """Seeds resampled within each dataset: a policy whose seeds agree on every dataset has
    nothing to resample, so its interval is the point (a pooled bootstrap would mix datasets)."""
    from mcep.aggregate import aggregates

    flat = {
        d: {s: (float(10 * k + 1), float(10 * k + 5)) for s in range(3)}
        for k, d in enumerate(["a", "b", "c", "d"])
    }
    agg = aggregates(per_seed_of(flat), list(flat), [TGT, EV], reps=100)
    for p in agg["iqm"]:
        assert p["ci95"][0] == pytest.approx(p["iqm"]) and p["ci95"][1] == pytest.approx(p["iqm"])
    # evaluation beats target on every dataset, every pair
    assert agg["improvement"][0]["probability"] == 1.0
    assert agg["improvement"][0]["ci95"] == [1.0, 1.0]


def test_unequal_seed_counts_use_the_fewest():
    from mcep.aggregate import score_matrix

    per_seed = {("a", "x"): {2: 5.0, 0: 1.0, 1: 3.0}, ("b", "x"): {7: 2.0, 4: 4.0}}
    m, have, cut = score_matrix(per_seed, "x", ["a", "b"])
    assert have == ["a", "b"] and cut
    np.testing.assert_array_equal(m, [[1.0, 4.0], [3.0, 2.0]])  # seeds in order, first 2


def _runs(tmp_path):
    runs = []
    for i, (d, seeds) in enumerate(SCORES.items()):
        rows = []
        for s, (t, e) in seeds.items():
            rows += [eval_row(20, s, "target", 2.5, t), eval_row(20, s, "evaluation", 10.0, e)]
        runs.append(_fake_run(tmp_path, f"r{i}", "td3bc-mcep", f"data/{d}.hdf5", rows))
    return runs


def test_table_json_and_plot(tmp_path, capsys):
    runs = _runs(tmp_path)
    plot = tmp_path / "agg.png"
    args = ["table", *map(str, runs), "--reps", "200"]
    assert main([*args, "--json", "--plot", str(plot)]) == 0
    record = json.loads(capsys.readouterr().out)
    assert record["datasets"] == list(SCORES) and record["policies"] == [TGT, EV]
    cell = [c for c in record["cells"] if c["dataset"] == "hopper-medium-v5" and c["policy"] == EV]
    assert cell[0]["mean"] == 4.5 and cell[0]["seeds"] == {"0": 3.0, "1": 4.0, "2": 5.0, "3": 6.0}
    iqm = {p["column"]: p["iqm"] for p in record["iqm"]}
    assert iqm[TGT] == pytest.approx(8.25) and iqm[EV] == pytest.approx(15.25)
    assert record["improvement"][0]["probability"] == pytest.approx((9.5 / 16 + 1) / 2)
    assert record["bootstrap"]["reps"] == 200

    import matplotlib.image

    image = matplotlib.image.imread(str(plot))
    assert image.shape[1] > image.shape[0] > 200  # two panels side by side
    assert image.std() > 0.05  # not blank

    # the markdown table keeps mean +- standard error per dataset, then the aggregates
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "| hopper-medium-v5 | 3.8 +- 1.4 | 4.5 +- 0.6 |" in text
    assert f"| {TGT} | 8.2 | [" in text and f"| {EV} | {TGT} | 0.80 | [" in text
