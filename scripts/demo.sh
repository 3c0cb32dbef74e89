#!/usr/bin/env bash
# Install the runtime into .venv and run the main job.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
exec .venv/bin/scrimp-world demo "$@"
