#!/bin/bash
# Issue 15, after the jobs of configs/sweeps/humanoid-v5.toml: for every job under
# runs/humanoid-v5/ that is over (finished, or stopped by the divergence guard on every seed,
# whose records up to there are its result: results/job_state.py) and whose files are not here
# yet, copy its small files (config.json, run.json, metrics.jsonl; no checkpoints) and, for a
# finished CRR job, evaluate its final checkpoint with inference-time argmax selection (the
# paper's CRR-Argmax) into inference/<job>.jsonl, and for every CRR job check where its policies
# act at the action bound (on its newest checkpoint) into checks/crr-head/<job>.json
# (checks/crr_head.py). It leaves the tables alone: run
# `make results` after it. Safe to run again: it skips what is done. Run it from the repository root.
#   MCEP=...  the mcep command (default .venv/bin/mcep)
#   PY=...    the Python that has mcep (default .venv/bin/python)
set -e
# The jobs ran XLA on one CPU thread (README): evaluate and choose on that count too.
export PJRT_NPROC=${PJRT_NPROC:-1}
M=${MCEP:-.venv/bin/mcep}
PY=${PY:-.venv/bin/python}
R=results/humanoid-v5
for d in runs/humanoid-v5/*/; do
  d=${d%/}; job=$(basename "$d")
  [ -f "$d/config.json" ] && [ ! -e "$d/.claim" ] || continue
  state=$("$PY" results/job_state.py "$d")   # finished, diverged or unfinished
  [ "$state" != unfinished ] || continue
  # one finisher per job: both cores run this after their jobs, and a second one would redo the
  # same evaluations beside the first (the lock goes with the next job's, or at exit)
  mkdir -p runs/.locks; exec 8>"runs/.locks/$job.finish"
  flock -n 8 || { echo "$job: finished by another process"; continue; }
  if [ ! -f "$R/$job/metrics.jsonl" ]; then
    mkdir -p "$R/$job"
    cp "$d/config.json" "$d/run.json" "$d/metrics.jsonl" "$R/$job/"
    echo "$job: small files"
  fi
  case $job in algo=crr__*) ;; *) continue ;; esac
  inf=$R/inference/$job.jsonl
  # a job whose every seed diverged has no final policy to evaluate
  if [ "$state" = finished ] && [ ! -f "$inf" ]; then
    tmp=$(mktemp)
    for sel in none argmax; do "$M" evaluate "$d" --select $sel --json >> "$tmp"; done
    mkdir -p "$R/inference"; mv "$tmp" "$inf"; echo "$job: inference"
  fi
  # the head check reads the newest checkpoint: the final one, or on a diverged job the last
  # healthy one (the guard writes none after it), so it shows where the policy stood then
  head=$R/checks/crr-head/$job.json
  if [ ! -f "$head" ]; then
    tmp=$(mktemp)
    "$PY" "$R/checks/crr_head.py" "$d" > "$tmp"
    mkdir -p "$R/checks/crr-head"; mv "$tmp" "$head"; echo "$job: head at the bound"
  fi
done
