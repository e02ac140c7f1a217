"""Markdown tables of the committed throughput benchmarks (``results/bench/*.json`` written by
``benchmarks/*_throughput.py``), so that no figure in them is typed by hand.

A benchmark JSON qualifies when it holds ``updates_per_s_median`` (contender -> median
updates/s); its ratios are every other top-level number whose key says it is one (``*_over_*``,
``*_vs_*``, ``*speedup*``) or a ``ratios`` object of them.
"""

from __future__ import annotations

import json
from pathlib import Path

RATIO_WORDS = ("_over_", "_vs_", "speedup")


def ratios_of(record: dict) -> dict[str, float]:
    found = {k: v for k, v in record.items() if any(w in k for w in RATIO_WORDS)}
    found.update(record.get("ratios", {}))
    return {k: float(v) for k, v in found.items() if isinstance(v, int | float)}


def bench_table(record: dict, source: str) -> str:
    med = record["updates_per_s_median"]
    lines = [
        f"# {source}: updates per second (medians over rounds)",
        "",
        "| contender | updates/s | per round |",
        "|---|---|---|",
    ]
    rounds = record.get("rounds")
    for name, value in med.items():
        per = ""
        raw = rounds.get(name) if isinstance(rounds, dict) else None
        raw = raw or record.get("updates_per_s_rounds", {}).get(name)
        if raw:
            per = ", ".join(f"{r['updates_per_s'] if isinstance(r, dict) else r:.1f}" for r in raw)
        lines.append(f"| {name} | {value:.1f} | {per} |")
    per_round = record.get("ratios_per_round", {})
    lines += ["", "| ratio | value | per round |", "|---|---|---|"]
    for k, v in ratios_of(record).items():
        per = ", ".join(f"{x:.3f}" for x in per_round.get(k, []))
        lines.append(f"| {k} | {v:.3f} | {per} |")
    if per_round:
        lines += [
            "",
            "A ratio is the median of its per-round ratios (both contenders of a round "
            "ran minutes apart).",
        ]
    facts = {k: record[k] for k in ("steps_per_round", "chunk", "device", "jax") if k in record}
    if "sizes" in record:
        facts["sizes"] = record["sizes"]
    lines += ["", f"Raw file: `{source}`. " + "; ".join(f"{k}: {v}" for k, v in facts.items())]
    return "\n".join(lines) + "\n"


def write_bench_tables(folder: Path) -> list[Path]:
    written = []
    for path in sorted(folder.glob("*.json")):
        record = json.loads(path.read_text())
        if not isinstance(record, dict) or "updates_per_s_median" not in record:
            continue
        out = path.with_suffix(".md")
        out.write_text(bench_table(record, path.name))
        written.append(out)
    return written
