#!/usr/bin/env bash
# Create .venv (if missing) and install dip-rl into it. Safe to re-run.
#   bash scripts/setup.sh        the core packages only: what `dip-rl train` and `dip-rl label` import
#   bash scripts/setup.sh dev    the test tools and every optional extra the suite exercises
set -euo pipefail
cd "$(dirname "$0")/.."
EXTRAS="${1:-}"
PYTHON="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
. .venv/bin/activate
# torch first, pinned: the CPU build of 2.13.0 is on this machine's local package index.
python -c "import torch" 2>/dev/null || pip install --quiet torch==2.13.0
if [ -n "$EXTRAS" ]; then
    pip install --quiet -e ".[$EXTRAS]"
else
    pip install --quiet -e .
fi
