"""Aggregates over datasets and seeds for ``mcep table``, computed with rliable.

For each policy (a column of the table): the interquartile mean (IQM) of every (dataset, seed)
score with a stratified-bootstrap 95% interval (seeds resampled within each dataset), and for
each MCEP evaluation policy, the probability that it improves on its run's target policy:
P(X > Y) of a score of one against one of the other on the same dataset (Mann-Whitney, ties
count one half), averaged over datasets, with its bootstrap interval. Agarwal et al. (2021),
"Deep RL at the edge of the statistical precipice", and the rliable package.

rliable takes a (seeds x datasets) matrix: a column whose runs have different numbers of seeds
uses the first N seeds (in seed order) of each, N the smallest count, and says so.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mcep.errors import UserError

DEFAULT_REPS = 5000


def have_rliable() -> bool:
    import importlib.util

    return importlib.util.find_spec("rliable") is not None


def score_matrix(
    per_seed: dict, column: str, datasets: Sequence[str]
) -> tuple[np.ndarray, list[str], bool]:
    """(seeds x datasets) scores of ``column`` over the datasets it has, and whether seeds were
    cut to a common count."""
    have = [d for d in datasets if (d, column) in per_seed]
    by_dataset = [[v for _, v in sorted(per_seed[(d, column)].items())] for d in have]
    n = min(len(v) for v in by_dataset)
    cut = any(len(v) != n for v in by_dataset)
    return np.asarray([v[:n] for v in by_dataset], np.float64).T, have, cut


def improvement_pairs(columns: Sequence[str]) -> list[tuple[str, str]]:
    """(evaluation column, target column) of every MCEP run's evaluation policy."""
    pairs = []
    for col in columns:
        algo, _, rest = col.partition(" ")
        if rest.startswith("eval "):
            target = [c for c in columns if c.startswith(f"{algo} target ")]
            if target:
                pairs.append((col, target[0]))
    return pairs


def aggregates(
    per_seed: dict,
    datasets: Sequence[str],
    columns: Sequence[str],
    reps: int = DEFAULT_REPS,
    seed: int = 0,
) -> dict:
    """IQM with its 95% interval per column, probability of improvement per evaluation policy
    (``per_seed``: ``{(dataset, column): {seed: score}}`` from :func:`mcep.report.compare_runs`)."""
    import warnings

    # rliable's bootstraps draw their indices from numpy's global generator whatever
    # random_state says: seeded here (and put back after) so the same seed gives the same CIs.
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():
            # rliable hands arch a RandomState, which arch 7 deprecates (same results)
            warnings.simplefilter("ignore", FutureWarning)
            return _aggregates(per_seed, datasets, columns, reps, seed)
    finally:
        np.random.set_state(saved)


def _aggregates(per_seed, datasets, columns, reps: int, seed: int) -> dict:
    if not have_rliable():
        raise UserError(
            "IQM and probability of improvement need rliable: pip install 'mcep[rliable]'"
        )
    import rliable
    from rliable import library as rly
    from rliable import metrics

    if reps < 1:
        raise UserError(f"--reps must be positive, got {reps}")
    matrices = {c: score_matrix(per_seed, c, datasets) for c in columns}
    iqm_fn = lambda x: np.array([metrics.aggregate_iqm(x)])  # noqa: E731
    point, interval = rly.get_interval_estimates(
        {c: m for c, (m, _, _) in matrices.items()},
        iqm_fn,
        reps=reps,
        random_state=np.random.RandomState(seed),
    )
    policies = []
    for c, (m, have, cut) in matrices.items():
        policies.append(
            {
                "column": c,
                "iqm": float(point[c][0]),
                "ci95": [float(interval[c][0, 0]), float(interval[c][1, 0])],
                "datasets": have,
                "seeds_per_dataset": int(m.shape[0]),
                "seeds_cut": cut,
            }
        )
    improvements = []
    pairs = improvement_pairs(columns)
    for ev, tgt in pairs:
        both = [d for d in datasets if (d, ev) in per_seed and (d, tgt) in per_seed]
        x, _, _ = score_matrix(per_seed, ev, both)
        y, _, _ = score_matrix(per_seed, tgt, both)
        poi_fn = lambda a, b: np.array([metrics.probability_of_improvement(a, b)])  # noqa: E731
        p, ci = rly.get_interval_estimates(
            {"pair": (x, y)}, poi_fn, reps=reps, random_state=np.random.RandomState(seed)
        )
        improvements.append(
            {
                "evaluation": ev,
                "target": tgt,
                "probability": float(p["pair"][0]),
                "ci95": [float(ci["pair"][0, 0]), float(ci["pair"][1, 0])],
                "datasets": both,
            }
        )
    return {
        "iqm": policies,
        "improvement": improvements,
        "bootstrap": {"reps": reps, "seed": seed, "interval": 0.95, "stratified": "datasets"},
        "computed_with": f"rliable {getattr(rliable, '__version__', '')}".strip(),
    }


