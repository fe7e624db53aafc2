#!/usr/bin/env bash
# Installs drake_mfc and everything it needs on a fresh machine (idempotent).
# Usage: bash scripts/setup.sh
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v dot >/dev/null 2>&1; then
    (apt-get update -qq && apt-get install -y -qq graphviz >/dev/null) \
        || echo "warning: could not install graphviz (needed only by 'drake-mfc graph')" >&2
fi
python3 -m pip install -q --disable-pip-version-check -c constraints.txt -e ".[test]"
