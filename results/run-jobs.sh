#!/bin/bash
# The long runs of issues 10 and 15 on a machine that may be fresh: run a sweep file's jobs one
# after another, skipping each job whose small files are already committed under RESULTS_DIR
# (a fresh machine has no run directories, and `mcep sweep` would start those jobs over) and
# each job another process is writing (its .claim); make a job's dataset first when data/ lacks
# it (`mcep data make`, at the XLA thread count its SAC run recorded), and when another process
# is making it (its flock), go on to the next job and come back to this one afterwards, waiting
# for that maker only when nothing else is left, so a core never idles behind another core's
# data make; resume a job whose run directory is there; after each job, run FINISH (the
# results folder's finish.sh: small files, then the follow-ups). Run from the repository root:
#   nohup taskset -c 1 bash results/run-jobs.sh configs/sweeps/table1-v5-awac.toml \
#       results/table1-v5/awac-mcep results/table1-v5/finish.sh >> runs/awac.log 2>&1 &
#   CODE=DIR   a frozen checkout whose src/ the jobs and follow-ups run on (default: this one),
#              so that later commits here do not change a sweep under way
set -u
SWEEP=$1; RES=$2; FIN=$3
CODE=${CODE:-$PWD}
BIN=$PWD/.venv/bin
export PJRT_NPROC=1   # the sweeps' jobs run XLA on one thread, one job per core (README)
mcep() { PYTHONPATH=$CODE/src "$BIN/mcep" "$@"; }
cmds=$(mktemp); wrap=$(mktemp)
printf '#!/bin/bash\nPYTHONPATH=%q exec %q "$@"\n' "$CODE/src" "$BIN/mcep" > "$wrap"
chmod +x "$wrap"   # the finish scripts' mcep: the jobs' code
mcep sweep "$SWEEP" --commands > "$cmds" || exit 1
ALIVE='import sys; from mcep.rundir import claim_owner, owner_alive
o = claim_owner(sys.argv[1]); sys.exit(0 if o is not None and owner_alive(o) else 1)'
later=$(mktemp)   # the jobs whose dataset another process was making, for the next pass
while [ -s "$cmds" ]; do
  ran=0; : > "$later"
  while read -r cmd; do
    out=$(sed 's/.*--out \([^ ]*\).*/\1/' <<<"$cmd"); job=$(basename "$out")
    [ -f "$RES/$job/metrics.jsonl" ] && continue          # committed
    # another process writes it; a claim whose process is gone (the session ended) is not that:
    # train takes it over (mcep.rundir.owner_alive: same host, no such pid)
    [ -e "$out/.claim" ] && PYTHONPATH=$CODE/src "$BIN/python" -c "$ALIVE" "$out" && continue
    ds=$(sed 's/.*--dataset \([^ ]*\).*/\1/' <<<"$cmd")
    if [ ! -f "$ds" ]; then   # the maker writes it whole or not at all
      mkdir -p "$(dirname "$ds")"
      exec 9>"$ds.lock"
      if ! flock -n 9; then
        exec 9>&-; echo "$cmd" >> "$later"
        echo "$(date -u) $ds is being made by another process: $job later"; continue
      fi
      if [ ! -f "$ds" ]; then
        echo "$(date -u) make $ds"
        env -u PJRT_NPROC PYTHONPATH="$CODE/src" "$BIN/mcep" data make "$(basename "$ds" .hdf5)" \
          --out "$ds" --no-progress </dev/null
      fi
      exec 9>&-
      [ -f "$ds" ] || { echo "$(date -u) no dataset $ds: $job skipped"; continue; }
    fi
    ran=1
    if [ -f "$out/config.json" ]; then
      echo "$(date -u) resume $job"
      mcep train --resume "$out" --no-progress </dev/null \
        || { rc=$?; echo "$(date -u) $job: exit $rc"; }
    else
      echo "$(date -u) start $job"
      # shellcheck disable=SC2086  # the sweep's own command, word for word
      PYTHONPATH=$CODE/src "$BIN/"$cmd --no-progress </dev/null \
        || { rc=$?; echo "$(date -u) $job: exit $rc"; }
    fi
    MCEP=$wrap PY=$BIN/python nice bash "$FIN" || echo "$(date -u) $FIN failed"
  done < "$cmds"
  if [ "$ran" = 0 ] && [ -s "$later" ]; then   # only jobs behind a maker are left: wait for it
    ds=$(head -n 1 "$later" | sed 's/.*--dataset \([^ ]*\).*/\1/')
    echo "$(date -u) waiting for the maker of $ds"
    flock "$ds.lock" true
  fi
  cp "$later" "$cmds"
done
rm -f "$cmds" "$wrap" "$later"
echo "$(date -u) $SWEEP: no job left to run here"
