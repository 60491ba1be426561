#!/usr/bin/env bash
# Set up .venv and run the whole check: ruff lint, ruff format check, pytest (browser tests too).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
ruff check .
ruff format --check .
python -m pytest "$@"
