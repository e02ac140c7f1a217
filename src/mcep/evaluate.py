"""``mcep evaluate``: every policy of a run's latest checkpoint, on vectorised environments."""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from mcep.errors import UserError


@dataclass
class EvaluateConfig:
    """Evaluate the latest checkpoint of a training run and print a table."""

    run: Annotated[str, tyro.conf.Positional]
    """Run directory written by ``mcep train``."""
    episodes: int = 10
    """Episodes per policy and seed."""
    policy: str | None = None
    """Only this policy: "target", "evaluation", or "evaluation:STRENGTH" (e.g. evaluation:10)."""
    env_seed: int = 20_000
    """Episode j resets its environment with seed env_seed + j."""
    json: bool = False
    """Print one JSON object per evaluated policy and seed instead of a table."""
    select: Literal["none", "argmax", "softmax"] = "none"
    """Inference-time action selection (paper section 5.4): none = each policy's own action;
    argmax = the highest min-ensemble-Q of --candidates candidates; softmax = one drawn with
    probability softmax(Q / --temperature) (Critic Weighted Policy)."""
    candidates: int = 50
    """With --select argmax/softmax: candidate actions per observation."""
    noise_std: float = 0.05
    """With --select argmax/softmax and noise candidates: std of the Gaussian noise added to
    the policy's action (then clipped to the run's action bound)."""
    temperature: float = 1.0
    """With --select softmax: temperature of the softmax over Q."""
    candidate_mode: Literal["auto", "noise", "sample"] = "auto"
    """With --select argmax/softmax: noise = policy action + Gaussian noise; sample = draws of
    a stochastic policy (AWAC, DQL); auto = sample where the policy is stochastic, else noise."""

    def selection(self):
        """These flags as a :class:`mcep.selection.SelectionConfig`."""
        from mcep.selection import SelectionConfig

        return SelectionConfig(
            method=self.select,
            num_candidates=self.candidates,
            noise_std=self.noise_std,
            temperature=self.temperature,
            candidates=self.candidate_mode,
        )


def select_slots(slots, policy: str | None) -> list[int]:
    if policy is None:
        return list(range(len(slots)))
    role, _, strength = policy.partition(":")
    chosen = [
        i
        for i, s in enumerate(slots)
        if s.role == role and (not strength or abs(s.strength - float(strength)) < 1e-9)
    ]
    if not chosen:
        names = ", ".join(f"{s.role}:{s.strength:g}" for s in slots)
        raise UserError(f"--policy {policy!r} matches no policy of this run; it has {names}")
    return chosen


def main(argv: list[str]) -> int:
    import jax

    from mcep.envs.scores import RefScores, normalized_score
    from mcep.policy_eval import evaluate_states, make_policy_fn
    from mcep.report import format_table, mean_stderr
    from mcep.rundir import load_latest
    from mcep.selection import (
        check_selection,
        describe,
        make_selecting_policy_fn,
        selection_params,
        selection_record,
    )

    args = tyro.cli(EvaluateConfig, args=argv, prog="mcep evaluate")
    if args.episodes <= 0:
        raise UserError(f"--episodes must be positive, got {args.episodes}")
    run_dir = Path(args.run)
    cfg, facts, agent, states, mean, std, step = load_latest(run_dir)
    selection = args.selection()
    try:
        check_selection(agent, selection)
    except ValueError as err:
        raise UserError(
            f"{run_dir} ({cfg.algo}): {err} (given --select {args.select} --candidates "
            f"{args.candidates} --candidate-mode {args.candidate_mode} --noise-std "
            f"{args.noise_std:g} --temperature {args.temperature:g})"
        ) from None
    if args.policy is not None:
        try:
            chosen = select_slots(agent.slots, args.policy)
        except ValueError:
            raise UserError(f"--policy {args.policy!r}: strength must be a number") from None
    else:
        chosen = list(range(len(agent.slots)))
    ref = facts.get("reference_scores")
    ref = RefScores(ref["min"], ref["max"], ref["source"]) if ref else None
    if selection.method == "none":  # exactly what training-time evaluation deploys
        policy_fn, deploy = make_policy_fn(agent, mean, std), None
    else:
        policy_fn = make_selecting_policy_fn(agent, mean, std, selection, cfg.run.max_action)
        deploy = functools.partial(selection_params, agent)
    returns = evaluate_states(
        agent,
        states,
        policy_fn,
        facts["env_id"],
        args.episodes,
        args.env_seed,
        jax.random.PRNGKey(args.env_seed),
        deploy=deploy,
    )
    selected = selection_record(agent, selection)
    records = []
    for i, seed in enumerate(cfg.run.seeds):
        for j in chosen:
            slot, r = agent.slots[j], returns[i, j]
            score = normalized_score(float(r.mean()), ref)
            records.append(
                {
                    "step": step,
                    "seed": seed,
                    "policy": slot.role,
                    "strength": slot.strength,
                    "return_mean": float(r.mean()),
                    "return_std": float(r.std()),
                    "normalized_score": score,
                    "episodes": args.episodes,
                    "env_id": facts["env_id"],
                    "reference_scores": ref.source if ref else None,
                    "selection": selected,
                }
            )
    if args.json:
        for rec in records:
            print(json.dumps(rec))
        return 0
    name = agent.base.strength_name
    rows = [
        [
            rec["seed"],
            rec["policy"],
            f"{rec['strength']:g}",
            f"{rec['return_mean']:.1f} +- {rec['return_std']:.1f}",
            "-" if rec["normalized_score"] is None else f"{rec['normalized_score']:.1f}",
        ]
        for rec in records
    ]
    print(
        f"{run_dir} ({cfg.algo}), checkpoint at step {step}, {facts['env_id']}, "
        f"{args.episodes} episodes per policy and seed"
    )
    print(f"action selection: {describe(agent, selection)}")
    print(format_table(["seed", "policy", name, "return (mean +- std)", "normalized"], rows))
    if len(cfg.run.seeds) > 1:
        summary = []
        for j in chosen:
            slot = agent.slots[j]
            vals = [
                r["normalized_score"] if ref else r["return_mean"]
                for r in records
                if r["policy"] == slot.role and r["strength"] == slot.strength
            ]
            m, se = mean_stderr(vals)
            summary.append([slot.role, f"{slot.strength:g}", f"{m:.1f} +- {se:.1f}"])
        what = "normalized score" if ref else "return"
        print(f"\nover {len(cfg.run.seeds)} seeds ({what}, mean +- standard error):")
        print(format_table(["policy", name, what], summary))
    print(f"normalized with {ref.source}" if ref else "no reference scores: returns only")
    return 0
