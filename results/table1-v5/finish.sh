#!/bin/bash
# Issue 10, after the jobs: for every job under runs/table1-v5/<family>/ that is over (finished,
# or stopped by the divergence guard on every seed, whose records up to there are its result:
# results/job_state.py) and whose files are not here yet, copy its small files (config.json,
# run.json, metrics.jsonl; no checkpoints); on the finished jobs of the MCEP families, run
# protocol 3 (inference-time selection) and `mcep choose` on the final checkpoint. It leaves the
# tables alone: run `make results` after it. Safe to run again: it skips what is done. Run it
# from the repository root, beside the jobs, e.g. `nice bash results/table1-v5/finish.sh`.
#   MCEP=...  the mcep command (default .venv/bin/mcep)
#   PY=...    the Python that has mcep (default .venv/bin/python)
set -e
# The jobs ran XLA on one CPU thread (README): evaluate and choose on that count too.
export PJRT_NPROC=${PJRT_NPROC:-1}
M=${MCEP:-.venv/bin/mcep}
PY=${PY:-.venv/bin/python}
R=results/table1-v5
for d in runs/table1-v5/*/*/; do
  d=${d%/}; fam=$(basename "$(dirname "$d")"); job=$(basename "$d")
  [ -f "$d/config.json" ] && [ ! -e "$d/.claim" ] || continue
  state=$("$PY" results/job_state.py "$d")   # finished, diverged or unfinished
  [ "$state" != unfinished ] || continue
  # one finisher per job: both cores run this after their jobs, and a second one would redo the
  # same evaluations beside the first (the lock goes with the next job's, or at exit)
  mkdir -p runs/.locks; exec 8>"runs/.locks/${fam}__$job.finish"
  flock -n 8 || { echo "$fam/$job: finished by another process"; continue; }
  if [ ! -f "$R/$fam/$job/metrics.jsonl" ]; then
    mkdir -p "$R/$fam/$job"
    cp "$d/config.json" "$d/run.json" "$d/metrics.jsonl" "$R/$fam/$job/"
    echo "$fam/$job: small files"
  fi
  case $fam in *-mcep) ;; *) continue ;; esac
  [ "$state" = finished ] || continue   # every seed diverged: no final policy to evaluate
  ds=${job#dataset=}; ds=${ds%%__*}; seed=${job##*seeds=}
  inf=$R/inference/${ds}__${fam}__seeds=$seed.jsonl
  if [ ! -f "$inf" ]; then
    tmp=$(mktemp)
    for sel in none argmax softmax; do "$M" evaluate "$d" --select $sel --json >> "$tmp"; done
    mkdir -p "$R/inference"; mv "$tmp" "$inf"; echo "$fam/$job: inference"
  fi
  c=results/choose/table1-v5/$fam/$job
  if [ ! -f "$c/choose.json" ] || [ ! -f "$c/choose.md" ] || [ ! -f "$c/choose.png" ]; then
    mkdir -p "$c"   # all three are written from the finished choice; a cut-off one is redone
    "$M" choose "$d" --out "$c/choose.json" --markdown "$c/choose.md" --no-progress
    echo "$fam/$job: choose"
  fi
done
