"""`mcep results`: Table 1, the strength study and the claims regenerated from raw run files,
with the numbers of the runs' own rows, the same bytes twice."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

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
    diff = np.array([last[("evaluation", 10.0, k)] - last[("target", 2.5, k)] for k in (0, 1)])
    m, se = diff.mean(), diff.std(ddof=1) / np.sqrt(2)
    counts = [int(m - 2 * se > 0), int(m - 2 * se <= 0 < m), int(m <= 0)]
    assert (
        f"- verdict (td3bc-mcep): supported (mean - 2 standard errors > 0) on {counts[0]} of 1 "
        f"dataset(s), within noise on {counts[1]}, not supported on {counts[2]}"
    ) in claims
    means = {
        a: np.mean([last[("evaluation", a, k)] for k in (0, 1)]) for a in (1, 2.5, 10, 30, 100)
    }
    interior = int(max(means, key=means.get) not in (1, 100))
    assert f"- verdict: an interior alpha^e is best on {interior} of 1 dataset(s)" in claims
    strengths = (root / "table1-v5" / "strengths.md").read_text()
    assert strengths.count("(2)") == 6  # the target and five evaluation strengths


def test_results_twice_writes_the_same_bytes(results_tree):
    root, _ = results_tree
    assert main(["results", "--root", str(root)]) == 0
    first = {p: p.read_bytes() for p in sorted((root / "table1-v5").glob("*.*"))}
    assert main(["results", "--root", str(root)]) == 0
    again = {p: p.read_bytes() for p in sorted((root / "table1-v5").glob("*.*"))}
    assert first == again and any(p.suffix == ".png" for p in first)


def _load_job_state():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[1] / "results" / "job_state.py"
    spec = importlib.util.spec_from_file_location("job_state", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.job_state


def test_awac_and_stable_q_jobs_fill_their_columns_and_a_diverged_job_is_over(
    hopper_random, tmp_path
):
    """Protocols 2 and 4: an AWAC-MCEP job fills the AWAC columns with its last scores; plain
    TD3BC jobs fill the stable-Q zone, where a real run whose every seed the divergence guard
    stopped (a bound of 0.001 trips at the first update) is over for the finish scripts, not
    unfinished, and reads "Q diverged"."""
    job_state = _load_job_state()
    data = tmp_path / "hopper-medium-replay-v5.hdf5"
    shutil.copy(hopper_random, data)
    run = tmp_path / "runs" / "diverged"
    args = ["train", "td3bc", "--dataset", str(data), "--steps", "20", "--eval-every", "20"]
    args += ["--log-every", "20", "--eval-episodes", "1", "--hidden", "16", "16", "--seeds", "0"]
    args += ["--batch-size", "32", "--alpha-target", "100", "--q-bound", "0.001"]
    assert main([*args, "--no-progress", "--out", str(run)]) == 3  # no seed is left
    assert job_state(run) == "diverged"  # though the last chunk wrote its last checkpoint
    out = tmp_path / "results" / "table1-v5"
    (out / "td3bc" / "diverged").mkdir(parents=True)
    for f in ("config.json", "run.json", "metrics.jsonl"):
        shutil.copy(run / f, out / "td3bc" / "diverged" / f)

    ds = "data/hopper-medium-replay-v5.hdf5"
    evals = [_row(20, 0, "target", 1.0, 30.0, 0.0, "lambda")] + [
        _row(20, 0, "evaluation", lam, score, 0.0, "lambda")
        for lam, score in ((1.4, 20.0), (1.0, 31.0), (0.6, 44.0))
    ]
    evals = [{**r, "episodes": 10} for r in evals]
    _write_job(out / "awac-mcep" / "a", {"algo": "awac-mcep", "dataset": ds}, evals)
    bounded = [{**_row(20, 0, "target", 10.0, 25.0, 0.0), "episodes": 5}]
    config = {"algo": "td3bc", "dataset": ds, "alpha_target": 10.0, "steps": 20, "seeds": [0]}
    _write_job(out / "td3bc" / "b", config, bounded)
    assert job_state(out / "td3bc" / "b") == "unfinished"  # no checkpoint of its last step

    assert main(["results", "--root", str(tmp_path / "results")]) == 0
    (line,) = [ln for ln in (out / "table1.md").read_text().splitlines()
               if ln.startswith("| hopper-medium-replay-v5 |")]  # fmt: skip
    assert line == "| hopper-medium-replay-v5 | - | - | 30.0 (1) | 44.0 (1) |"  # one seed: no error
    ablation = (out / "ablation.md").read_text()
    assert "| - | - | - | 20.0 (1) | 31.0 (1) | 44.0 (1) |" in ablation
    strengths = (out / "strengths.md").read_text()
    assert "| - | 25.0 (1) Q bounded | - | - Q diverged (seed 0) |" in strengths
    claims = (out / "claims.md").read_text()
    assert "- plain TD3BC alpha 10 on hopper-medium-replay-v5: Q bounded" in claims
    assert "- plain TD3BC alpha 100 on hopper-medium-replay-v5: Q diverged (seed 0)" in claims
    assert "5-10 episodes per evaluation;" in claims  # the rows' own counts, not a typed one
    assert (out / "stable-q.png").stat().st_size > 0


def test_stable_q_counts_a_mean_q_past_what_the_data_allows_as_unstable(tmp_path):
    """Claim (iii): a seed the guard let run is still unstable when its critic's mean Q went
    past max|r| / (1 - discount), a tenth of the guard's default bound the config records
    (1000 here: 100 allowed); only target alphas milder than 2.5 count for the verdict."""
    out = tmp_path / "results" / "table1-v5"
    ds = "data/walker2d-medium-replay-v5.hdf5"
    peaks = {(2.5, 0): 150.0, (10.0, 0): 99.0, (10.0, 1): 250.0, (30.0, 0): 60.0}
    for (alpha, seed), peak in peaks.items():
        train = [
            {"step": s, "seed": seed, "q_mean": q} for s, q in ((10, 1.0), (20, peak), (30, 5.0))
        ]
        evals = [{**_row(30, seed, "target", alpha, 40.0, 0.0), "episodes": 10}]
        config = {"algo": "td3bc", "dataset": ds, "alpha_target": alpha, "q_bound": 1000.0}
        _write_job(out / "td3bc" / f"a{alpha:g}s{seed}", config, train + evals)
    assert main(["results", "--root", str(tmp_path / "results")]) == 0
    claims = (out / "claims.md").read_text().splitlines()
    assert "- plain TD3BC alpha 10 on walker2d-medium-replay-v5: Q overestimated (seed 1: mean Q " \
        "peaked at 250.0, 2.5x the 100.0 its data allows)" in claims  # fmt: skip
    assert "- plain TD3BC alpha 30 on walker2d-medium-replay-v5: Q bounded" in claims
    # alpha 2.5 overshoots too, but it is the protocol's own target alpha, not a milder one
    assert "- plain TD3BC alpha 2.5 on walker2d-medium-replay-v5: Q overestimated (seed 0: " \
        "mean Q peaked at 150.0, 1.5x the 100.0 its data allows)" in claims  # fmt: skip
    assert (
        "- verdict: supported on 1 of 3 seeds at target alphas milder than 2.5 "
        "(walker2d-medium-replay-v5 alpha 10 seed 1); on the others Q stayed within what the "
        "data allows" in claims
    )
    strengths = (out / "strengths.md").read_text()
    assert "| 40.0 +- 0.0 (2) Q overestimated (seed 1) | 40.0 (1) Q bounded | - |" in strengths


def test_the_sweeps_leave_the_divergence_guard_at_its_default():
    """data_q_max reads a tenth of the recorded q_bound as max|r| / (1 - discount): true only
    for the default bound, so no committed sweep may set one."""
    import tomllib

    def keys(node):
        if isinstance(node, dict):
            for k, v in node.items():
                yield k
                yield from keys(v)
        elif isinstance(node, list):
            for v in node:
                yield from keys(v)

    sweeps = sorted((Path(__file__).resolve().parents[1] / "configs" / "sweeps").glob("*.toml"))
    assert len(sweeps) >= 3
    for path in sweeps:
        assert "q_bound" not in set(keys(tomllib.loads(path.read_text()))), path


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


def _choice(path, chosen, scores):
    """A choose.json with these online scores per (policy, strength)."""
    path.mkdir(parents=True)
    pols = [
        {"policy": p, "strength": s, "online_score": v, "fqe_value": 0.0}
        for (p, s), v in scores.items()
    ]
    record = {
        "checkpoint_step": 300000,
        "seeds": [0],
        "policies": pols,
        "chosen": {"policy": chosen[0], "strength": chosen[1]},
        "rank_correlation_fqe_vs_online": 0.5,
    }
    (path / "choose.json").write_text(json.dumps(record))


def test_choose_tally_sets_each_choice_beside_the_online_best_and_the_fixed_rules(tmp_path):
    from mcep.experiments.choose_tally import tally_rows, write_tally

    folder = tmp_path / "choose" / "table1-v5"
    scores = {("target", 2.5): 40.0, ("evaluation", 10.0): 50.0, ("evaluation", 30.0): 60.0}
    _choice(folder / "td3bc-mcep" / "a", ("evaluation", 10.0), scores)
    scores = {("target", 2.5): 70.0, ("evaluation", 10.0): 55.0, ("evaluation", 30.0): 65.0}
    _choice(folder / "td3bc-mcep" / "b", ("target", 2.5), scores)
    rows = tally_rows(folder)
    assert [(r["chosen_score"], r["best_score"], r["paper_score"]) for r in rows] == [
        (50.0, 60.0, 50.0),
        (70.0, 70.0, 55.0),
    ]
    text = write_tally(folder, "results/choose/table1-v5").read_text()
    # regrets: choose 10 and 0 (mean 5, one hit); paper's alpha^e 10: 10 and 15 (12.5, none);
    # target: 20 and 0 (10, one hit)
    assert "| mcep choose (FQE) | 2 | 1 | 5.00 |" in text
    assert "| always the paper's strength | 2 | 0 | 12.50 |" in text
    assert "| always the target | 2 | 1 | 10.00 |" in text
    assert "left out" not in text
    # a job whose choice cannot be made any more is named with its reason, and not counted
    gone = folder / "td3bc-mcep" / "c"
    gone.mkdir()
    (gone / "choose.json.missing").write_text("its final checkpoint\nwas lost\n")
    text = write_tally(folder, "results/choose/table1-v5").read_text()
    assert "- td3bc-mcep c: its final checkpoint was lost" in text
    assert "| mcep choose (FQE) | 2 | 1 | 5.00 |" in text
    assert (
        "| td3bc-mcep | a | 300000 | evaluation 10 | 50.0 | evaluation 30 | 60.0 | 10.0 |" in text
    )


def _row(step, seed, policy, strength, score, ret, name="alpha"):
    return {"step": step, "seed": seed, "policy": policy, "strength": strength,
            "strength_name": name, "normalized_score": score, "return_mean": ret}  # fmt: skip


def _write_job(job, config, rows):
    """A job folder as the finish scripts copy it, with hand-made rows."""
    job.mkdir(parents=True)
    (job / "config.json").write_text(json.dumps(config))
    (job / "run.json").write_text("{}")
    (job / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    return job


def _job(root, name, algo, kind, rows):
    return _write_job(root / name, {"algo": algo, "dataset": f"data/humanoid-{kind}-v5.hdf5"}, rows)


def test_humanoid_comparison_cells_and_the_papers_finding(tmp_path):
    from mcep.experiments.humanoid import write_comparison

    root = tmp_path / "humanoid-v5"
    for seed, (t, e) in enumerate([(30.0, 50.0), (40.0, 70.0)]):
        rows = [
            _row(10, seed, "target", 0.5, 0.0, 0.0),
            _row(10, seed, "evaluation", 3.0, 0.0, 0.0),
        ]
        rows += [
            _row(20, seed, "target", 0.5, t, 10 * t),
            _row(20, seed, "evaluation", 3.0, e, 10 * e),
        ]
        _job(root, f"mcep{seed}", "td3bc-mcep", "medium", rows)
        _job(root, f"td3bc{seed}", "td3bc", "medium", [_row(20, seed, "target", 1.0, 45.0, 450.0)])
        crr = [_row(20, seed, "target", 1.0, 20.0 + seed, 200.0, "beta")]
        job = _job(root, f"crr{seed}", "crr", "medium", crr)
        (root / "inference").mkdir(exist_ok=True)
        rec = {"seed": seed, "policy": "target", "strength": 1.0, "normalized_score": 80.0,
               "return_mean": 800.0, "selection": {"method": "argmax"}}  # fmt: skip
        none = {**rec, "normalized_score": 1.0, "selection": {"method": "none"}}
        lines = [json.dumps(none), json.dumps(rec)]
        (root / "inference" / f"{job.name}.jsonl").write_text("\n".join(lines) + "\n")
    write_comparison(root)
    text = (root / "comparison.md").read_text()
    line = next(ln for ln in text.splitlines() if ln.startswith("| humanoid-medium-v5 | -"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    # 10%-BC, TD3BC, CRR, CRR-Argmax, IQL, TD3BC-MCEP target, TD3BC-MCEP
    assert cells[1:] == ["-", "45.0 +- 0.0 (2)", "20.5 +- 0.5 (2)", "80.0 +- 0.0 (2)", "-",
                         "35.0 +- 5.0 (2)", "60.0 +- 10.0 (2)"]  # fmt: skip
    assert "| humanoid-medium-v5 | - | 450 +- 0 (2) |" in text  # returns table
    # CRR-Argmax (80) beats TD3BC-MCEP (60 +- 10): the paper's finding is not supported here
    assert "humanoid-medium-v5 (last evaluation;" in text
    assert "not supported (CRR-Argmax is highest); not run yet: 10%-BC, IQL." in text
    assert "- humanoid-medium-expert-v5: not run yet (no verdict)." in text
    assert "| medium | - | alpha 1 | beta 1 | beta 1 | - | alpha 0.5 | alpha 3 |" in text
    assert (root / "curves.png").is_file()


def test_humanoid_settings_name_what_each_job_ran(tmp_path):
    from mcep.experiments.humanoid import load_jobs, load_settings, settings_table

    root = tmp_path / "humanoid-v5"
    bc = {"algo": "bc-10", "dataset": "data/humanoid-medium-v5.hdf5", "top_fraction": 0.1,
          "actor_lr": 0.001, "normalize_states": True}  # fmt: skip
    _write_job(root / "bc0", bc, [_row(20, 0, "target", 0.0, 5.0, 50.0, "none")])
    iql = {"algo": "iql", "dataset": "data/humanoid-medium-expert-v5.hdf5", "expectile": 0.7,
           "normalize_states": True}  # fmt: skip
    _write_job(root / "iql0", iql, [_row(20, 0, "target", 10.0, 5.0, 50.0, "beta")])
    # a second seed run on raw states: both settings are shown
    _write_job(root / "iql1", {**iql, "normalize_states": False},
               [_row(20, 1, "target", 10.0, 5.0, 50.0, "beta")])  # fmt: skip
    crr = {"algo": "crr", "dataset": "data/humanoid-medium-v5.hdf5"}  # raw states, the default
    _write_job(root / "crr0", crr, [_row(20, 0, "target", 1.0, 5.0, 50.0, "beta")])
    text = settings_table(load_jobs(root), load_settings(root))
    assert "| medium | top 10%, actor lr 0.001 | - | beta 1 | beta 1 | - | - | - |" in text
    assert (
        "| medium-expert | - | - | - | - | beta 10, expectile 0.7, standardised states / "
        "expectile 0.7 | - | - |" in text
    )


def test_humanoid_state_check_sets_raw_beside_standardised_iql(tmp_path):
    from mcep.experiments.humanoid import write_comparison

    root = tmp_path / "humanoid-v5"
    iql = {"algo": "iql", "dataset": "data/humanoid-medium-v5.hdf5", "expectile": 0.6,
           "beta_target": 1.0, "steps": 300}  # fmt: skip
    raw = [_row(10, 0, "target", 1.0, 3.0, 300.0, "beta"), {"step": 15, "seed": 0}]
    _write_job(root / "checks" / "iql-states" / "raw", {**iql, "seeds": [0]}, raw)
    norm = [_row(10, 0, "target", 1.0, 9.0, 900.0, "beta"), _row(20, 0, "target", 1.0, 12.5,
            1250.0, "beta")]  # fmt: skip
    _write_job(root / "iql-norm0", {**iql, "seeds": [0], "normalize_states": True}, norm)
    other = [_row(10, 1, "target", 1.0, 50.0, 5000.0, "beta")]  # another seed: not compared
    _write_job(root / "iql-norm1", {**iql, "seeds": [1], "normalize_states": True}, other)
    written = write_comparison(root)
    page = root / "checks" / "iql-raw-states.md"
    assert page in written
    text = page.read_text()
    assert "| update | (1) raw states | (2) standardised states, the comparison's job |" in text
    assert "| 10 | 300 (3.0) | 900 (9.0) |" in text
    assert "| 20 |  | 1250 (12.5) |" in text
    assert "5000" not in text
    assert (
        "(1) `humanoid-v5/checks/iql-states/raw`: humanoid-medium-v5, seed 0, expectile 0.6, "
        "beta 1, 300 updates asked, last logged update 15" in text
    )
    # the same page for CRR (no expectile), from its own folder
    crr = {"algo": "crr", "dataset": "data/humanoid-medium-v5.hdf5", "beta_target": 1.0,
           "steps": 30, "seeds": [0]}  # fmt: skip
    _write_job(root / "checks" / "crr-states" / "raw", crr, [_row(10, 0, "target", 1.0, -1.0,
               60.0, "beta")])  # fmt: skip
    # a later check: bounded actions (run.json), Acme's head, standardised states, beta 1e6
    later = {**crr, "policy_head": "acme", "normalize_states": True, "beta_target": 1e6}
    head = {"step": 10, "seed": 0, "actor_loss": 2.0, "head_mean_abs": 11.56, "head_std": 48.7}
    _write_job(root / "checks" / "crr-states" / "x", later, [_row(10, 0, "target", 1e6,
                     -0.5, 70.0, "beta"), head])  # fmt: skip
    (root / "checks" / "crr-states" / "x" / "run.json").write_text('{"action_bound": 0.4}')
    crr_page = root / "checks" / "crr-raw-states.md"
    assert crr_page in write_comparison(root)
    crr_text = crr_page.read_text()
    assert crr_text.startswith("# CRR on Humanoid-v5: states, policy head and action bound")
    assert (
        "| update | (1) raw states, clipped head, actions in [-1, 1] | (2) standardised states, "
        "acme head, actions in +-0.4, beta 1e+06 |" in crr_text
    )
    assert "| 10 | 60 (-1.0) | 70 (-0.5) |" in crr_text and "900" not in crr_text
    # the head's scale, for the run that logs it only
    assert "| update | (2) standardised states, acme head, actions in +-0.4, beta 1e+06 |\n" in (
        crr_text
    )
    assert "| 10 | 11.6 / 48.7 |" in crr_text
    assert "seed 0, beta 1, 30 updates asked, last logged update 10" in crr_text
    # no check committed: no page
    (root / "checks" / "iql-states" / "raw" / "config.json").unlink()
    assert page not in write_comparison(root)


def test_humanoid_finding_is_provisional_until_every_method_has_run(tmp_path):
    from mcep.experiments.humanoid import COLUMNS, comparison_table, finding, load_jobs

    root = tmp_path / "humanoid-v5"
    mcep = [_row(20, 0, "target", 0.5, 30.0, 300.0), _row(20, 0, "evaluation", 3.0, 60.0, 600.0)]
    _job(root, "mcep0", "td3bc-mcep", "medium", mcep)
    _job(root, "td3bc0", "td3bc", "medium", [_row(20, 0, "target", 1.0, 45.0, 450.0)])
    # one seed: its return alone, as in the normalised tables, and no standard error
    returns = comparison_table(load_jobs(root), "last", "return_mean")
    assert "| humanoid-medium-v5 | - | 450 (1) | - | - | - | 300 (1) | 600 (1) |" in returns
    text = finding(load_jobs(root))
    # TD3BC-MCEP (60) is highest of what ran, but three methods are still to come
    assert (
        "supported so far (by 15.0 points over TD3BC); not run yet: 10%-BC, CRR, CRR-Argmax, IQL."
        in text
    )
    algos = {algo for label, (algo, _) in COLUMNS.items() if label not in ("TD3BC", "TD3BC-MCEP")}
    for algo in sorted(algos):
        rows = [_row(20, 0, "target", 1.0, 10.0, 100.0, "beta")]
        _job(root, f"{algo}0", algo, "medium", rows)
    (root / "inference").mkdir()
    rec = {"seed": 0, "policy": "target", "strength": 1.0, "normalized_score": 20.0,
           "return_mean": 200.0, "selection": {"method": "argmax"}}  # fmt: skip
    (root / "inference" / "crr0.jsonl").write_text(json.dumps(rec) + "\n")
    text = finding(load_jobs(root))
    assert "TD3BC-MCEP 60.0 from one seed): supported (by 15.0 points over TD3BC)." in text
    assert "hardly separates" not in text


def test_humanoid_finding_says_when_every_method_is_at_the_experts_level(tmp_path):
    from mcep.experiments.humanoid import finding, load_jobs

    root = tmp_path / "humanoid-v5"
    for seed, (e, b) in enumerate([(101.7, 101.4), (101.7, 101.6)]):
        mcep = [_row(20, seed, "target", 0.5, 99.0, 990.0),
                _row(20, seed, "evaluation", 3.0, e, 10 * e)]  # fmt: skip
        _job(root, f"mcep{seed}", "td3bc-mcep", "medium-expert", mcep)
        rows = [_row(20, seed, "target", 2.0, b, 10 * b)]
        _job(root, f"td3bc{seed}", "td3bc", "medium-expert", rows)
    text = finding(load_jobs(root))
    assert (
        "TD3BC 101.5 +- 0.1, TD3BC-MCEP 101.7 +- 0.0): supported so far (by 0.2 points over "
        "TD3BC); every method scores 101.5 or more, near our expert SAC policy (100), so this "
        "dataset hardly separates them; not run yet:" in text
    )


def test_humanoid_comparison_names_diverged_seeds(tmp_path):
    from mcep.experiments.humanoid import finding, load_jobs, write_comparison

    root = tmp_path / "humanoid-v5"
    stop = {"step": 15, "seed": 1, "event": "diverged", "reason": "|q_mean| 9e+03 too big"}
    healthy = [_row(20, 0, "target", 0.5, 30.0, 300.0), _row(20, 0, "evaluation", 3.0, 60.0, 600.0)]
    early = [_row(10, 1, "target", 0.5, 5.0, 50.0), _row(10, 1, "evaluation", 3.0, 7.0, 70.0)]
    _job(root, "mcep0", "td3bc-mcep", "medium", healthy)
    _job(root, "mcep1", "td3bc-mcep", "medium", [*early, stop])
    _job(root, "td3bc0", "td3bc", "medium", [_row(20, 0, "target", 1.0, 45.0, 450.0)])
    _job(root, "replay1", "td3bc-mcep", "medium-replay", [*early, stop])
    write_comparison(root)
    text = (root / "comparison.md").read_text()
    # a partly diverged cell: the healthy seed's score and the count; a wholly diverged one says so
    assert "| humanoid-medium-v5 | - | 45.0 (1) | - | - | - | 30.0 (1); diverged (1) | " in text
    assert "| humanoid-medium-replay-v5 | - | - | - | - | - | diverged (1) | diverged (1) |" in text
    assert (
        "- humanoid-medium-v5, TD3BC-MCEP: 1 of 2 seeds diverged: seed 1 at update 15 "
        "(|q_mean| 9e+03 too big)." in text
    )
    assert "- humanoid-medium-replay-v5, TD3BC-MCEP: 1 of 1 seeds diverged: seed 1" in text
    assert "TD3BC-MCEP 60.0 from one seed (1 of 2 seeds diverged)): supported so far" in text
    assert "diverged: TD3BC-MCEP on 1 of 1 seeds (left out of every mean)." in text
    # the budget counts healthy seeds only: their last update (20, not the stopped 10)
    assert (
        "last evaluation at update 20 (the paper: 1M); seeds per cell: 1 (the paper: 5), " in text
    )
    assert "and 2 diverged seeds left out;" in text
    # TD3BC-MCEP lost on every seed of a dataset: the finding fails there, it is not "not run"
    (root / "mcep0").rename(tmp_path / "aside")
    assert "- humanoid-medium-v5: not supported (TD3BC-MCEP diverged on every seed, 1 of 1)." in (
        finding(load_jobs(root))
    )
    (root / "td3bc0").rename(tmp_path / "aside-td3bc")  # nothing else ran: still not supported
    assert "- humanoid-medium-v5: not supported (TD3BC-MCEP diverged" in finding(load_jobs(root))


def test_humanoid_comparison_cautions_about_jobs_without_an_action_bound(tmp_path):
    from mcep.experiments.humanoid import write_comparison

    root = tmp_path / "humanoid-v5"
    for seed in (0, 1):
        _job(root, f"td3bc{seed}", "td3bc", "medium", [_row(20, seed, "target", 1.0, 45.0, 450.0)])
    (root / "td3bc1" / "run.json").write_text(json.dumps({"action_bound": 0.4}))
    write_comparison(root)
    assert (
        "**Caution: 1 of these jobs ran with every policy acting in [-1, 1]**"
        in (root / "comparison.md").read_text()
    )
    (root / "td3bc0" / "run.json").write_text(json.dumps({"action_bound": 0.4}))
    write_comparison(root)
    assert "Caution" not in (root / "comparison.md").read_text()


def test_humanoid_datasets_beside_the_papers(tmp_path):
    from mcep.experiments.humanoid import write_dataset_table

    card = {"episodes": 1200, "transitions": 1000000, "return_mean": 1900.04,
            "normalized_return": 31.25, "ref_min_score": 120.0,
            "ref_max_score": 5400.0, "policy_return": 1500.0}  # fmt: skip
    (tmp_path / "humanoid-medium-v5.json").write_text(json.dumps(card))
    (path,) = write_dataset_table(tmp_path)
    text = path.read_text()
    assert "| medium | 1200 | 1000000 | 1900.0 | 31.2 | 1500.0 | 2488 | 1000000 | 1972.8 |" in text
    assert "| medium-replay | - | - | - | - | - | 3008 | 502000 | 830.2 |" in text


def test_progress_counts_committed_jobs_and_their_follow_ups(tmp_path):
    from mcep.experiments.progress import write_progress

    sweeps = tmp_path / "configs" / "sweeps"
    sweeps.mkdir(parents=True)
    (sweeps / "table1-v5-awac.toml").write_text(
        'out = "runs/table1-v5/awac-mcep"\n[train]\nalgo = "awac-mcep"\nsteps = 20\n'
        'lambda_eval = [0.6]\n[grid]\ndataset = ["data/hopper-medium-v5.hdf5"]\n'
        "seeds = [[0], [1], [2], [3]]\n"
    )
    results = tmp_path / "results"
    fam = results / "table1-v5" / "awac-mcep"
    for seed in (0, 1):  # finished; only seed 0 has both follow-ups
        rows = [_row(10, seed, "target", 1.0, 5.0, 50.0), _row(20, seed, "target", 1.0, 6.0, 60.0)]
        _write_job(fam / f"dataset=hopper-medium-v5__seeds={seed}", {}, rows)
    inference = results / "table1-v5" / "inference"
    inference.mkdir()
    (inference / "hopper-medium-v5__awac-mcep__seeds=0.jsonl").write_text("{}\n")
    for seed in (0, 1):
        choose = (
            results
            / "choose"
            / "table1-v5"
            / "awac-mcep"
            / f"dataset=hopper-medium-v5__seeds={seed}"
        )
        choose.mkdir(parents=True)
        (choose / "choose.json").write_text("{}")
    diverged = [_row(10, 2, "target", 1.0, 5.0, 50.0), {"step": 12, "seed": 2, "event": "diverged"}]
    _write_job(fam / "dataset=hopper-medium-v5__seeds=2", {}, diverged)

    text = write_progress(results, sweeps).read_text()
    row = "| issue 10, protocol 2: AWAC-MCEP, three evaluation strengths | 4 | 2 | 1 | 1 | 1 of 2 |"
    assert row in text
    assert "table1-v5-td3bc.toml" not in text  # sweep files that are not there are left out
    waiting = text.split("## Jobs not committed yet")[1]
    assert "`dataset=hopper-medium-v5__seeds=3`" in waiting
    assert "seeds=0`" not in waiting and "seeds=2`" not in waiting
    gaps = text.split("## Finished jobs whose follow-ups are missing")[1].split("##")[0]
    missing = "table1-v5/inference/hopper-medium-v5__awac-mcep__seeds=1.jsonl"
    assert gaps.strip() == f"- `dataset=hopper-medium-v5__seeds=1`: `{missing}`: not run yet"
    (results / (missing + ".missing")).write_text("its run directory was lost\n")
    text = write_progress(results, sweeps).read_text()
    assert f"`{missing}`: its run directory was lost" in text


def test_gain_verdict_needs_the_interval_inside_the_small_band():
    from mcep.experiments.table1 import gain_verdict

    assert gain_verdict(1.4, 0.1, 3) == "adds little"  # 1.2 .. 1.6
    assert gain_verdict(-3.6, 15.3, 3) == "within noise"  # small mean, spread too wide to say
    assert gain_verdict(4.7, 0.3, 3) == "helps"  # 4.1 .. 5.3: beyond 5 points, above 0
    assert gain_verdict(-6.0, 0.5, 3) == "hurts"
    assert gain_verdict(2.0, 0.0, 1) == "adds little on one seed, no error bar"
    assert gain_verdict(-8.0, 0.0, 1) == "hurts on one seed, no error bar"


def selection_record(seed, policy, strength, method, score):
    """One protocol-3 record as `mcep evaluate --json` writes it (the fields claim (iv) reads)."""
    return {"seed": seed, "policy": policy, "strength": strength, "normalized_score": score,
            "selection": {"method": method}}  # fmt: skip


def write_inference(folder, family, seed, recs, dataset="hopper-medium-v5"):
    path = folder / f"{dataset}__{family}__seeds={seed}.jsonl"
    path.write_text("\n".join(json.dumps(r) for r in recs) + "\n")


def test_selection_claim_keeps_families_apart_and_pairs_seeds(tmp_path):
    from mcep.experiments.table1 import inference_table, load_inference, selection_claim

    inference = tmp_path / "inference"
    inference.mkdir()

    for seed in (0, 1):
        td3 = [
            selection_record(seed, "target", 2.5, "none", 40.0 + seed),
            selection_record(seed, "target", 2.5, "argmax", 50.0 + seed),
        ]
        td3 += [
            selection_record(seed, "evaluation", 10.0, "none", 60.0 + seed),
            selection_record(seed, "evaluation", 1.0, "none", 1.0),
        ]
        awac = [
            selection_record(seed, "target", 1.0, "none", 30.0),
            selection_record(seed, "target", 1.0, "softmax", 31.0 + 2 * seed),
        ]
        awac += [
            selection_record(seed, "evaluation", 0.6, "none", 32.0),
            selection_record(seed, "evaluation", 1.0, "none", 99.0),
        ]
        for family, recs in (("td3bc-mcep", td3), ("awac-mcep", awac)):
            write_inference(inference, family, seed, recs)
    records = load_inference(tmp_path)
    lines = selection_claim(records)
    # TD3BC: argmax on the target +10 on both seeds (helps); MCEP +20 beats it
    assert (
        "- td3bc-mcep hopper-medium-v5 target 2.5 + argmax: +10.0 +- 0.0 points over 2 seeds "
        "(helps)" in lines
    )
    assert any(
        "td3bc-mcep hopper-medium-v5: MCEP (evaluation 10) - target = +20.0" in x
        and "MCEP gains more" in x
        for x in lines
    )
    # AWAC: softmax on the target +1 / +3: mean +2 +- 1 (adds little); MCEP +2 does not beat it
    assert (
        "- awac-mcep hopper-medium-v5 target 1 + softmax: +2.0 +- 1.0 points over 2 seeds "
        "(adds little)" in lines
    )
    assert any("awac-mcep hopper-medium-v5" in x and "does as well or better" in x for x in lines)
    assert lines[-1].startswith(
        "- verdict: selection adds little (mean +- 2 standard errors within 5 points either way) "
        "in 1 of 2 cases"
    )
    assert "in 1 of 2 dataset(s)" in lines[-1]
    # "evaluation 1" of the two families stays in two rows (1.0 and 99.0, not their mix)
    table = inference_table(records)
    assert "| hopper-medium-v5 | td3bc-mcep | evaluation 1 | 1.0 +- 0.0 (2) |" in table
    assert "| hopper-medium-v5 | awac-mcep | evaluation 1 | 99.0 +- 0.0 (2) |" in table


def test_two_losses_are_not_counted_as_mcep_gaining_more(tmp_path):
    """MCEP -4 against the target and softmax on the target -14: MCEP loses less, and the
    verdict does not count it among the datasets where MCEP gains more."""
    from mcep.experiments.table1 import load_inference, selection_claim

    inference = tmp_path / "inference"
    inference.mkdir()
    for seed in (0, 1):
        recs = [
            selection_record(seed, "target", 1.0, "none", 50.0),
            selection_record(seed, "target", 1.0, "softmax", 36.0 + seed),
            selection_record(seed, "evaluation", 0.6, "none", 46.0 + seed),
        ]
        write_inference(inference, "awac-mcep", seed, recs)
    lines = selection_claim(load_inference(tmp_path))
    assert (
        "- awac-mcep hopper-medium-v5: MCEP (evaluation 0.6) - target = -3.5; "
        "target + softmax - target = -13.5: neither gains; MCEP loses less" in lines
    )
    assert "in 0 of 1 dataset(s)" in lines[-1]


def test_committed_tables_and_figures_are_what_the_raw_files_give(tmp_path):
    """`make results` on the committed raw files writes the committed bytes: no table or figure
    under results/ is stale or edited by hand (else: run `make results` and commit). Figures
    are compared byte for byte under the matplotlib that drew them (mcep.results), the tables
    always."""
    from pathlib import Path

    from mcep.results import regenerate

    repo = Path(__file__).resolve().parents[1]
    shutil.copytree(repo / "results", tmp_path / "results")
    shutil.copytree(repo / "configs" / "sweeps", tmp_path / "configs" / "sweeps")
    shutil.copy(repo / "README.md", tmp_path / "README.md")  # its block of verdicts
    import matplotlib

    from mcep.results import FIGURES_MATPLOTLIB

    written = regenerate(tmp_path / "results")
    assert len(written) > 20  # every family of results was found
    same_drawing = matplotlib.__version__ == FIGURES_MATPLOTLIB
    stale = [
        str(p.relative_to(tmp_path))
        for p in written
        if not (repo / p.relative_to(tmp_path)).is_file()
        or (
            (same_drawing or p.suffix != ".png")
            and p.read_bytes() != (repo / p.relative_to(tmp_path)).read_bytes()
        )
    ]
    assert not stale, f"stale against their raw files (run `make results`): {stale}"


def test_plain_td3bc_at_the_target_alpha_comes_from_the_mcep_job(tmp_path):
    """Protocol 4's alpha-2.5 column is the TD3BC-MCEP job's own target policy and critic
    (plain TD3BC at 2.5, bitwise), seeds 0 and 1 only; a committed plain job would win."""
    from mcep.experiments.table1 import load_family, strength_table, with_mcep_target

    root = tmp_path / "table1-v5"
    rows = []
    for seed, score in ((0, 30.0), (1, 40.0), (2, 99.0)):
        rows += [
            {"step": 20, "seed": seed, "critic_loss": 1.0, "q_mean": 5.0, "eval_actor_loss": [0.0]},
            _row(20, seed, "target", 2.5, score, 0.0),
            _row(20, seed, "evaluation", 10.0, 77.0, 0.0),
        ]
    ds = "data/hopper-medium-replay-v5.hdf5"
    _write_job(root / "td3bc-mcep" / "j", {"algo": "td3bc-mcep", "dataset": ds}, rows)
    mcep = load_family(root, "td3bc-mcep")
    plain = with_mcep_target({}, mcep)
    got = plain[("hopper-medium-replay-v5", 2.5)]
    assert {r["seed"] for r in got} == {0, 1}
    assert all(r.get("policy") in (None, "target") and "eval_actor_loss" not in r for r in got)
    line = next(ln for ln in strength_table({"td3bc-mcep": mcep, "td3bc": plain}).splitlines()
                if ln.startswith("| hopper-medium-replay-v5 |"))  # fmt: skip
    assert line.endswith("| 35.0 +- 5.0 (2) Q bounded | - | - | - |")
    own = {("hopper-medium-replay-v5", 2.5): [_row(20, 0, "target", 2.5, 1.0, 0.0)]}
    assert with_mcep_target(own, mcep) == own  # a plain job of its own is kept
    assert ("walker2d-medium-replay-v5", 2.5) not in plain  # no MCEP job there yet


def test_jobs_on_a_remade_dataset_are_named(tmp_path):
    """A job whose run.json read a dataset copy with other statistics than its card (remade on
    another CPU kind) is named with both; one that read the card's copy is not."""
    from mcep.experiments.table1 import remade_datasets, remade_note

    cards = tmp_path / "datasets"
    cards.mkdir()
    card = {"episodes": 2003, "return_mean": 1435.1717, "transitions": 1000000}
    (cards / "hopper-medium-v5.json").write_text(json.dumps(card))
    root = tmp_path / "table1-v5"
    for fam, job, episodes, mean in (
        ("td3bc-mcep", "dataset=hopper-medium-v5__seeds=0", 2003, 1435.17173),
        ("awac-mcep", "dataset=hopper-medium-v5__seeds=0", 2005, 1426.4991),
        ("awac-mcep", "dataset=hopper-medium-v5__seeds=1", 2005, 1426.4991),
    ):
        d = root / fam / job
        d.mkdir(parents=True)
        (d / "config.json").write_text(json.dumps({"dataset": "data/hopper-medium-v5.hdf5"}))
        facts = {"dataset": {"episodes": episodes, "return_mean": mean}}
        (d / "run.json").write_text(json.dumps(facts))
    remade = remade_datasets(root, cards)
    assert remade == {
        "hopper-medium-v5": {
            "card": (2003, 1435.2),
            "jobs": {
                (2005, 1426.5): [
                    "awac-mcep/dataset=hopper-medium-v5__seeds=0",
                    "awac-mcep/dataset=hopper-medium-v5__seeds=1",
                ]
            },
        }
    }
    note = remade_note(remade)
    assert "card 2003 episodes, mean return 1435.2; this copy 2005 episodes, 1426.5" in note
    assert "td3bc-mcep" not in note
    assert remade_note({}) == ""
    # one folder deep (the Humanoid comparison's jobs), with a 10%-BC job that records only the
    # episodes it filtered from: it joins the copy with that count; all of a dataset's jobs on
    # one copy are counted, not named
    flat = tmp_path / "humanoid-v5"
    for job, facts in (
        ("td3bc0", {"episodes": 2005, "return_mean": 1426.4991}),
        ("bc0", {"episodes": 201, "episodes_before_filter": 2005, "return_mean": 3000.0}),
    ):
        (flat / job).mkdir(parents=True)
        (flat / job / "config.json").write_text(
            json.dumps({"dataset": "data/hopper-medium-v5.hdf5"})
        )
        (flat / job / "run.json").write_text(json.dumps({"dataset": facts}))
    remade = remade_datasets(flat, cards, "*/run.json")
    assert remade["hopper-medium-v5"]["jobs"] == {(2005, 1426.5): ["td3bc0"], (2005, None): ["bc0"]}
    assert remade_note(remade).endswith("this copy 2005 episodes, 1426.5: bc0, td3bc0")
    every = remade_note(remade, {"hopper-medium-v5": 2})
    assert every.endswith("this copy 2005 episodes, 1426.5: every job on it (2)")
    # a 10%-BC job on the card's copy is not named
    (flat / "td3bc0" / "run.json").unlink()
    facts = {"dataset": {"episodes": 201, "episodes_before_filter": 2003, "return_mean": 9.0}}
    (flat / "bc0" / "run.json").write_text(json.dumps(facts))
    assert remade_datasets(flat, cards, "*/run.json") == {}


