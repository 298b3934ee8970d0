#!/usr/bin/env bash
# Set up a venv with the runtime dependencies only and run the built-in demo (a simulated bedroom, no camera).
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/pip install -q --disable-pip-version-check -e .
exec .venv/bin/nocturne demo "$@"
