"""The paper's main comparisons on our v5 datasets, regenerated from committed raw files.

``results/table1-v5/`` holds, per job (one dataset and seed), the run's own ``config.json``,
``run.json`` and ``metrics.jsonl`` under a folder per family (``td3bc-mcep/``, ``awac-mcep/``,
``td3bc/`` for the stable-Q runs), and the JSON lines of ``mcep evaluate --select ...
--json`` under ``inference/``. :func:`write_all` turns them into the tables, figures and the
claim-by-claim verdicts; nothing in them is typed by hand, and running it twice writes the same
bytes.

What a row is: the normalised score (the dataset file's own v5 reference scores) of one
policy, over an evaluation's episodes (10 in the sweeps); *last* = the final evaluation,
*best* = each seed's best evaluation (optimistic); mean +- standard error over the seeds that
have it; a seed that diverged is left out and named.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from mcep.config import Q_BOUND_FACTOR
from mcep.envs.scores import DATASET_SOURCE
from mcep.report import (
    diverged_seeds,
    episodes_phrase,
    markdown_table,
    mean_stderr,
    read_metrics,
    reference_sources,
    span_phrase,
    steps_phrase,
)

DATASETS = [
    f"{env}-{kind}-v5"
    for kind in ("medium", "medium-replay")
    for env in ("halfcheetah", "hopper", "walker2d")
]
# (family folder, policy role, strength): the paper's Table 1 columns
TABLE1 = {
    "TD3BC": ("td3bc-mcep", "target", 2.5),
    "TD3BC-MCEP": ("td3bc-mcep", "evaluation", 10.0),
    "AWAC": ("awac-mcep", "target", 1.0),
    "AWAC-MCEP": ("awac-mcep", "evaluation", 0.6),
}
TD3BC_EVAL = (1.0, 2.5, 10.0, 30.0, 100.0)
AWAC_EVAL = (1.4, 1.0, 0.6)  # stricter, equal, milder (Figure 7)
STABLE_Q_ALPHAS = (2.5, 10.0, 30.0, 100.0)
STABLE_Q_DATASETS = ("hopper-medium-replay-v5", "walker2d-medium-replay-v5")
STABLE_Q_SEEDS = (0, 1)


def dataset_label(config: dict) -> str:
    name = Path(str(config.get("dataset", "?")).rstrip("/")).name
    for suffix in (".hdf5", ".h5"):
        name = name.removesuffix(suffix)
    return name


def load_family(root: Path, family: str) -> dict[str, list[dict]]:
    """dataset -> every metrics row of that family's jobs on it (all seeds together); for
    plain td3bc the key is (dataset, alpha_target)."""
    found: dict = defaultdict(list)
    for job in sorted((root / family).glob("*/config.json")):
        config = json.loads(job.read_text())
        key = dataset_label(config)
        if family == "td3bc":
            key = (key, float(config["alpha_target"]))
        copy, q_max = dataset_copy(job.parent / "run.json"), data_q_max(config)
        rows = read_metrics(job.parent / "metrics.jsonl")
        found[key] += [{**r, COPY: copy, Q_MAX: q_max} for r in rows]
    return dict(found)


COPY = "dataset_copy"  # the key load_family adds to each row: which copy of its dataset it read
Q_MAX = "data_q_max"  # and this one: the largest |Q| its job's data allows (data_q_max)


def data_q_max(config: dict) -> float | None:
    """The largest |Q| a job's data allows, max|r| / (1 - discount) in its training reward units:
    no discounted return of rewards bounded by max|r| exceeds it, so a critic whose mean Q on
    data batches goes past it overestimates. A job's config records the divergence guard's
    resolved bound, Q_BOUND_FACTOR times this by default (mcep.train.default_q_bound); the
    sweeps leave ``--q-bound`` at its default (tests/test_results.py checks). None: no guard."""
    bound = config.get("q_bound")
    return bound / Q_BOUND_FACTOR if bound else None


def dataset_copy(run_json: Path) -> tuple | None:
    """The copy of its dataset a job read, as its run.json records it: (episodes, mean return
    to 0.1), or None when the record has no statistics (then it counts as one unknown copy).
    A job that kept only its dataset's best episodes (10%-BC's top_fraction) records the
    statistics of what it kept and the episode count before: (that count, None)."""
    facts = {}
    if run_json.is_file():
        facts = json.loads(run_json.read_text()).get("dataset") or {}
    if "episodes_before_filter" in facts:
        return facts["episodes_before_filter"], None
    if "episodes" not in facts:
        return None
    return facts["episodes"], round(facts["return_mean"], 1)


def remade_datasets(root: Path, cards: Path, runs: str = "*/*/run.json") -> dict[str, dict]:
    """dataset -> what its jobs under ``root`` ran on where that is not the dataset of its card
    in ``cards`` (results/datasets/): {"card": (episodes, mean return), "jobs": {(episodes,
    mean return): [job folder, ...]}}. ``mcep data make`` remakes a dataset byte for byte on
    the CPU kind it was made on; on another one (mcep.cores.cpu_kind) rounding parts the
    trajectories, so a remade copy is another sample of the same recipe. A job's run.json says
    which copy it read (its episodes and mean return). ``runs``: where the jobs' run.json files
    are under ``root`` (the Humanoid comparison's jobs sit one folder deep)."""
    out: dict[str, dict] = {}
    for run in sorted(root.glob(runs)):
        name = dataset_label(json.loads((run.parent / "config.json").read_text()))
        card_path, got = cards / f"{name}.json", dataset_copy(run)
        if not card_path.is_file() or got is None:
            continue
        card = json.loads(card_path.read_text())
        want = (card["episodes"], round(card["return_mean"], 1))
        if got[0] != want[0] or got[1] not in (None, want[1]):
            entry = out.setdefault(name, {"card": want, "jobs": defaultdict(list)})
            entry["jobs"][got].append(str(run.parent.relative_to(root)))
    return out


def remade_note(remade: dict[str, dict], every: dict[str, int] | None = None) -> str:
    """The paragraph that names the jobs of :func:`remade_datasets` ("" when there are none).
    A job that records only its episode count (10%-BC's) joins the copy with that count.
    ``every``: dataset -> how many jobs ran on it; a copy all of them read is named by that
    count rather than job by job."""
    if not remade:
        return ""
    lines = [
        "Dataset copies: the jobs below read a remake of their dataset whose statistics differ "
        "from its card in `results/datasets/` (remade with `mcep data make` on another kind of "
        "CPU, where the behaviour policy's rollouts agree to rounding, not bit for bit, and so "
        "part ways: the same recipe and policy, another sample of it; a medium-replay remake "
        "re-runs the SAC training itself, which parts ways early, so its copy can differ "
        "widely). Each job's run.json records the copy it read."
    ]
    for name, entry in sorted(remade.items()):
        (ce, cm) = entry["card"]
        means: dict[int, float | None] = {}  # episodes -> the copy's mean return
        named: dict[int, list[str]] = defaultdict(list)
        for (e, m), jobs in entry["jobs"].items():
            if m is not None or e not in means:
                means[e] = m
            named[e] += jobs
        for e, jobs in sorted(named.items()):
            m = means[e]
            copy = f"{e} episodes" + (f", {m:.1f}" if m is not None else "")
            who = (
                f"every job on it ({len(jobs)})"
                if every is not None and every.get(name) == len(jobs)
                else ", ".join(jobs)
            )
            lines.append(
                f"- {name}: card {ce} episodes, mean return {cm:.1f}; this copy {copy}: {who}"
            )
    return "\n".join(lines)


def with_mcep_target(plain: dict, mcep: dict) -> dict:
    """Protocol 4's plain TD3BC at alpha 2.5, from protocol 1: TD3BC-MCEP's target policy at
    target alpha 2.5 *is* plain TD3BC at 2.5, bitwise (its critic and target actor never read
    the evaluation policies; tests/test_plugin_identity.py), so the protocol-1 job of each
    stable-Q dataset gives its seeds 0 and 1: the critic's training rows, the target's
    evaluations and any divergence event. A committed plain job at 2.5 is used instead."""
    a = TABLE1["TD3BC"][2]
    out = dict(plain)
    for d in STABLE_Q_DATASETS:
        rows = mcep.get(d, [])
        if (d, a) in out or not rows:
            continue
        if {r["strength"] for r in rows if r.get("policy") == "target"} != {a}:
            continue  # not the protocol-1 target alpha
        out[(d, a)] = [
            {k: v for k, v in r.items() if k != "eval_actor_loss"}
            for r in rows
            if r.get("seed") in STABLE_Q_SEEDS and r.get("policy") in (None, "target")
        ]
    return out


def seed_rows(rows: list[dict], role: str, strength: float) -> dict[int, list[dict]]:
    """Healthy seed -> the evaluation rows of one policy, by step."""
    gone = diverged_seeds(rows)
    mine = [
        r
        for r in rows
        if r.get("policy") == role
        and abs(r["strength"] - strength) < 1e-9
        and r["seed"] not in gone
    ]
    return {
        seed: sorted((r for r in mine if r["seed"] == seed), key=lambda r: r["step"])
        for seed in sorted({r["seed"] for r in mine})
    }


def scores(
    rows: list[dict], role: str, strength: float, which: str = "last", key: str = "normalized_score"
) -> list[float]:
    """Per healthy seed, the last (or best) normalised score (or ``key``) of one policy."""
    out = []
    for seq in seed_rows(rows, role, strength).values():
        vals = [r[key] for r in seq]
        out.append(vals[-1] if which == "last" else max(vals))
    return out


MIXED = "*"  # after a cell whose seeds read different copies of its dataset
MIXED_NOTE = (
    f"{MIXED}: the cell's seeds read different copies of the dataset (see Dataset copies): "
    "its mean and standard error pool two samples of the recipe, not seeds on one dataset. "
    "*(N copies)* after a dataset: its row's cells together read N copies, so a difference "
    "between two of its cells may be one between copies."
)


def mixed_copies(rows: list[dict], role: str, strength: float) -> bool:
    """Whether the seeds behind a cell of ``scores`` read more than one copy of the dataset."""
    return len({seq[-1].get(COPY) for seq in seed_rows(rows, role, strength).values()}) > 1


def any_mixed(fams: dict) -> bool:
    """Whether the jobs on one dataset (any family, any alpha) read more than one of its
    copies."""
    copies = defaultdict(set)
    for fam in fams.values():
        for key, rows in fam.items():
            copies[key[0] if isinstance(key, tuple) else key] |= {r.get(COPY) for r in rows}
    return any(len(c) > 1 for c in copies.values())


def row_label(dataset: str, *row_sets: list[dict]) -> str:
    """A table row's dataset name, with how many copies of the dataset its cells read when
    more than one (columns from different jobs: a difference between them mixes copies)."""
    copies = {r.get(COPY) for rows in row_sets for r in rows if "policy" in r}
    return f"{dataset} ({len(copies)} copies)" if len(copies) > 1 else dataset


def mark(rows: list[dict], role: str, strength: float) -> str:
    """What follows a cell of one policy: " *" when its seeds read different dataset copies."""
    return f" {MIXED}" if mixed_copies(rows, role, strength) else ""


def score_cell(rows: list[dict], role: str, strength: float, which: str = "last") -> str:
    """:func:`cell` of :func:`scores`, with its :func:`mark`."""
    return cell(scores(rows, role, strength, which)) + mark(rows, role, strength)


def final_step(rows: list[dict]) -> int | None:
    steps = [r["step"] for r in rows if "policy" in r]
    return max(steps) if steps else None


def cell(values: list[float], digits: int = 1) -> str:
    if not values:
        return "-"
    m, se = mean_stderr(values)
    if len(values) == 1:
        return f"{m:.{digits}f} (1)"  # one seed: no standard error to give
    return f"{m:.{digits}f} +- {se:.{digits}f} ({len(values)})"


def table1(fams: dict, which: str) -> str:
    header = ["dataset", *TABLE1]
    rows, means = [], defaultdict(list)
    for d in DATASETS:
        row = [row_label(d, *(fams[fam].get(d, []) for fam, _, _ in TABLE1.values()))]
        for col, (fam, role, s) in TABLE1.items():
            rows_f = fams[fam].get(d, [])
            vals = scores(rows_f, role, s, which)
            row.append(cell(vals) + mark(rows_f, role, s))
            if vals:
                means[col].append(float(np.mean(vals)))
        rows.append(row)
    avg = ["average (datasets)"]
    for col in TABLE1:
        v = means[col]
        avg.append(f"{np.mean(v):.1f} ({len(v)})" if v else "-")
    rows.append(avg)
    return markdown_table(header, rows)


def strength_table(fams: dict) -> str:
    header = ["dataset", "target alpha=2.5", *(f"eval alpha={a:g}" for a in TD3BC_EVAL)]
    header += [f"plain td3bc alpha={a:g}" for a in STABLE_Q_ALPHAS]
    rows = []
    for d in DATASETS:
        rows_d = fams["td3bc-mcep"].get(d, [])
        plains = [fams["td3bc"].get((d, a), []) for a in STABLE_Q_ALPHAS]
        row = [row_label(d, rows_d, *plains), score_cell(rows_d, "target", 2.5)]
        row += [score_cell(rows_d, "evaluation", a) for a in TD3BC_EVAL]
        for a in STABLE_Q_ALPHAS:
            plain = fams["td3bc"].get((d, a), [])
            verdict = stable_q(plain)
            row.append("-" if verdict is None else f"{score_cell(plain, 'target', a)} {verdict}")
        rows.append(row)
    return markdown_table(header, rows)


def q_overshoots(rows: list[dict]) -> dict[int, tuple[float, float]]:
    """Seed -> (peak |mean Q|, the data's bound) for each seed the divergence guard let run
    whose critic's mean Q on its batches (the training rows) ever went past the largest |Q| its
    data allows (:func:`data_q_max`)."""
    gone = diverged_seeds(rows)
    peak, bound = {}, {}
    for r in rows:
        q = r.get("q_mean")
        if "policy" in r or r["seed"] in gone or not r.get(Q_MAX) or not np.isfinite(q or np.nan):
            continue
        peak[r["seed"]] = max(abs(q), peak.get(r["seed"], 0.0))
        bound[r["seed"]] = r[Q_MAX]
    return {s: (peak[s], bound[s]) for s in sorted(peak) if peak[s] > bound[s]}


def unstable_seeds(rows: list[dict]) -> set[int]:
    """The seeds the divergence guard stopped or whose mean Q overshot (:func:`q_overshoots`)."""
    return set(diverged_seeds(rows)) | set(q_overshoots(rows))


def seeds_phrase(seeds) -> str:
    return "seed " + ", ".join(str(s) for s in sorted(seeds))


def stable_q(rows: list[dict], detail: bool = False) -> str | None:
    """ "Q bounded" if no seed of a plain run was caught by the divergence guard and none's mean
    Q went past what its data allows (:func:`q_overshoots`), else which seeds did which;
    ``detail``: with each overshooting seed's peak."""
    if not rows:
        return None
    gone, over = diverged_seeds(rows), q_overshoots(rows)
    found = []
    if gone:
        found.append(f"Q diverged ({seeds_phrase(gone)})")
    if over and detail:
        found += [
            f"Q overestimated (seed {s}: mean Q peaked at {p:.1f}, {p / b:.1f}x the {b:.1f} "
            "its data allows)"
            for s, (p, b) in over.items()
        ]
    elif over:
        found.append(f"Q overestimated ({seeds_phrase(over)})")
    return "; ".join(found) or "Q bounded"


def stable_q_claim(plain: dict) -> list[str]:
    """Claim (iii) from protocol 4's runs (``plain``: (dataset, alpha) -> rows): a seed is
    unstable when the guard stopped it or its mean Q went past what its data allows; the claim
    is about target constraints milder than protocol 1's alpha 2.5, so only those count."""
    runs = [(d, a, plain[d, a]) for d in DATASETS for a in STABLE_Q_ALPHAS if plain.get((d, a))]
    if not runs:
        return ["Not run yet (plain TD3BC at alpha 2.5 / 10 / 30 / 100, protocol 4)."]
    lines = [
        f"- plain TD3BC alpha {a:g} on {d}: {stable_q(rows, detail=True)}" for d, a, rows in runs
    ]
    base = TABLE1["TD3BC"][2]
    milder = [(d, a, rows) for d, a, rows in runs if a > base]
    n = sum(len({r["seed"] for r in rows}) for _, _, rows in milder)
    bad = [(d, a, unstable_seeds(rows)) for d, a, rows in milder]
    bad = [(d, a, seeds) for d, a, seeds in bad if seeds]
    k = sum(len(seeds) for _, _, seeds in bad)
    where = "; ".join(f"{d} alpha {a:g} {seeds_phrase(seeds)}" for d, a, seeds in bad)
    if not k:
        verdict = (
            f"not supported (on all {n} seeds at target alphas milder than {base:g}, Q stayed "
            "within what the data allows)"
        )
    elif k == n:
        verdict = f"supported (Q unstable on every one of the {n} seeds milder than {base:g})"
    else:
        verdict = (
            f"supported on {k} of {n} seeds at target alphas milder than {base:g} ({where}); "
            "on the others Q stayed within what the data allows"
        )
    return [*lines, f"- verdict: {verdict}"]


def ablation_table(fams: dict) -> str:
    header = ["dataset"]
    header += [f"TD3BC eval alpha={a:g}" for a in (1.0, 2.5, 10.0)]
    header += [f"AWAC eval lambda={x:g}" for x in AWAC_EVAL]
    rows = []
    for d in DATASETS:
        t, a = fams["td3bc-mcep"].get(d, []), fams["awac-mcep"].get(d, [])
        row = [row_label(d, t, a), *(score_cell(t, "evaluation", s) for s in (1.0, 2.5, 10.0))]
        row += [score_cell(a, "evaluation", s) for s in AWAC_EVAL]
        rows.append(row)
    return markdown_table(header, rows)


def inference_name(dataset: str, family: str, seeds) -> str:
    """The file that protocol 3 writes for one job (results/table1-v5/finish.sh names it so)."""
    return f"{dataset}__{family}__seeds={'-'.join(str(s) for s in seeds)}.jsonl"


def load_inference(root: Path) -> list[dict]:
    """Every record of ``inference/<dataset>__<family>__seeds=<s>.jsonl``, with its dataset
    and family (the file name's) added."""
    rows = []
    for path in sorted((root / "inference").glob("*.jsonl")):
        dataset, family = path.stem.split("__")[:2]
        for line in path.read_text().splitlines():
            rows.append({**json.loads(line), "dataset": dataset, "family": family})
    return rows


METHODS = ("none", "argmax", "softmax")
# Normalised points: a selection gain whose mean +- 2 SE stays within +-this "adds little".
SELECTION_SMALL = 5.0


def inference_groups(records: list[dict]) -> dict[tuple, dict[int, float]]:
    """(family, dataset, policy, strength, selection method) -> seed -> normalised score."""
    groups: dict = defaultdict(dict)
    for r in records:
        method = (r.get("selection") or {}).get("method", "none")
        key = (r["family"], r["dataset"], r["policy"], r["strength"], method)
        groups[key][r["seed"]] = r["normalized_score"]
    return dict(groups)


def inference_table(records: list[dict]) -> str:
    groups = inference_groups(records)
    keys = sorted({k[:4] for k in groups}, key=lambda k: (k[1], k[0], k[2], k[3]))
    rows = [
        [
            d,
            fam,
            f"{role} {s:g}",
            *(cell(list(groups.get((fam, d, role, s, m), {}).values())) for m in METHODS),
        ]
        for fam, d, role, s in keys
    ]
    return markdown_table(["dataset", "family", "policy", *METHODS], rows)


def paired_gain(
    after: dict[int, float], before: dict[int, float]
) -> tuple[float, float, int] | None:
    """Mean +- standard error of after - before over the seeds both have (None if none)."""
    seeds = sorted(set(after) & set(before))
    if not seeds:
        return None
    m, se = mean_stderr([after[k] - before[k] for k in seeds])
    return m, se, len(seeds)


def gain_verdict(m: float, se: float, n: int) -> str:
    """What a selection's paired gain m +- se over n seeds shows: "adds little" only when the
    whole of m +- 2 se lies within +-SELECTION_SMALL points (a small mean with a wide spread
    shows nothing); "helps" / "hurts" when that interval excludes 0; else "within noise"."""
    if n < 2:
        what = "adds little" if abs(m) < SELECTION_SMALL else ("helps" if m > 0 else "hurts")
        return what + " on one seed, no error bar"
    if abs(m) + 2 * se < SELECTION_SMALL:
        return "adds little"
    if m - 2 * se > 0:
        return "helps"
    return "hurts" if m + 2 * se < 0 else "within noise"


def selection_claim(inference: list[dict]) -> list[str]:
    """Claim (iv) on the target and the paper's evaluation policy of each family: what argmax /
    softmax selection adds to each, and whether MCEP (evaluation policy, no selection) gains
    more over the target than selection on the target does (the paper's section 5.4); MCEP
    gains more only where it gains at all."""
    groups = inference_groups(inference)
    lines, small, cases, mcep_more, compared = [], 0, 0, 0, 0
    for name_t, name_e in (("TD3BC", "TD3BC-MCEP"), ("AWAC", "AWAC-MCEP")):
        fam, role_t, s_t = TABLE1[name_t]
        _, role_e, s_e = TABLE1[name_e]
        for d in sorted({k[1] for k in groups if k[0] == fam}):
            base_t = groups.get((fam, d, role_t, s_t, "none"), {})
            base_e = groups.get((fam, d, role_e, s_e, "none"), {})
            sel_gains = []
            for role, s, base in ((role_t, s_t, base_t), (role_e, s_e, base_e)):
                for method in ("argmax", "softmax"):
                    g = paired_gain(groups.get((fam, d, role, s, method), {}), base)
                    if g is None:
                        continue
                    m, se, n = g
                    verdict = gain_verdict(m, se, n)
                    cases += 1
                    small += verdict == "adds little"
                    if role == role_t:
                        sel_gains.append((m, method))
                    spread = f" +- {se:.1f}" if n > 1 else ""
                    seeds = f"{n} seeds" if n > 1 else "1 seed"
                    lines.append(
                        f"- {fam} {d} {role} {s:g} + {method}: {m:+.1f}{spread} points over "
                        f"{seeds} ({verdict})"
                    )
            g_mcep = paired_gain(base_e, base_t)
            if g_mcep is not None and sel_gains:
                best, method = max(sel_gains)
                compared += 1
                if g_mcep[0] <= best:
                    who = "selection on the target does as well or better"
                elif g_mcep[0] > 0:
                    who = "MCEP gains more"
                else:  # two losses are not a win for MCEP
                    who = "neither gains; MCEP loses less"
                mcep_more += who == "MCEP gains more"
                lines.append(
                    f"- {fam} {d}: MCEP (evaluation {s_e:g}) - target = {g_mcep[0]:+.1f}; "
                    f"target + {method} - target = {best:+.1f}: {who}"
                )
    if cases:
        lines.append(
            "- verdict: selection adds little (mean +- 2 standard errors within "
            f"{SELECTION_SMALL:g} points either way) in {small} of {cases} cases; MCEP gains "
            "more over the target than selection on the target in "
            f"{mcep_more} of {compared} dataset(s). Every evaluation strength: inference.md."
        )
    return lines


def mark_empty(axes) -> None:
    """ "no runs yet" on each of ``axes`` that has nothing drawn (a panel waiting for its jobs)."""
    for ax in axes:
        if not ax.lines and not ax.collections:
            ax.text(0.5, 0.5, "no runs yet", transform=ax.transAxes, ha="center", va="center",
                    color="0.5")  # fmt: skip


def first_legend(axes, **kw) -> None:
    """A legend on the first of ``axes`` that has labelled lines (none if none has)."""
    for ax in axes:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(**kw)
            return


def plot_strengths(fams: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(13, 7), sharex=True, layout="constrained")
    for ax, d in zip(axes.ravel(), DATASETS, strict=True):
        rows = fams["td3bc-mcep"].get(d, [])
        pts = [(a, scores(rows, "evaluation", a)) for a in TD3BC_EVAL]
        pts = [(a, mean_stderr(v)) for a, v in pts if v]
        if pts:
            xs = [a for a, _ in pts]
            ms = np.array([m for _, (m, _) in pts])
            ses = np.array([se for _, (_, se) in pts])
            ax.errorbar(xs, ms, yerr=ses, marker="o", color="tab:orange", label="evaluation")
        target = scores(rows, "target", 2.5)
        if target:
            ax.axhline(np.mean(target), color="tab:blue", ls="--", label="target (alpha 2.5)")
        for a in STABLE_Q_ALPHAS:
            plain = fams["td3bc"].get((d, a), [])
            if plain:
                v = scores(plain, "target", a)
                ok = not unstable_seeds(plain)
                mark = {"marker": "s", "color": "tab:green" if ok else "tab:red"}
                if v:
                    ax.plot([a], [np.mean(v)], ls="none", **mark)
                else:  # every seed diverged: no score, a cross at the bottom
                    ax.plot([a], [0.03], ls="none", marker="x", color="tab:red",
                            transform=ax.get_xaxis_transform())  # fmt: skip
        ax.set_xscale("log")
        ax.set_title(d, fontsize=10)
        ax.grid(alpha=0.3)
    first_legend(axes.ravel(), fontsize=8)
    mark_empty(axes.ravel())
    for ax in axes[1]:
        ax.set_xlabel("alpha")
    for ax in axes[:, 0]:
        ax.set_ylabel("normalised score (last)")
    fig.supxlabel(
        "circles: TD3BC-MCEP's evaluation policy at alpha^e; squares: plain TD3BC at alpha "
        "(green: Q bounded on every seed, red: a seed diverged or overestimated; x: every seed "
        "diverged)",
        fontsize=9,
    )
    fig.savefig(path, dpi=100, metadata={"Software": None})
    plt.close(fig)


def plot_stable_q(fams: dict, path: Path) -> None:
    """Protocol 4's runs over training: each seed's score and the critic's mean Q on its
    batches (the value the divergence guard watches), one colour per target alpha; a cross
    where the guard stopped a seed; a dotted line at the largest |Q| the data allows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(STABLE_Q_DATASETS), figsize=(11, 7), sharex=True)
    colours = dict(
        zip(STABLE_Q_ALPHAS, ("tab:blue", "tab:green", "tab:orange", "tab:red"), strict=True)
    )
    for j, d in enumerate(STABLE_Q_DATASETS):
        bounds = set()
        for a in STABLE_Q_ALPHAS:
            rows = fams["td3bc"].get((d, a), [])
            gone = diverged_seeds(rows)
            for k, seed in enumerate(sorted({r["seed"] for r in rows})):
                label = f"alpha {a:g}" if k == 0 else None
                mine = sorted((r for r in rows if r["seed"] == seed), key=lambda r: r["step"])
                evals = [r for r in mine if r.get("policy") == "target"]
                train = [r for r in mine if "q_mean" in r and "policy" not in r]
                for ax, pts in (
                    (axes[0, j], [(r["step"], r["normalized_score"]) for r in evals]),
                    (axes[1, j], [(r["step"], r["q_mean"]) for r in train]),
                ):
                    if pts:
                        ax.plot(*zip(*pts, strict=True), color=colours[a], lw=1, label=label)
                if seed in gone and train:
                    axes[1, j].plot([gone[seed]["step"]], [train[-1]["q_mean"]], marker="x",
                                    color=colours[a], ls="none")  # fmt: skip
                bounds.update(r[Q_MAX] for r in train if r.get(Q_MAX))
        for k, b in enumerate(sorted(bounds)):  # one per copy of the dataset the runs read
            label = "largest |Q| the data allows" if k == 0 else None
            axes[1, j].axhline(b, color="grey", ls=":", lw=1, label=label)
        axes[0, j].set_title(f"plain TD3BC, {d}", fontsize=10)
        axes[1, j].set_xlabel("updates")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("normalised score")
    axes[1, 0].set_ylabel(
        "critic mean Q on its batches\n(x: diverged; dotted: the largest |Q| the data allows)"
    )
    first_legend(axes.ravel(), fontsize=8)
    mark_empty(axes.ravel())
    fig.tight_layout()
    fig.savefig(path, dpi=80, metadata={"Software": None})
    plt.close(fig)


def plot_curves(fams: dict, path: Path) -> None:
    """Figure 4: score and the critic's Q(s, pi(s)) against updates, per dataset."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 6, figsize=(20, 11))
    for j, d in enumerate(DATASETS):
        for i, (fam, slots) in enumerate(
            (("td3bc-mcep", (("target", 2.5), ("evaluation", 10.0))),
             ("awac-mcep", (("target", 1.0), ("evaluation", 0.6))))
        ):  # fmt: skip
            rows = fams[fam].get(d, [])
            gone = diverged_seeds(rows)
            for metric, ax in (
                ("normalized_score", axes[2 * i, j]),
                ("q_policy", axes[2 * i + 1, j]),
            ):
                for role, s in slots:
                    mine = [
                        r
                        for r in rows
                        if r.get("policy") == role
                        and r["strength"] == s
                        and r["seed"] not in gone
                        and r.get(metric) is not None  # no Q probe: no Q curve
                    ]
                    steps = sorted({r["step"] for r in mine})
                    if not steps:
                        continue
                    m = [np.mean([r[metric] for r in mine if r["step"] == t]) for t in steps]
                    ax.plot(
                        steps, m, ls="-" if role == "evaluation" else "--", label=f"{role} {s:g}"
                    )
                ax.set_title(f"{fam} {d}", fontsize=8)
                ax.grid(alpha=0.3)
                if j == 0:
                    ax.set_ylabel("score" if metric == "normalized_score" else "Q(s, pi(s))")
    first_legend(axes[0], fontsize=7)
    first_legend(axes[2], fontsize=7)
    mark_empty(axes.ravel())
    for ax in axes[-1]:
        ax.set_xlabel("updates (mean over seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=80, metadata={"Software": None})
    plt.close(fig)


# ----------------------------------------------------------------------------------------------
# the paper's claims, one verdict each, from the same numbers


def claims(fams: dict, inference: list[dict]) -> str:
    lines = []
    # (i) evaluation beats target, per dataset
    per = []
    for fam, (_, role_t, s_t), (_, role_e, s_e) in (
        ("td3bc-mcep", TABLE1["TD3BC"], TABLE1["TD3BC-MCEP"]),
        ("awac-mcep", TABLE1["AWAC"], TABLE1["AWAC-MCEP"]),
    ):
        for d in DATASETS:
            rows = fams[fam].get(d, [])
            t, e = scores(rows, role_t, s_t), scores(rows, role_e, s_e)
            if len(t) >= 2 and len(t) == len(e):
                diff = np.asarray(e) - np.asarray(t)  # paired by seed
                m, se = mean_stderr(diff)
                clear = m - 2 * se > 0
                per.append((fam, d, m, se, clear, len(t)))
    lines.append("## (i) The evaluation policy beats the target policy")
    if not per:
        lines.append("Not enough runs yet (needs 2 or more seeds of a dataset).")
    verdicts: dict = defaultdict(list)
    for fam, d, m, se, clear, n in per:
        verdict = "supported" if clear else ("not supported" if m <= 0 else "within noise")
        verdicts[fam].append(verdict)
        lines.append(
            f"- {fam} {d}: evaluation - target = {m:+.1f} +- {se:.1f} over {n} seeds "
            f"(paired): {verdict}"
        )
    for fam, found in verdicts.items():
        lines.append(
            f"- verdict ({fam}): supported (mean - 2 standard errors > 0) on "
            f"{found.count('supported')} of {len(found)} dataset(s), within noise on "
            f"{found.count('within noise')}, not supported on {found.count('not supported')}"
        )
    # (ii) milder helps up to a point, then hurts
    lines.append("")
    lines.append("## (ii) Milder evaluation strengths help up to a point, then hurt")
    found, interiors = False, []
    for d in DATASETS:
        rows = fams["td3bc-mcep"].get(d, [])
        pts = [(a, scores(rows, "evaluation", a)) for a in TD3BC_EVAL]
        pts = [(a, float(np.mean(v))) for a, v in pts if v]
        if len(pts) == len(TD3BC_EVAL):
            found = True
            best = max(pts, key=lambda p: p[1])
            interior = best[0] not in (TD3BC_EVAL[0], TD3BC_EVAL[-1])
            verdict = "supported (an interior alpha is best)" if interior else "not supported"
            listed = ", ".join(f"{a:g}: {v:.1f}" for a, v in pts)
            lines.append(
                f"- {d}{mark(rows, 'evaluation', TD3BC_EVAL[0])} (TD3BC-MCEP, last score by "
                f"alpha^e: {listed}): best {best[0]:g}, {verdict}"
            )
            interiors.append(interior)
    if not found:
        lines.append("Not enough runs yet.")
    else:
        lines.append(
            f"- verdict: an interior alpha^e is best on {sum(interiors)} of {len(interiors)} "
            "dataset(s) (mean over seeds, no error bars: read strengths.md)"
        )
    # (iii) a mild target constraint destabilises Q
    lines.append("")
    lines.append("## (iii) A mild target constraint destabilises Q on some datasets")
    lines += stable_q_claim(fams["td3bc"])
    # (iv) inference-time selection adds little
    lines.append("")
    lines.append("## (iv) Inference-time action selection on top of either policy adds little")
    if not inference:
        lines.append("Not run yet (protocol 3).")
    else:
        lines += selection_claim(inference)
    return "\n".join(lines) + "\n"


def budget_note(fams: dict) -> str:
    steps = {final_step(rows) for fam in ("td3bc-mcep", "awac-mcep") for rows in fams[fam].values()}
    steps.discard(None)
    seeds = {
        d: len({r["seed"] for r in rows if "policy" in r})
        for fam in ("td3bc-mcep", "awac-mcep")
        for d, rows in fams[fam].items()
    }
    every = [r for fam in fams.values() for rows in fam.values() for r in rows]
    return (
        f"Budget: last evaluation at {steps_phrase(steps)} (the paper: 1M); seeds per dataset "
        f"and family: {span_phrase(seeds.values())} (the paper: 5); {episodes_phrase(every)}; "
        f"{reference_phrase(reference_sources(every))}"
    )


def reference_phrase(sources: list[str]) -> str:
    if sources == [DATASET_SOURCE]:
        return (
            "reference scores: each v5 dataset's own (random and expert SAC policies on the v5 "
            "environment), not D4RL v2's."
        )
    return "reference scores: " + ("; ".join(sources) or "none (raw returns)") + "."


def write_all(root: str | Path = "results/table1-v5") -> list[Path]:
    """Regenerate every table and figure of ``root`` from its raw files."""
    root = Path(root)
    fams = {f: load_family(root, f) for f in ("td3bc-mcep", "awac-mcep", "td3bc")}
    fams["td3bc"] = with_mcep_target(fams["td3bc"], fams["td3bc-mcep"])
    inference = load_inference(root)
    note = budget_note(fams)
    copies = remade_note(remade_datasets(root, root.parent / "datasets"))
    if copies:
        note = f"{note}\n\n{copies}"
    if any_mixed(fams):
        note = f"{note}\n\n{MIXED_NOTE}"
    what = (
        "Cells: normalised score, mean +- standard error over seeds (their number in brackets; "
        "one seed: no error); "
        "*average*: the mean over the datasets a column has (their number)."
    )
    files = {
        "table1.md": (
            "# Table 1 on v5 datasets (last evaluation)",
            f"{table1(fams, 'last')}\n\n{what}\n\n{note}",
        ),
        "table1-best.md": (
            "# Table 1 on v5 datasets (each seed's best evaluation, optimistic)",
            f"{table1(fams, 'best')}\n\n{what}\n\n{note}",
        ),
        "strengths.md": (
            "# Score against the evaluation strength (Figure 5), and the stable-Q zone",
            f"{strength_table(fams)}\n\nTD3BC-MCEP runs: target alpha 2.5, every alpha^e in one "
            "run. Plain TD3BC columns: separate runs at that alpha (seeds 0 1), with whether "
            "its Q stayed bounded: *Q diverged*, the divergence guard stopped a seed; *Q "
            "overestimated*, a seed's critic mean Q on its batches went past max|r| / (1 - "
            "discount), the most a discounted return of the data's rewards can be (claims.md "
            "gives the peaks); at alpha 2.5 (the protocol-1 target alpha), the "
            "TD3BC-MCEP job's own target policy and critic, seeds 0 1, which are plain TD3BC "
            f"at 2.5 bitwise.\n\n{note}",
        ),
        "ablation.md": (
            "# Stricter, equal and milder evaluation constraints (Figure 7)",
            f"{ablation_table(fams)}\n\nTD3BC target alpha 2.5 (so alpha^e 1 is stricter, 2.5 "
            "equal, 10 milder); AWAC target lambda 1.0 (lambda^e 1.4 stricter, 1.0 equal, 0.6 "
            f"milder).\n\n{note}",
        ),
        "inference.md": (
            "# Inference-time action selection (paper section 5.4)",
            (inference_table(inference) if inference else "Not run yet.")
            + "\n\nFinal checkpoints; `mcep evaluate --select argmax|softmax` (50 candidates).",
        ),
        "claims.md": (
            "# The paper's claims against these runs",
            note + "\n\n" + claims(fams, inference).rstrip(),
        ),
    }
    written = []
    for name, (title, body) in files.items():
        (root / name).write_text(f"{title}\n\n{body}\n")
        written.append(root / name)
    plot_strengths(fams, root / "strengths.png")
    plot_curves(fams, root / "curves.png")
    plot_stable_q(fams, root / "stable-q.png")
    return [*written, *(root / f for f in ("strengths.png", "curves.png", "stable-q.png"))]
