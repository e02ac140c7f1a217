"""`mcep sweep`: TOML grids, [resources], skip/resume/extend, claims, commands, report."""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import socket
import subprocess
import sys

import pytest

from mcep.errors import UserError
from mcep.sweep import Resources, load_resources, load_sweep, train_command


def write_spec(path, dataset, steps=20, grid="alpha_target = [2.5, 5.0]", extra="", resources=""):
    path.write_text(
        f"""
out = "{path.parent / "sweep"}"

[train]
algo = "td3bc-mcep"
dataset = "{dataset}"
env = "Hopper-v5"
steps = {steps}
eval_every = 10
log_every = 10
eval_episodes = 2
batch_size = 16
alpha_eval = [10.0]
progress = false
hidden = [8]
{extra}

[grid]
{grid}
{resources}
"""
    )
    return path


def test_jobs_names_and_order(tmp_path):
    spec = write_spec(
        tmp_path / "s.toml",
        "data/x.hdf5",
        grid="seeds = [[0], [1]]\nalpha_target = [2.5, 5.0]\npolicy_noise = [0.1, 0.2]",
    )
    out, jobs = load_sweep(spec)
    assert out == tmp_path / "sweep"
    assert len(jobs) == 8
    first, last = jobs[0], jobs[-1]
    assert first.name == "seeds=0__alpha_target=2.5__policy_noise=0.1"
    assert last.name == "seeds=1__alpha_target=5__policy_noise=0.2"
    p = last.config.params
    assert (last.config.run.seeds, p.alpha_target, p.policy_noise) == ((1,), 5.0, 0.2)
    # Fixed settings reach every job; tuples stay tuples.
    assert all(
        j.config.params.hidden == (8,) and j.config.params.alpha_eval == (10.0,) for j in jobs
    )
    assert all(j.config.run.out == str(out / j.name) for j in jobs)
    assert [j.index for j in jobs] == list(range(8))
    assert load_resources(spec) == Resources(cpus=1.0, gpus=0.0, max_retries=3)


@pytest.mark.parametrize(
    "grid, extra, message",
    [
        (
            "alpha_targt = [1.0]",
            "",
            "'alpha_targt' is not a setting of td3bc-mcep; did you mean 'alpha_target'",
        ),
        ("alpha_target = 2.5", "", "'alpha_target' must be a non-empty list"),
        ("alpha_target = [2.5, 2.5]", "", "lists a value twice"),
        ("alpha_target = [2.5]", "stepz = 3", "'stepz' is not a setting of td3bc-mcep"),
        ("lambda_eval = [[0.5]]", "", "'lambda_eval' is not a setting of td3bc-mcep"),
        ('algo = ["td3bc"]', "", "'alpha_eval' is not a setting of td3bc"),
        # values the command line's parser would refuse (a sweep's skip it)
        ('alpha_target = ["mild"]', "", "alpha_target = 'mild': expected a number"),
        ("alpha_target = [true]", "", "alpha_target = True: expected a number"),
        ("alpha_target = [2.5]", "keep_checkpoints = 2.5", "= 2.5: expected an integer"),
        ("alpha_target = [2.5]", "normalize_states = 1", "= 1: expected true or false"),
        (
            "alpha_target = [2.5]",
            'logger = ["tensorbord"]',
            "logger = ['tensorbord']: expected a list of one of 'tensorboard', 'wandb'",
        ),
    ],
)
def test_bad_sweep_files_give_one_line_errors(tmp_path, grid, extra, message):
    spec = write_spec(tmp_path / "s.toml", "data/x.hdf5", grid=grid, extra=extra)
    with pytest.raises(UserError) as err:
        load_sweep(spec)
    assert message in str(err.value) and str(spec) in str(err.value)
    assert "\n" not in str(err.value)


def test_missing_file(tmp_path):
    with pytest.raises(UserError, match="no such sweep file"):
        load_sweep(tmp_path / "missing.toml")


def test_resources(tmp_path):
    table = "[resources]\ncpus = 0.5\ngpus = 0.25\nmax_retries = 0"
    spec = write_spec(tmp_path / "s.toml", "data/x.hdf5", resources=table)
    assert load_resources(spec) == Resources(cpus=0.5, gpus=0.25, max_retries=0)
    assert len(load_sweep(spec)[1]) == 2  # the jobs do not change


