#!/usr/bin/env bash
# Set up .venv (core packages only) and run the main job on the embedded defaults.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
dip-rl train "$@"
