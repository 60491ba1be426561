#!/usr/bin/env bash
# Install Debian's chromium for the labeler's browser tests (idempotent).
# The tests drive it with Python Playwright via executable_path=/usr/bin/chromium;
# never run `playwright install` (it downloads its own browser builds).
set -euo pipefail

if [ -x /usr/bin/chromium ]; then
    echo "chromium already installed: $(/usr/bin/chromium --version 2>/dev/null || echo unknown)"
    exit 0
fi
SUDO=""
if [ "$(id -u)" -ne 0 ]; then
    SUDO="sudo"
fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update
$SUDO apt-get install -y --no-install-recommends chromium
/usr/bin/chromium --version
