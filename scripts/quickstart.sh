#!/usr/bin/env bash
# Set up (idempotent) and run the main job on the built-in default scenario (the paper's):
# plan the survey and write the plan, every export and the figure to ./out/; fly it in the
# in-process closed-loop simulator (flight figure in ./out/); then fly it through the whole
# stack -- the ArduPlane emulator, the simulated sensor feed and the daemon as separate
# processes over MAVLink and a loopback Zenoh peer -- and print the flight report when the
# mission ends (about 4 minutes at 1x). No autopilot and no network needed.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e .
.venv/bin/uav-survey plan --out-dir out "$@"
.venv/bin/uav-survey simulate --plot out/dtu-paper-flight.png "$@"
exec .venv/bin/uav-survey sitl "$@"
