#!/usr/bin/env bash
# Opens a run directory in the pinned Rerun viewer: its compare.rrd if there is one,
# otherwise every recording in it.
#   scripts/open.sh runs/seed
set -euo pipefail
dir="${1:-runs/seed}"
[ -d "$dir" ] || { echo "open.sh: no such run directory: $dir (run: cargo run --release -- ablate experiments/seed.toml)" >&2; exit 2; }
rerun="$("$(dirname "$0")/install-viewer.sh")"
if [ -f "$dir/compare.rrd" ]; then
  exec "$rerun" "$dir/compare.rrd"
fi
shopt -s nullglob
files=("$dir"/*.rrd)
[ ${#files[@]} -gt 0 ] || { echo "open.sh: no .rrd files in $dir" >&2; exit 2; }
exec "$rerun" "${files[@]}"
