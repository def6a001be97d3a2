#!/usr/bin/env bash
# Set up (idempotent) and run the main job on the built-in default scenario (the paper's):
# plan the survey and write the plan, every export and the figure to ./out/, then fly it in the
# closed-loop simulator (ArduPlane-like guidance, simulated sensor and tracker, the autonomy) and
# print the flight report. No autopilot and no network needed.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e .
.venv/bin/uav-survey plan --out-dir out "$@"
exec .venv/bin/uav-survey simulate --plot out/dtu-paper-flight.png "$@"
