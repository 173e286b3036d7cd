#!/usr/bin/env bash
# Compares two recordings with the official Rerun CLI, ignoring chunk order.
#   scripts/compare.sh a.rrd b.rrd
set -euo pipefail
[ $# -eq 2 ] || { echo "usage: compare.sh A.rrd B.rrd" >&2; exit 2; }
rerun="$("$(dirname "$0")/install-viewer.sh")"
"$rerun" rrd compare --unordered "$1" "$2"
