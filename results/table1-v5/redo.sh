#!/bin/bash
# Issue 10: re-run a committed job whose run directory was lost before its follow-ups were done,
# to get its final checkpoint back, and then run finish.sh's follow-ups (the same commands, run
# here under finish.sh's per-job lock, so the two never do one job at once). A re-run stands in
# for the lost run only when it *is* that run, bit for bit: same dataset copy (run.json's dataset
# episodes, transitions and mean return) and every line of metrics.jsonl identical to the
# committed file. This script checks both as the run goes (each new metrics line, every 30 s)
# and stops the re-run at the first difference, so a re-run on another kind of CPU (which rounds
# otherwise) costs seconds, not hours. Run it from the repository root, pinned to one core:
#   nohup taskset -c 0 bash results/table1-v5/redo.sh td3bc-mcep \
#       'dataset=hopper-medium-replay-v5__seeds=1' >> runs/logs/redo.log 2>&1 &
# It runs on the sweep's frozen checkout (results/run-all.sh: 8b47760, made here when missing),
# with XLA on one thread like the jobs (README), resumes a re-run whose directory is there, and
# writes results/table1-v5/redo/<family>__<job>.txt: the command and what was compared, beside
# the follow-ups' own files. The dataset must be in data/ (`mcep data make NAME --out F`).
#   CODE=DIR     the checkout the re-run runs on (default: the sweep's frozen one)
#   SWEEPS="..." the sweep files to look the job up in (default: issue 10's two MCEP sweeps)
#   MCEP=...     the mcep command of the follow-ups (default: the re-run's)
set -u
fam=$1; job=$2
R=results/table1-v5
committed=$R/$fam/$job
run=runs/table1-v5/$fam/$job
BIN=$PWD/.venv/bin
[ -f "$committed/metrics.jsonl" ] || { echo "redo: no committed job $committed"; exit 2; }
code=${CODE:-/work/runs-code-8b47760}
[ -d "$code/src" ] || git worktree add --detach "$code" 8b47760 || exit 1
export PJRT_NPROC=1
read -r -a sweeps <<<"${SWEEPS:-configs/sweeps/table1-v5-td3bc.toml configs/sweeps/table1-v5-awac.toml}"
cmd=$(for s in "${sweeps[@]}"; do PYTHONPATH=$code/src "$BIN/mcep" sweep "$s" --commands; done |
  while read -r c; do [ "$(sed 's/.*--out \([^ ]*\).*/\1/' <<<"$c")" = "$run" ] && echo "$c"; done)
[ -n "$cmd" ] || { echo "redo: no sweep job writes $run"; exit 2; }
ds=$(sed 's/.*--dataset \([^ ]*\).*/\1/' <<<"$cmd")
[ -f "$ds" ] || { echo "redo: $ds is missing: make it first (mcep data make)"; exit 2; }

same_dataset() {  # the re-run read the copy the committed job read
  "$BIN/python" - "$committed/run.json" "$run/run.json" <<'EOF'
import json, sys
a, b = (json.load(open(p))["dataset"] for p in sys.argv[1:])
keys = ("episodes", "transitions", "return_mean")
diff = [f"{k}: committed {a[k]}, re-run {b[k]}" for k in keys if a[k] != b[k]]
print("; ".join(diff) or "dataset: " + ", ".join(f"{k} {a[k]}" for k in keys))
sys.exit(1 if diff else 0)
EOF
}
prefix_ok() {  # every metrics line written so far equals the committed line
  local n
  [ -f "$run/metrics.jsonl" ] || return 0
  n=$(wc -l < "$run/metrics.jsonl")
  [ "$n" -eq 0 ] || cmp -s <(head -n "$n" "$run/metrics.jsonl") <(head -n "$n" "$committed/metrics.jsonl")
}

# finish.sh (run by the sweeps' queues after each job) must not take this run's follow-ups
# before it is checked: hold the lock it takes per job, for as long as this script runs
mkdir -p runs/.locks; exec 8>"runs/.locks/${fam}__$job.finish"
flock -n 8 || { echo "redo: another process holds $run's follow-ups"; exit 2; }
fail() {  # a re-run that is not the committed run: moved aside, so that nothing reads it
  local aside=runs/redo-failed/$fam/$job
  mkdir -p "$(dirname "$aside")"; rm -rf "$aside"; mv "$run" "$aside"
  echo "$(date -u) redo: $1: stopped; the re-run is in $aside"; exit 1
}
if [ -f "$run/config.json" ]; then
  echo "$(date -u) redo: resume $run"
  PYTHONPATH=$code/src "$BIN/mcep" train --resume "$run" --no-progress </dev/null &
else
  echo "$(date -u) redo: $cmd"
  # shellcheck disable=SC2086  # the sweep's own command, word for word
  PYTHONPATH=$code/src "$BIN/"$cmd --no-progress </dev/null &
fi
pid=$!
checked=0
while kill -0 "$pid" 2>/dev/null; do
  sleep "${REDO_POLL_S:-30}"
  if [ "$checked" = 0 ] && [ -f "$run/run.json" ]; then
    msg=$(same_dataset) || { kill "$pid"; wait "$pid"; fail "another dataset copy ($msg)"; }
    checked=1; echo "$(date -u) redo: $msg, as committed"
  fi
  prefix_ok || { kill "$pid"; wait "$pid"; fail "metrics.jsonl differs from the committed file"; }
done
wait "$pid" || { echo "$(date -u) redo: train exited $?"; exit 1; }
msg=$(same_dataset) || fail "another dataset copy ($msg)"
cmp -s "$run/metrics.jsonl" "$committed/metrics.jsonl" ||
  fail "metrics.jsonl differs from the committed file"
out=$R/redo/${fam}__$job.txt
mkdir -p "$R/redo"
{
  echo "Re-run of $fam/$job (its run directory was lost before its follow-ups), by"
  echo "  bash results/table1-v5/redo.sh $fam '$job'"
  echo "on checkout $(git -C "$code" rev-parse --short HEAD 2>/dev/null || echo "$code") with PJRT_NPROC=1, CPU kind $("$BIN/python" -c 'from mcep.cores import cpu_kind; print(cpu_kind())'):"
  echo "  $cmd"
  echo "It read the committed job's copy ($msg)."
  echo "Its metrics.jsonl is byte-identical to the committed file (sha256 $(sha256sum < "$run/metrics.jsonl" | cut -c1-64))."
} > "$out"
echo "$(date -u) redo: identical to the committed run; $out"
# the follow-ups, as finish.sh runs them (what is there is kept)
M() { if [ -n "${MCEP:-}" ]; then "$MCEP" "$@"; else PYTHONPATH=$code/src "$BIN/mcep" "$@"; fi; }
ds=${job#dataset=}; ds=${ds%%__*}; seed=${job##*seeds=}
inf=$R/inference/${ds}__${fam}__seeds=$seed.jsonl
if [ ! -f "$inf" ]; then
  tmp=$(mktemp)
  for sel in none argmax softmax; do M evaluate "$run" --select $sel --json >> "$tmp" || exit 1; done
  mkdir -p "$R/inference"; mv "$tmp" "$inf"; rm -f "$inf.missing"; echo "$fam/$job: inference"
fi
c=results/choose/table1-v5/$fam/$job
if [ ! -f "$c/choose.json" ] || [ ! -f "$c/choose.md" ] || [ ! -f "$c/choose.png" ]; then
  mkdir -p "$c"
  M choose "$run" --out "$c/choose.json" --markdown "$c/choose.md" --no-progress || exit 1
  rm -f "$c/choose.json.missing"; echo "$fam/$job: choose"
fi
