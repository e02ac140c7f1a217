"""`mcep results`: Table 1, the strength study and the claims regenerated from raw run files,
with the numbers of the runs' own rows, the same bytes twice."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from mcep.cli import main


@pytest.fixture(scope="module")
def results_tree(hopper_random, tmp_path_factory):
    """results/table1-v5 with one real two-seed TD3BC-MCEP job on a file named like a v5
    dataset (the suite's random Hopper data), copied as the issue asks: small files only."""
    tmp = tmp_path_factory.mktemp("res")
    data = tmp / "hopper-medium-v5.hdf5"
    shutil.copy(hopper_random, data)
    run = tmp / "run"
    args = ["train", "td3bc-mcep", "--dataset", str(data), "--steps", "40", "--seeds", "0", "1"]
    args += ["--alpha-eval", "1", "2.5", "10", "30", "100", "--eval-every", "20"]
    args += ["--log-every", "20", "--eval-episodes", "1", "--hidden", "16", "16"]
    args += ["--batch-size", "32", "--no-progress", "--out", str(run)]
    assert main(args) == 0
    job = tmp / "results" / "table1-v5" / "td3bc-mcep" / "dataset=hopper-medium-v5__seeds=0-1"
    job.mkdir(parents=True)
    for name in ("config.json", "run.json", "metrics.jsonl"):
        shutil.copy(run / name, job / name)
    return tmp / "results", job


def test_table1_cells_are_the_runs_last_scores(results_tree, capsys):
    root, job = results_tree
    assert main(["results", "--root", str(root)]) == 0
    rows = [json.loads(ln) for ln in (job / "metrics.jsonl").read_text().splitlines()]
    last = {
        (r["policy"], r["strength"], r["seed"]): r["normalized_score"]
        for r in rows
        if r.get("step") == 40 and "policy" in r
    }
    table = (root / "table1-v5" / "table1.md").read_text()
    (line,) = [ln for ln in table.splitlines() if ln.startswith("| hopper-medium-v5 |")]
    cells = [c.strip() for c in line.strip("|").split("|")]
    for col, (role, s) in ((1, ("target", 2.5)), (2, ("evaluation", 10.0))):
        v = np.array([last[(role, s, 0)], last[(role, s, 1)]])
        expected = f"{v.mean():.1f} +- {v.std(ddof=1) / np.sqrt(2):.1f} (2)"
        assert cells[col] == expected
    assert cells[3] == "-" and cells[4] == "-"  # no AWAC job yet
    claims = (root / "table1-v5" / "claims.md").read_text()
    assert "td3bc-mcep hopper-medium-v5: evaluation - target" in claims
    assert "over 2 seeds (paired)" in claims and "Not run yet (protocol 3)." in claims
    strengths = (root / "table1-v5" / "strengths.md").read_text()
    assert strengths.count("(2)") == 6  # the target and five evaluation strengths


def test_results_twice_writes_the_same_bytes(results_tree):
    root, _ = results_tree
    assert main(["results", "--root", str(root)]) == 0
    first = {p: p.read_bytes() for p in sorted((root / "table1-v5").glob("*.*"))}
    assert main(["results", "--root", str(root)]) == 0
    again = {p: p.read_bytes() for p in sorted((root / "table1-v5").glob("*.*"))}
    assert first == again and any(p.suffix == ".png" for p in first)


def test_bench_tables_are_the_benchmarks_own_medians_and_ratios(tmp_path):
    from mcep.experiments.bench_tables import write_bench_tables

    record = {
        "updates_per_s_median": {"fused dql": 20.0, "mcep dql": 19.25},
        "rounds": {"fused dql": [{"updates_per_s": 20.0}], "mcep dql": [{"updates_per_s": 19.25}]},
        "ratios": {"mcep_dql_over_fused": 0.9625},
        "td3bc_over_hand_fused": 1.02,
        "steps_per_round": 200,
    }
    (tmp_path / "x_throughput.json").write_text(json.dumps(record))
    (tmp_path / "other.json").write_text(json.dumps({"median": 3}))  # not a throughput record
    (out,) = write_bench_tables(tmp_path)
    text = out.read_text()
    assert out.name == "x_throughput.md"
    assert "| mcep dql | 19.2 | 19.2 |" in text and "| fused dql | 20.0 | 20.0 |" in text
    assert "| mcep_dql_over_fused | 0.963 |" in text and "| td3bc_over_hand_fused | 1.020 |" in text