def test_a_cell_whose_seeds_read_different_dataset_copies_is_marked(tmp_path):
    """Seeds on two copies of a dataset (one remade on another CPU kind) are pooled in a cell,
    so the cell is marked and the note says why; seeds on one copy are not marked."""
    from mcep.experiments.table1 import write_all

    root = tmp_path / "table1-v5"
    for seed, episodes in ((0, 1619), (1, 1619), (2, 1186)):
        rows = [_row(20, seed, "target", 2.5, 10.0 + seed, 0.0)]
        rows += [_row(20, seed, "evaluation", a, 20.0 + seed, 0.0) for a in (1, 2.5, 10, 30, 100)]
        job = _write_job(
            root / "td3bc-mcep" / f"dataset=hopper-medium-replay-v5__seeds={seed}",
            {"algo": "td3bc-mcep", "dataset": "data/hopper-medium-replay-v5.hdf5"},
            rows,
        )
        facts = {"dataset": {"episodes": episodes, "return_mean": 300.0 + episodes / 10}}
        (job / "run.json").write_text(json.dumps(facts))
    for seed in (0, 1):  # both seeds of walker2d on one copy
        rows = [_row(20, seed, "target", 2.5, 5.0, 0.0), _row(20, seed, "evaluation", 10, 6.0, 0.0)]
        job = _write_job(
            root / "td3bc-mcep" / f"dataset=walker2d-medium-replay-v5__seeds={seed}",
            {"algo": "td3bc-mcep", "dataset": "data/walker2d-medium-replay-v5.hdf5"},
            rows,
        )
        (job / "run.json").write_text(json.dumps({"dataset": {"episodes": 9, "return_mean": 1.0}}))
    write_all(root)
    table = (root / "table1.md").read_text()
    hop = next(ln for ln in table.splitlines() if ln.startswith("| hopper-medium-replay-v5 "))
    assert hop.startswith("| hopper-medium-replay-v5 (2 copies) | 11.0 +- 0.6 (3) * | 21.0 +- ")
    walker = next(ln for ln in table.splitlines() if ln.startswith("| walker2d-medium-replay"))
    assert walker.startswith("| walker2d-medium-replay-v5 | 5.0 +- 0.0 (2) | 6.0 +- 0.0 (2) |")
    assert "*: the cell's seeds read different copies of the dataset" in table
    claims = (root / "claims.md").read_text()
    assert "- hopper-medium-replay-v5 * (TD3BC-MCEP, last score" in claims
    # without the seed on the remade copy, the cell reads one copy and is not marked
    (root / "td3bc-mcep" / "dataset=hopper-medium-replay-v5__seeds=2").rename(tmp_path / "gone")
    write_all(root)
    table = (root / "table1.md").read_text()
    assert "*: the cell's seeds" not in table and "(2) *" not in table and "copies)" not in table
    # a plain TD3BC job on another copy: its cell is one copy, but its row reads two
    rows = [{"step": 20, "seed": 0, "critic_loss": 1.0, "q_mean": 5.0}]
    job = _write_job(
        root / "td3bc" / "dataset=walker2d-medium-replay-v5__alpha_target=10__seeds=0",
        {"dataset": "data/walker2d-medium-replay-v5.hdf5", "alpha_target": 10.0},
        [*rows, _row(20, 0, "target", 10.0, 50.0, 0.0)],
    )
    (job / "run.json").write_text(json.dumps({"dataset": {"episodes": 8, "return_mean": 1.0}}))
    write_all(root)
    strengths = (root / "strengths.md").read_text()
    walker = next(ln for ln in strengths.splitlines() if ln.startswith("| walker2d-medium-r"))
    assert walker.startswith("| walker2d-medium-replay-v5 (2 copies) | 5.0 +- 0.0 (2) |")
    assert "| 50.0 (1) Q bounded |" in walker and "*" not in walker
    assert "*(N copies)* after a dataset" in strengths


