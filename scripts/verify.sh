#!/usr/bin/env bash
# Verifies recordings with the official Rerun CLI (`rerun rrd verify`).
#   scripts/verify.sh runs/seed            # every .rrd in a directory
#   scripts/verify.sh a.rrd b.rrd          # given files
set -euo pipefail
[ $# -gt 0 ] || { echo "usage: verify.sh DIR|FILE.rrd..." >&2; exit 2; }
rerun="$("$(dirname "$0")/install-viewer.sh")"
files=()
for a in "$@"; do
  if [ -d "$a" ]; then
    shopt -s nullglob
    files+=("$a"/*.rrd)
  else
    files+=("$a")
  fi
done
[ ${#files[@]} -gt 0 ] || { echo "verify.sh: no .rrd files in $*" >&2; exit 1; }
RERUN_ANALYTICS=0 "$rerun" analytics disable >/dev/null 2>&1 || true
"$rerun" rrd verify "${files[@]}"
