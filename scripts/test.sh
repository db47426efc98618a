#!/usr/bin/env bash
# Install what the tests need and run them: the package with its test and cluster (Ray) extras, and headless
# Chromium for the browser tests where apt-get can install it (they skip, saying why,
# where it is missing).
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v chromium >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
  { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver; } \
    >/dev/null 2>&1 || echo "chromium could not be installed: the browser tests will skip"
fi
python3 -m pip install -q -e ".[test,cluster]"
# TrackEval's metrics for the synthetic tracking evaluation; its declared dependencies would
# replace opencv-python-headless by opencv-python, and its metrics need only numpy and scipy
python3 -m pip install -q --no-deps "trackeval==1.3.0"
python3 -m pytest -q
