#!/usr/bin/env bash
# Install the runtime and the simulator into .venv and run the main job: the headless validation of
# 16 vehicles in the warehouse, planned by the bundled SCRIMP model (arguments go to `fleet-sim run`).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh sim
exec .venv/bin/fleet-sim run "$@"