@pytest.mark.parametrize(
    "table, message",
    [
        ("cpu = 1", "[resources]: unknown key(s) ['cpu']; expected cpus, gpus, max_retries"),
        ("cpus = -1", "cpus = -1; expected a number >= 0"),
        ("cpus = 0", "cpus = 0; a job needs some CPU"),
        ("gpus = 'one'", "gpus = 'one'; expected a number >= 0"),
        ("max_retries = 1.5", "max_retries = 1.5; expected a whole number >= 0"),
        ("max_retries = -2", "max_retries = -2; expected a whole number >= 0"),
    ],
)
def test_bad_resources_give_one_line_errors(tmp_path, table, message):
    spec = write_spec(tmp_path / "s.toml", "data/x.hdf5", resources="[resources]\n" + table)
    with pytest.raises(UserError) as err:
        load_resources(spec)
    assert message in str(err.value) and str(spec) in str(err.value)
    assert "\n" not in str(err.value)


def test_commands_parse_back_to_the_same_config(tmp_path):
    from mcep.config import parse_train

    spec = write_spec(tmp_path / "s.toml", "data/x.hdf5", grid="seeds = [[0, 1], [2]]")
    _, jobs = load_sweep(spec)
    for job in jobs:
        argv = shlex.split(train_command(job))
        assert argv[:3] == ["mcep", "train", "td3bc-mcep"]
        parsed = parse_train(argv[2], argv[3:])
        run = dataclasses.replace(job.config.run, progress=True)
        assert parsed == dataclasses.replace(job.config, run=run)


def run(capsys, *args):
    from mcep.cli import main

    code = main(["sweep", *map(str, args)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    return captured.out


def test_skip_resume_extend_claims_and_report(hopper_random, tmp_path, capsys):
    from mcep.train import train

    spec = write_spec(tmp_path / "s.toml", hopper_random)
    _, jobs = load_sweep(spec)

    # A live claim (this very process) keeps the job for its owner; a dead one is taken over.
    claim = tmp_path / "sweep" / jobs[1].name / ".claim"
    claim.parent.mkdir(parents=True)
    claim.write_text(json.dumps({"host": socket.gethostname(), "pid": os.getpid(), "since": "t"}))
    printed = run(capsys, spec)
    assert "[job 0] alpha_target=2.5: trained to step 20" in printed
    assert f"skipped: {claim.parent}: being written by pid {os.getpid()}" in printed
    listing = run(capsys, spec, "--list")
    assert "done (step 20/20)" in listing and "running" in listing
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    claim.write_text(json.dumps({"host": socket.gethostname(), "pid": dead.pid, "since": "t"}))
    printed = run(capsys, spec)
    assert "trained to step 20" in printed and "done already (step 20)" in printed
    assert not claim.exists()
    assert run(capsys, spec).count("done already") == 2

    # Asking for more steps extends each job exactly as a longer run from scratch.
    spec = write_spec(tmp_path / "s.toml", hopper_random, steps=30)
    assert run(capsys, spec).count("trained to step 30 (from step 20)") == 2
    _, longer = load_sweep(spec)
    cfg = longer[1].config
    fresh = train(
        dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, out=str(tmp_path / "f")))
    )
    got = (tmp_path / "sweep" / jobs[1].name / "metrics.jsonl").read_text()
    assert got == (fresh / "metrics.jsonl").read_text()

    report = run(capsys, spec, "--report", "--out", tmp_path / "report.md")
    lines = [x for x in report.splitlines() if x.startswith("| 0 ") or x.startswith("| 1 ")]
    assert len(lines) == 4  # 2 jobs x (target, evaluation)
    assert (
        "| 1 | 5 | target | alpha=5 |" in report and "| 0 | 2.5 | evaluation | alpha=10 |" in report
    )
    assert "Made by `mcep sweep" in (tmp_path / "report.md").read_text()
    assert "chosen" not in "".join(lines)

    # After `mcep choose` on a job, its report row of the chosen policy says so.
    from mcep.cli import main

    job0 = tmp_path / "sweep" / jobs[0].name
    fqe = ["--fqe.steps", "50", "--fqe.hidden", "8", "--no-progress", "--no-plot"]
    assert main(["choose", str(job0), *fqe, "--json"]) == 0
    chosen = json.loads(capsys.readouterr().out)["chosen"]
    lines = [x for x in run(capsys, spec, "--report").splitlines() if x.endswith("| chosen |")]
    assert len(lines) == 1 and lines[0].startswith("| 0 ")
    assert f"| {chosen['policy']} | alpha={chosen['strength']:g} |" in lines[0]

    # A job directory made with other settings is refused, not silently mixed.
    spec = write_spec(tmp_path / "s.toml", hopper_random, steps=40, extra="batch_size = 32")

    spec.write_text(spec.read_text().replace("batch_size = 16\n", ""))
    assert main(["sweep", str(spec)]) == 2
    assert "batch_size is 16 but the sweep file now says 32" in capsys.readouterr().err


