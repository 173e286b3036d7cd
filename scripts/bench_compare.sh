#!/usr/bin/env bash
# Two builds of swslam side by side: per-step time of the rows the project tracks, and the
# ratio new/old with its spread over alternated rounds.
#
#   scripts/bench_compare.sh OLD_BIN NEW_BIN [ROUNDS]      # ROUNDS defaults to 7
#
# Each round runs every row once with OLD_BIN and then once with NEW_BIN (`swslam bench
# --csv`), so the two binaries alternate OLD, NEW, OLD, NEW ... and a slow spell of the
# machine hits both alike. For each run the script takes the median step time (nearest rank,
# as `bench` prints it) from the CSV's `seconds` column, found by name, so it reads the CSV
# of older builds (with their extra columns) as well. It prints per row the median over the
# rounds of each binary's run medians, and the median and min–max of the per-round ratios
# new/old.
#
# Rows: seed.toml window_prior, window_prior_rt, window_map and frontend_only over 1000 steps;
# victoria_park.toml window_prior and window_map over the whole dataset (it needs the
# Victoria Park file under $SWSLAM_DATA_DIR, default ../shared/datasets).
#
# Measure on a quiet machine: nothing else running (no build, no test, no other benchmark).
# Where `taskset` exists every run is pinned to one CPU, $BENCH_CPU (default 1; set
# BENCH_CPU= to not pin). Environment: STEPS overrides the seed rows' 1000 steps and
# VP_STEPS limits the Victoria Park rows (both for a quick check of the script itself).
set -euo pipefail

if [ $# -lt 2 ] || [ $# -gt 3 ]; then
  sed -n '2,/^set -euo/p' "$0" | sed '$d' | sed 's/^# \{0,1\}//' >&2
  exit 2
fi
for bin in "$1" "$2"; do
  [ -f "$bin" ] && [ -x "$bin" ] || { echo "bench_compare: $bin is not an executable" >&2; exit 2; }
done
# Absolute paths: the runs start in the repository's root, where experiments/ is.
old="$(realpath "$1")"
new="$(realpath "$2")"
rounds="${3:-7}"
cd "$(dirname "$0")/.."
case "$rounds" in '' | *[!0-9]* | 0) echo "bench_compare: ROUNDS must be a positive integer" >&2; exit 2 ;; esac

steps="${STEPS:-1000}"
vp_extra=""
if [ -n "${VP_STEPS:-}" ]; then vp_extra="--steps $VP_STEPS"; fi
# experiment|variant|extra bench arguments
rows=(
  "experiments/seed.toml|window_prior|--steps $steps"
  "experiments/seed.toml|window_prior_rt|--steps $steps"
  "experiments/seed.toml|window_map|--steps $steps"
  "experiments/seed.toml|frontend_only|--steps $steps"
  "experiments/victoria_park.toml|window_prior|$vp_extra"
  "experiments/victoria_park.toml|window_map|$vp_extra"
)

pin=()
cpu="${BENCH_CPU-1}"
if [ -n "$cpu" ] && command -v taskset > /dev/null; then
  pin=(taskset -c "$cpu")
fi

tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

# The median (nearest rank) of the `seconds` column of the bench CSV $1, in microseconds.
median_us() {
  awk -F, 'NR == 1 { for (i = 1; i <= NF; i++) if ($i == "seconds") col = i; next }
           col && $col != "" { print $col * 1e6 }
           END { if (!col) { print "no seconds column" > "/dev/stderr"; exit 1 } }' "$1" |
    sort -g |
    awk '{ v[NR] = $1 } END { if (NR == 0) exit 1; r = int((NR + 1) / 2); printf "%.3f\n", v[r] }'
}

# One bench run of binary $1 for row $2 (index into rows); prints its median step time.
run_one() {
  local bin="$1" row="$2" experiment variant extra
  IFS='|' read -r experiment variant extra <<< "${rows[$row]}"
  local csv="$tmp/run.csv"
  # shellcheck disable=SC2086 # $extra is a list of arguments
  if ! "${pin[@]}" "$bin" bench "$experiment" --variant "$variant" $extra --csv "$csv" --force \
    > "$tmp/stdout" 2> "$tmp/stderr"; then
    echo "bench_compare: $bin bench $experiment --variant $variant failed:" >&2
    cat "$tmp/stderr" >&2
    exit 1
  fi
  median_us "$csv"
}

load="$(cut -d' ' -f1 /proc/loadavg 2> /dev/null || echo '?')"
echo "old: $old"
echo "new: $new"
echo "$rounds rounds, alternating old and new; ${pin[*]:-not pinned}; load average $load"
echo "(a load average above about 0.5 means something else is running: the ratios are noisier)"

# results: one line per run, "row round which median_us"
: > "$tmp/results"
for ((r = 1; r <= rounds; r++)); do
  for i in "${!rows[@]}"; do
    for which in old new; do
      bin="$old"
      [ "$which" = new ] && bin="$new"
      median="$(run_one "$bin" "$i")"
      echo "$i $r $which $median" >> "$tmp/results"
    done
  done
  echo "round $r of $rounds done" >&2
done

printf '\n%-32s %14s %14s %9s %17s\n' "row" "old median us" "new median us" "new/old" "rounds min-max"
for i in "${!rows[@]}"; do
  IFS='|' read -r experiment variant extra <<< "${rows[$i]}"
  label="$(basename "$experiment" .toml) $variant"
  awk -v row="$i" -v label="$label" '
    function median(a, n,    i, j, t) {
      for (i = 2; i <= n; i++) { t = a[i]; for (j = i - 1; j >= 1 && a[j] > t; j--) a[j + 1] = a[j]; a[j + 1] = t }
      return (n % 2) ? a[(n + 1) / 2] : (a[n / 2] + a[n / 2 + 1]) / 2
    }
    $1 == row && $3 == "old" { o[$2] = $4 }
    $1 == row && $3 == "new" { n[$2] = $4 }
    END {
      k = 0
      for (r in o) { k++; os[k] = o[r]; ns[k] = n[r]; q[k] = n[r] / o[r] }
      lo = q[1]; hi = q[1]
      for (j = 1; j <= k; j++) { if (q[j] < lo) lo = q[j]; if (q[j] > hi) hi = q[j] }
      printf "%-32s %14.1f %14.1f %9.3f %11.3f-%.3f\n", label, median(os, k), median(ns, k), median(q, k), lo, hi
    }' "$tmp/results"
done