def test_readme_block_carries_the_verdicts_of_the_claim_pages(tmp_path):
    from mcep.results import README_BEGIN, README_END, write_readme_summary

    root = tmp_path / "results"
    (root / "table1-v5").mkdir(parents=True)
    (root / "table1-v5" / "claims.md").write_text(
        "# claims\n\nBudget: last evaluation at update 30 (the paper: 1M).\n\n"
        "## (i) Evaluation beats target\n\n- td3bc-mcep hopper: +1.0: supported\n"
        "- verdict (td3bc-mcep): supported on 1 of 1\n- verdict (awac-mcep): not supported\n\n"
        "## (ii) Strengths\n\n- verdict: an interior alpha^e is best on 0 of 1 dataset(s).\n"
    )
    (root / "humanoid-v5").mkdir()
    (root / "humanoid-v5" / "comparison.md").write_text(
        "# c\n\n## Settings\n\n- a settings row\n\n## The paper's finding: MCEP highest\n\n"
        "- humanoid-medium-v5 (last evaluation; IQL 43.3): not supported (IQL is highest).\n\n"
        "Cells: mean.\n\nBudget: 10 episodes per evaluation.\n"
    )
    readme = tmp_path / "README.md"
    readme.write_text(f"# mcep\n\nintro\n\n{README_BEGIN}\nold text\n{README_END}\n\n## Commands\n")
    assert write_readme_summary(readme, root) == readme
    text = readme.read_text()
    assert text.startswith(f"# mcep\n\nintro\n\n{README_BEGIN}\n### What our runs show so far\n")
    assert text.endswith(f"\n{README_END}\n\n## Commands\n") and "old text" not in text
    assert "budget: last evaluation at update 30 (the paper: 1M))" in text
    assert (
        "- (i) Evaluation beats target: verdict (td3bc-mcep): supported on 1 of 1; "
        "verdict (awac-mcep): not supported.\n"
        "- (ii) Strengths: verdict: an interior alpha^e is best on 0 of 1 dataset(s).\n" in text
    )
    assert "hopper: +1.0" not in text and "a settings row" not in text
    assert "**The paper's finding: MCEP highest, on our Humanoid-v5 datasets**" in text
    assert "budget: 10 episodes per evaluation)" in text
    assert (
        "\n- humanoid-medium-v5 (last evaluation; IQL 43.3): not supported (IQL is highest).\n"
        in text
    )
    write_readme_summary(readme, root)
    assert readme.read_text() == text  # a second run writes the same bytes
    plain = tmp_path / "other" / "README.md"
    plain.parent.mkdir()
    plain.write_text("# no block\n")
    assert write_readme_summary(plain, root) is None and plain.read_text() == "# no block\n"