def test_several_grids_add_up_and_fixed_stacks_stay_out_of_names(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text(
        f"""out = "{tmp_path / "sw"}"
[train]
dataset = "data/x.hdf5"
[[grid]]
algo = ["td3bc"]
alpha_target = [2.5, 10.0]
[[grid]]
algo = ["td3bc-mcep"]
alpha_eval = [[5.0, 20.0]]
"""
    )
    _, jobs = load_sweep(spec)
    assert [j.name for j in jobs] == [
        "algo=td3bc__alpha_target=2.5",
        "algo=td3bc__alpha_target=10",
        "algo=td3bc-mcep",
    ]
    assert [j.index for j in jobs] == [0, 1, 2]
    assert jobs[2].config.params.alpha_eval == (5.0, 20.0)
    assert jobs[2].config.params.alpha_target == 2.5  # the default, resolved when built


def test_every_committed_sweep_file_loads():
    from pathlib import Path

    files = sorted((Path(__file__).parents[1] / "configs" / "sweeps").glob("*.toml"))
    assert files
    for f in files:
        out, jobs = load_sweep(f)
        assert jobs and str(out).startswith("runs/")
        assert all(Path(j.config.run.dataset).name.endswith("-v5.hdf5") for j in jobs)


def test_the_humanoid_sweep_holds_the_papers_settings():
    """configs/sweeps/humanoid-v5.toml against the paper's Humanoid table (issue 15): per
    dataset TD3BC-MCEP's target alpha and alpha^e, TD3BC's alpha, IQL's beta = 1 / lambda;
    states standardised for IQL and CRR (checks under results/humanoid-v5/checks/)."""
    from collections import defaultdict
    from pathlib import Path

    _, jobs = load_sweep(Path(__file__).parents[1] / "configs" / "sweeps" / "humanoid-v5.toml")
    cells = defaultdict(list)
    for j in jobs:
        kind = Path(j.config.run.dataset).stem.removeprefix("humanoid-").removesuffix("-v5")
        cells[(kind, j.config.algo)].append(j.config)
    kinds = ("medium", "medium-replay", "medium-expert")
    algos = ("td3bc-mcep", "td3bc", "iql", "bc-10", "crr")
    assert set(cells) == {(k, a) for k in kinds for a in algos}
    for configs in cells.values():  # one job per seed, 0 1 2, each 300k updates
        assert sorted(c.run.seeds for c in configs) == [(0,), (1,), (2,)]
        assert {c.run.steps for c in configs} == {300_000}

    def one(kind, algo):
        (p,) = {c.params for c in cells[(kind, algo)]}  # the seeds share every setting
        return p

    for kind, target, evaluation, plain, beta in [
        ("medium", 0.5, (3.0,), 1.0, 1.0),
        ("medium-replay", 1.0, (10.0,), 0.5, 10.0),
        ("medium-expert", 0.5, (3.0,), 2.0, 10.0),
    ]:
        mcep = one(kind, "td3bc-mcep")
        assert (mcep.alpha_target, mcep.alpha_eval) == (target, evaluation)
        assert one(kind, "td3bc").alpha_target == plain
        iql = one(kind, "iql")
        assert (iql.expectile, iql.beta_target, iql.normalize_states) == (0.6, beta, True)
        crr = one(kind, "crr")
        assert (crr.beta_target, crr.normalize_states, crr.policy_head) == (1.0, True, "acme")
        assert one(kind, "bc-10").actor_lr == 1e-3
