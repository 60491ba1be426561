#!/usr/bin/env bash
# Install Debian's PostgreSQL server for the PostgreSQL store tests (idempotent).
# The tests start their own throwaway cluster (initdb in a temporary folder, as the `postgres`
# user the package creates when run as root); the package's own cluster is not used.
set -euo pipefail

if compgen -G "/usr/lib/postgresql/*/bin/initdb" > /dev/null && id postgres > /dev/null 2>&1; then
    echo "postgresql already installed: $(ls /usr/lib/postgresql/*/bin/initdb | head -1)"
    exit 0
fi
SUDO=""
if [ "$(id -u)" -ne 0 ]; then
    SUDO="sudo"
fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update
$SUDO apt-get install -y --no-install-recommends postgresql
ls /usr/lib/postgresql/*/bin/initdb
