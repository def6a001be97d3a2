#!/usr/bin/env bash
# Set up (idempotent) and run the main job on the built-in default scenario:
# plan the paper's survey and write the plan, every export and the figure to ./out/.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e .
exec .venv/bin/uav-survey plan --out-dir out "$@"