def aggregates_markdown(agg: dict, what: str) -> str:
    from mcep.report import markdown_table

    rows = [
        [
            p["column"],
            f"{p['iqm']:.1f}",
            f"[{p['ci95'][0]:.1f}, {p['ci95'][1]:.1f}]",
            f"{len(p['datasets'])} x {p['seeds_per_dataset']}"
            + (" (seeds cut to the fewest)" if p["seeds_cut"] else ""),
        ]
        for p in agg["iqm"]
    ]
    text = markdown_table(["policy", f"IQM {what}", "95% CI", "datasets x seeds"], rows)
    if agg["improvement"]:
        rows = [
            [
                i["evaluation"],
                i["target"],
                f"{i['probability']:.2f}",
                f"[{i['ci95'][0]:.2f}, {i['ci95'][1]:.2f}]",
                len(i["datasets"]),
            ]
            for i in agg["improvement"]
        ]
        header = ["evaluation policy", "over target", "P(improvement)", "95% CI", "datasets"]
        text += "\n\n" + markdown_table(header, rows)
    b = agg["bootstrap"]
    return (
        f"{text}\n\nIQM: interquartile mean of every (dataset, seed) score; intervals: "
        f"stratified bootstrap over seeds within each dataset, {b['reps']} resamples, seed "
        f"{b['seed']} ({agg['computed_with']}). P(improvement): the probability that the "
        "evaluation policy's score beats the target's on a dataset, averaged over datasets.\n"
    )


def plot_aggregates(per_seed: dict, datasets, columns, agg: dict, path, what: str) -> None:
    """rliable's interval plot (IQM) and performance profile, side by side in one image."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import library as rly
    from rliable import plot_utils

    point = {p["column"]: np.array([p["iqm"]]) for p in agg["iqm"]}
    interval = {p["column"]: np.array([[p["ci95"][0]], [p["ci95"][1]]]) for p in agg["iqm"]}
    fig1, _ = plot_utils.plot_interval_estimates(
        point,
        interval,
        metric_names=["IQM"],
        algorithms=list(columns),
        xlabel=what,
        subfigure_width=5.0,
        row_height=0.6,
    )
    matrices = {c: score_matrix(per_seed, c, datasets)[0] for c in columns}
    every = np.concatenate([m.ravel() for m in matrices.values()])
    taus = np.linspace(every.min(), every.max(), 101)
    profiles, cis = rly.create_performance_profile(matrices, taus, reps=500)
    fig2, ax = plt.subplots(figsize=(6, 4))
    plot_utils.plot_performance_profiles(
        profiles,
        taus,
        performance_profile_cis=cis,
        ax=ax,
        xlabel=f"{what} (tau)",
        labelsize="medium",
        ticklabelsize="medium",
    )
    ax.legend(list(columns), fontsize="small", loc="best")
    images = []
    for fig in (fig1, fig2):
        fig.tight_layout()
        fig.canvas.draw()
        images.append(np.asarray(fig.canvas.buffer_rgba())[..., :3])
        plt.close(fig)
    height = max(im.shape[0] for im in images)
    padded = [
        np.pad(im, ((0, height - im.shape[0]), (0, 0), (0, 0)), constant_values=255)
        for im in images
    ]
    plt.imsave(str(path), np.concatenate(padded, axis=1))