def test_crr_page_tables_where_the_policy_acts_at_the_bound(tmp_path):
    from mcep.experiments.humanoid import write_comparison

    root = tmp_path / "humanoid-v5"
    crr = {"algo": "crr", "dataset": "data/humanoid-medium-v5.hdf5", "beta_target": 1.0,
           "steps": 30, "seeds": [0]}  # fmt: skip
    _write_job(root / "checks" / "crr-states" / "raw", crr,
               [_row(10, 0, "target", 1.0, -1.0, 60.0, "beta")])  # fmt: skip
    page = root / "checks" / "crr-raw-states.md"
    write_comparison(root)
    assert "acts at the action bound" not in page.read_text()  # no head check committed
    head = {
        "run": "runs/humanoid-v5/x", "step": 300000, "dataset": "data/humanoid-medium-v5.hdf5",
        "normalize_states": True, "states": 8192, "env_id": "Humanoid-v5",
        "action_names": ["abdomen_y", "abdomen_z", "right_hip_x"], "at_bound": "|a| >= 0.995 * 0.4",
        "data_at_bound": [0.0, 0.01, 0.0018], "states_with_a_data_dim_at_bound": 0.047,
        "policies": [
            {"seed": 0, "policy": "target", "strength": 1.0,
             "deployed_at_bound": [0.5, 0.9, 0.966], "sample_at_bound": [0.2, 0.3, 0.79],
             "states_with_a_deployed_dim_at_bound": 0.97},
            {"seed": 1, "policy": "target", "strength": 1.0, "deployed_at_bound": [0.0, 0.1, 0.4],
             "sample_at_bound": [0.0, 0.0, 0.1], "states_with_a_deployed_dim_at_bound": 0.45},
            {"seed": 2, "policy": "target", "strength": 1e6, "deployed_at_bound": [0.6, 0.9, 1.0],
             "sample_at_bound": [0.5, 0.8, 0.9], "states_with_a_deployed_dim_at_bound": 1.0},
        ],
    }  # fmt: skip
    (root / "checks" / "crr-head").mkdir(parents=True)
    (root / "checks" / "crr-head" / "x.json").write_text(json.dumps(head))
    write_comparison(root)
    text = page.read_text()
    assert "## Where the policy acts at the action bound" in text
    assert "a fixed sample of 8192" in text and "(|a| >= 0.995 * 0.4)" in text
    # 0.5 is not more than half: only dims 1 and 2 are named, each with its three shares
    assert (
        "| humanoid-medium-v5 | standardised | 0 | target (beta 1) | 300000 | 97.0% | 4.7% | "
        "1 abdomen_z: 90.0% / 30.0% / 1.0%; 2 right_hip_x: 96.6% / 79.0% / 0.2% |" in text
    )
    assert (
        "| humanoid-medium-v5 | standardised | 1 | target (beta 1) | 300000 | 45.0% | 4.7% | none |"
        in text
    )
    assert "| 2 | target (beta 1e+06) | 300000 | 100.0% | 4.7% | 0 abdomen_y: 60.0% / 50.0%" in text
    assert (
        "Policies checked: 3; deploying some actuator at the bound on more than 50% of the "
        "states: 2; deploying every actuator there: 1. The data's actions are at the bound on at "
        "most 1.0% of the states in any actuator." in text
    )
