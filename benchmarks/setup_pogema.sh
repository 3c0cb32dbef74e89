#!/usr/bin/env bash
# A separate virtual environment with POGEMA for bench_world.py's reference (POGEMA pins numpy <= 1.26).
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv-pogema/bin/python ] || python3 -m venv .venv-pogema
.venv-pogema/bin/python -m pip --disable-pip-version-check --quiet install "pogema==1.4.0"
echo ".venv-pogema/bin/python"
