#!/usr/bin/env bash
# One small sweep (a 2 × 2 grid × 8 runs, 8 shards) run three ways: here (`--local`),
# through GNU parallel, and as a Slurm array job on a one-node cluster this script starts;
# the three merged sweep.csv of one build must be identical, and rerunning a backend must run
# nothing again.
#   scripts/ci-sweep.sh [OUT]          (default: target/ci-sweep)
# GNU parallel, Slurm (slurmctld, slurmd) and munge are installed with apt-get when missing
# (as root). Slurm runs inside a private network namespace (`unshare --net`) holding only a
# loopback interface, so its daemons are reachable from nowhere else; they are stopped by
# PID at the end, also on failure. When Slurm cannot run here the script says why, and
# fails if CI is set, skips the Slurm part otherwise.
set -euo pipefail
cd "$(dirname "$0")/.."
root="$PWD"
sw="$root/target/release/swslam"

# The sweep every backend runs. One RPE pair per run (steps 0 and 29 of 30):
# metrics::relative_pose_rmse sums its pairs in hash-map order, so with more pairs its last
# bit changes from one process to the next. Drop the [metrics] line once it sums in order.
sweep_args() {
  args=("$1/seed.toml" --steps 30 --set backend.window=5,10 --set sensor.noise_sigma=0.03,0.05
    --runs 8 --shard-runs 4 --seed 0)
}

