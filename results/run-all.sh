#!/bin/bash
# Every long run still open (issues 10 and 15), in order, on one core; start one per core at the
# start of a session, from the repository root:
#   mkdir -p runs/logs
#   nohup bash results/run-all.sh 1 >> runs/logs/core1.log 2>&1 &
#   nohup bash results/run-all.sh 0 >> runs/logs/core0.log 2>&1 &
# Core 1 runs protocol 1 (TD3BC-MCEP), core 0 protocol 4 (stable Q); then both the AWAC-MCEP
# sweep and then the Humanoid sweep, side by side: results/run-jobs.sh skips a job whose run
# directory a live process claims, so the two cores share a sweep's jobs (two that start one job
# at once: train lets one claim it, and the other goes on). Each sweep runs on a frozen checkout
# (a git worktree, made here when missing) so that later commits cannot change a sweep under
# way: issue 10's on 8b47760 (the code its first jobs ran), issue 15's on 7526e6a (CRR with
# Acme's head, e543cbd, and later).
set -u
core=$1
# a fresh machine has no environment: make it first (one maker at a time, the other core waits)
mkdir -p runs
flock runs/.make.lock make -s .venv/.installed >/dev/null || { echo "$(date -u) no .venv"; exit 1; }
frozen() {  # frozen COMMIT: the worktree's path, made on first use
  local dir=/work/runs-code-${1:0:7}
  [ -d "$dir/src" ] || git worktree add --detach "$dir" "$1" >&2 || return 1
  echo "$dir"
}
sweep() {  # sweep COMMIT SWEEP_FILE RESULTS_DIR FINISH_SCRIPT
  local code
  code=$(frozen "$1") || { echo "$(date -u) no checkout of $1"; return 1; }
  CODE=$code taskset -c "$core" bash results/run-jobs.sh "$2" "$3" "$4"
}
T=results/table1-v5
case $core in
  1) sweep 8b47760 configs/sweeps/table1-v5-td3bc.toml $T/td3bc-mcep $T/finish.sh ;;
  *) sweep 8b47760 configs/sweeps/table1-v5-stable-q.toml $T/td3bc $T/finish.sh ;;
esac
sweep 8b47760 configs/sweeps/table1-v5-awac.toml $T/awac-mcep $T/finish.sh
H=results/humanoid-v5
sweep 7526e6a configs/sweeps/humanoid-v5.toml $H $H/finish.sh
echo "$(date -u) core $core: every sweep is done here"
