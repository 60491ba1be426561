#!/usr/bin/env bash
# Set up .venv and run the whole check: ruff lint, ruff format check, pytest (browser tests too)
# on two workers (pytest-xdist; see tests/conftest.py for how modules are scheduled).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh dev
. .venv/bin/activate
ruff check .
ruff format --check .
python -m pytest -n 2 --dist loadscope --no-loadscope-reorder "$@"
