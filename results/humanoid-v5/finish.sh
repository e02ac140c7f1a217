#!/bin/bash
# Issue 15, after the jobs of configs/sweeps/humanoid-v5.toml: for every finished job under
# runs/humanoid-v5/ whose files are not here yet, copy its small files (config.json, run.json,
# metrics.jsonl; no checkpoints) and, for CRR, evaluate its final checkpoint with inference-time
# argmax selection (the paper's CRR-Argmax) into inference/<job>.jsonl. Then `make results`.
# Safe to run again: it skips what is done. Run it from the repository root.
#   MCEP=...  the mcep command (default .venv/bin/mcep)
set -e
# The jobs ran XLA on one CPU thread (README): evaluate and choose on that count too.
export PJRT_NPROC=${PJRT_NPROC:-1}
M=${MCEP:-.venv/bin/mcep}
R=results/humanoid-v5
for d in runs/humanoid-v5/*/; do
  d=${d%/}; job=$(basename "$d")
  [ -f "$d/config.json" ] && [ ! -e "$d/.claim" ] || continue
  steps=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['steps'])" "$d/config.json")
  [ -f "$d/checkpoints/step_$(printf %09d "$steps").npz" ] || continue   # not finished
  if [ ! -f "$R/$job/metrics.jsonl" ]; then
    mkdir -p "$R/$job"
    cp "$d/config.json" "$d/run.json" "$d/metrics.jsonl" "$R/$job/"
    echo "$job: small files"
  fi
  case $job in algo=crr__*) ;; *) continue ;; esac
  inf=$R/inference/$job.jsonl
  if [ ! -f "$inf" ]; then
    tmp=$(mktemp)
    for sel in none argmax; do "$M" evaluate "$d" --select $sel --json >> "$tmp"; done
    mkdir -p "$R/inference"; mv "$tmp" "$inf"; echo "$job: inference"
  fi
done
