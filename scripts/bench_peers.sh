#!/usr/bin/env bash
# swslam against GTSAM on the same problems, measured in one run on this machine, printed
# as one table of ratios (docs/benchmarks.md, "Against GTSAM").
#   scripts/bench_peers.sh [REPEATS]     # default 3; venv at .venv-peers (or $SWSLAM_PEERS_VENV)
# Needs the Victoria Park file under $SWSLAM_DATA_DIR (default ../shared/datasets).
set -euo pipefail
cd "$(dirname "$0")/.."
repeats="${1:-3}"
venv="${SWSLAM_PEERS_VENV:-$PWD/.venv-peers}"
if ! "$venv/bin/python" -c "import gtsam" 2>/dev/null; then
  python3 -m venv "$venv"
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r scripts/requirements-peers.txt
fi
cargo build --release --quiet
exec "$venv/bin/python" scripts/bench_peers.py --swslam target/release/swslam --repeats "$repeats"