# --- inside the private network namespace: start Slurm, run the array job, stop Slurm ---
if [ "${1:-}" = "--slurm-inside" ]; then
  out="$2"
  ip link set lo up
  # Slurm resolves its listening address with AI_ADDRCONFIG, which ignores 127.0.0.0/8:
  # give the namespace's loopback one more address (TEST-NET-1, reachable from nowhere).
  ip addr add 192.0.2.1/32 dev lo
  tmp="$(mktemp -d /tmp/swslam-slurm.XXXXXX)"
  chmod 755 "$tmp"   # munged needs the socket's directories searchable by all
  pids=()
  stop() {
    # Newest first: slurmd, slurmctld, munged. By PID only.
    for ((i = ${#pids[@]} - 1; i >= 0; i--)); do
      kill "${pids[i]}" 2>/dev/null || true
    done
    for p in "${pids[@]}"; do
      for _ in $(seq 1 50); do kill -0 "$p" 2>/dev/null || break; sleep 0.1; done
      kill -9 "$p" 2>/dev/null || true
    done
    rm -rf "$tmp"
  }
  trap stop EXIT
  cannot_start() {
    echo "Slurm cannot start here: $1" >&2
    for f in "$tmp"/*.log "$tmp"/munge/munged.log; do
      [ -f "$f" ] && { echo "--- $f" >&2; tail -n 15 "$f" >&2; }
    done
    exit 3
  }

  mkdir -p "$tmp/munge" "$tmp/key" "$tmp/spool" "$tmp/state"
  chmod 700 "$tmp/key"
  head -c 1024 /dev/urandom > "$tmp/key/munge.key"
  chmod 400 "$tmp/key/munge.key"
  munged --key-file="$tmp/key/munge.key" --socket="$tmp/munge/munge.socket" \
    --pid-file="$tmp/munge/munged.pid" --log-file="$tmp/munge/munged.log" \
    --seed-file="$tmp/munge/munged.seed" || cannot_start "munged did not start"
  pids+=("$(cat "$tmp/munge/munged.pid")")

  host="$(hostname -s)"
  # The node as slurmd sees the hardware (CPUs, sockets, cores, threads, memory).
  node="$(slurmd -C | head -n 1)" || cannot_start "slurmd -C failed"
  node="${node/NodeName=$host/NodeName=$host NodeAddr=127.0.0.1}"
  cat > "$tmp/slurm.conf" <<EOF
ClusterName=swslam-ci
SlurmctldHost=$host(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$tmp/munge/munge.socket
CredType=cred/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SwitchType=switch/none
MpiDefault=none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
ReturnToService=2
SlurmdParameters=config_overrides
SlurmctldPort=6817
SlurmdPort=6818
SlurmctldPidFile=$tmp/slurmctld.pid
SlurmdPidFile=$tmp/slurmd.pid
SlurmdSpoolDir=$tmp/spool
StateSaveLocation=$tmp/state
SlurmctldLogFile=$tmp/slurmctld.log
SlurmdLogFile=$tmp/slurmd.log
$node State=UNKNOWN
PartitionName=ci Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF
  export SLURM_CONF="$tmp/slurm.conf"
  slurmctld -D -i >"$tmp/slurmctld.out" 2>&1 &
  pids+=("$!")
  slurmd -D >"$tmp/slurmd.out" 2>&1 &
  pids+=("$!")
  state=""
  for _ in $(seq 1 120); do
    state="$(sinfo -h -n "$host" -o %T 2>/dev/null || true)"
    [ "$state" = "idle" ] && break
    for p in "${pids[@]}"; do kill -0 "$p" 2>/dev/null || cannot_start "a daemon exited (pid $p)"; done
    sleep 0.5
  done
  [ "$state" = "idle" ] || cannot_start "node $host is '${state:-unknown}', not idle, after 60 s"
  echo "one-node Slurm up: $(sinfo -h -o '%P %D %T %c CPUs %m MB')"

  d="$out/slurm"
  sweep_args "$out"
  "$sw" sweep "${args[@]}" --out "$d" --emit slurm \
    --partition ci --time 10 --mem 100M --max-running 4
  grep -q -- '--array=0-7%4' "$d/sweep.sbatch"
  sbatch --wait "$d/sweep.sbatch" || { tail -n 5 "$d"/slurm/*.out >&2; exit 1; }
  [ "$(ls "$d/slurm" | wc -l)" -eq 8 ] || { echo "expected 8 task logs in $d/slurm" >&2; exit 1; }
  # Submitted again, every task finds its shard complete.
  sbatch --wait "$d/sweep.sbatch" || { tail -n 5 "$d"/slurm/*.out >&2; exit 1; }
  skipped="$(cat "$d"/slurm/*.out | grep -c 'already complete' || true)"
  [ "$skipped" -eq 8 ] || { echo "a resubmitted task ran a complete shard again" >&2; exit 1; }
  exit 0
fi

# --- outside: build, install what is missing, run the three backends, compare ---
out="$(mkdir -p "${1:-$root/target/ci-sweep}" && cd "${1:-$root/target/ci-sweep}" && pwd)"
rm -rf "${out:?}"/*
{ cat experiments/seed.toml; printf '\n[metrics]\nrpe_delta = 29\n'; } > "$out/seed.toml"
cargo build --release -q
sweep_args "$out"

need=()
command -v parallel >/dev/null || need+=(parallel)
command -v slurmctld >/dev/null && command -v slurmd >/dev/null || need+=(slurm-wlm)
command -v munged >/dev/null || need+=(munge)
if [ ${#need[@]} -gt 0 ] && [ "$(id -u)" = 0 ]; then
  echo "installing ${need[*]}"
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}") >/dev/null
fi

unavailable() {
  if [ -n "${CI:-}" ]; then
    echo "== $1 cannot run here: $2. CI is set, so this fails." >&2
    exit 1
  fi
  echo "== $1: SKIPPED (cannot run here: $2)"
}
same() {
  cmp "$out/local/sweep.csv" "$1/sweep.csv"
  scripts/compare.sh "$out/local/sweep.rrd" "$1/sweep.rrd" >/dev/null
  echo "$(basename "$1"): sweep.csv identical to --local's, sweep.rrd equal (rrd compare)"
}

echo "== --local"
"$sw" sweep "${args[@]}" --out "$out/local" --local --quiet
"$sw" merge "$out/local" >/dev/null

echo "== GNU parallel"
if command -v parallel >/dev/null; then
  d="$out/parallel"
  "$sw" sweep "${args[@]}" --out "$d" --emit parallel
  parallel --will-cite --joblog "$d/joblog" --resume -j 2 -a "$d/jobs.txt"
  [ "$(tail -n +2 "$d/joblog" | awk '$7 == 0' | wc -l)" -eq 8 ] || { echo "not every job succeeded" >&2; exit 1; }
  # --resume: nothing left to run.
  parallel --will-cite --joblog "$d/joblog" --resume -j 2 -a "$d/jobs.txt"
  [ "$(tail -n +2 "$d/joblog" | wc -l)" -eq 8 ] || { echo "--resume ran jobs again" >&2; exit 1; }
  "$sw" merge "$d" >/dev/null
  same "$d"
else
  unavailable "GNU parallel" "the parallel command is missing (apt-get install parallel)"
fi

echo "== Slurm (one node, private network namespace)"
if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null || ! command -v munged >/dev/null; then
  unavailable "Slurm" "slurmctld, slurmd or munged is missing (apt-get install slurm-wlm munge)"
elif ! unshare --net true 2>/dev/null; then
  unavailable "Slurm" "cannot make a private network namespace (unshare --net needs root), which keeps Slurm's ports off the network"
else
  set +e
  unshare --net "$0" --slurm-inside "$out"
  rc=$?
  set -e
  case $rc in
    0) "$sw" merge "$out/slurm" >/dev/null; same "$out/slurm" ;;
    3) unavailable "Slurm" "slurmctld or slurmd did not come up (see above)" ;;
    *) echo "the Slurm run failed" >&2; exit "$rc" ;;
  esac
fi
