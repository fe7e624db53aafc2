#!/usr/bin/env bash
# Installs drake_mfc and everything it needs on a fresh machine (idempotent).
# Usage: bash scripts/setup.sh
set -euo pipefail
cd "$(dirname "$0")/.."
need=()
command -v dot >/dev/null 2>&1 || need+=(graphviz)           # drake-mfc graph -o .svg/.png
command -v chromium >/dev/null 2>&1 || need+=(chromium)      # the test that renders replay.html headless
t0=$SECONDS
if [ ${#need[@]} -gt 0 ]; then
    echo "setup: apt: installing ${need[*]} (a minute or two on a fresh machine)" >&2
    (apt-get update -qq && apt-get install -y -qq "${need[@]}" >/dev/null) \
        || echo "warning: could not install ${need[*]} (graph drawing / the headless replay test)" >&2
fi
# into whichever python3 comes first on PATH: an activated virtual environment's, else the system's
echo "setup: installing drake_mfc into $(python3 -c 'import sys; print(sys.prefix)') ($(python3 -V 2>&1)); on a" \
     "fresh machine pip fetches drake, torch (CPU) and the rest for 3-4 minutes: each package is named as" \
     "it comes" >&2
# one line a package pip fetches or installs, so a long install is seen to move (pip -q said nothing for minutes)
python3 -m pip install --disable-pip-version-check --progress-bar off -c constraints.txt -e ".[test]" \
    | awk '/^(Collecting|Installing collected|Successfully installed)/ { print "setup: pip: " substr($0, 1, 160); fflush() }' >&2
echo "setup: done in $((SECONDS - t0)) s" >&2
