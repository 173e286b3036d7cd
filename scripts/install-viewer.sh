#!/usr/bin/env bash
# Installs the Rerun viewer and CLI pinned to the version the recordings are written with
# (rerun-sdk==0.36.3) into a virtual environment, and prints the path of its `rerun`.
#   scripts/install-viewer.sh            # venv at .venv-rerun (or $SWSLAM_VENV)
set -euo pipefail
version=0.36.3
venv="${SWSLAM_VENV:-$(cd "$(dirname "$0")/.." && pwd)/.venv-rerun}"
if [ ! -x "$venv/bin/rerun" ] || ! "$venv/bin/python" -c "import rerun, sys; sys.exit(rerun.__version__ != '$version')" 2>/dev/null; then
  python3 -m venv "$venv" >&2
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check "rerun-sdk==$version" >&2
fi
echo "$venv/bin/rerun"
