#!/usr/bin/env bash
# Installs drake_mfc and everything it needs on a fresh machine (idempotent).
# Usage: bash scripts/setup.sh
set -euo pipefail
cd "$(dirname "$0")/.."
need=()
command -v dot >/dev/null 2>&1 || need+=(graphviz)           # drake-mfc graph -o .svg/.png
command -v chromium >/dev/null 2>&1 || need+=(chromium)      # the test that renders replay.html headless
if [ ${#need[@]} -gt 0 ]; then
    (apt-get update -qq && apt-get install -y -qq "${need[@]}" >/dev/null) \
        || echo "warning: could not install ${need[*]} (graph drawing / the headless replay test)" >&2
fi
# into whichever python3 comes first on PATH: an activated virtual environment's, else the system's
echo "setup: installing drake_mfc into $(python3 -c 'import sys; print(sys.prefix)') ($(python3 -V 2>&1))" >&2
python3 -m pip install -q --disable-pip-version-check -c constraints.txt -e ".[test]"
