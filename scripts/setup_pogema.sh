#!/usr/bin/env bash
# Create (or update) .venv-pogema: POGEMA and its toolbox with the project installed (the pogema extra).
#   scripts/setup_pogema.sh            prints the interpreter's path (.venv-pogema/bin/python)
# POGEMA pins numpy <= 1.26 and pydantic 1, which the main .venv (scripts/setup.sh) does not keep, so the
# integration (scrimp_runtime.integrations.pogema), its tests (tests/test_pogema*.py, run by
# scripts/test.sh) and the POGEMA reference of benchmarks/bench_world.py live in their own environment.
# SCRIMP_PYTHON chooses another interpreter.
set -euo pipefail
cd "$(dirname "$0")/.."
python="${SCRIMP_PYTHON:-python3}"
venv=.venv-pogema

if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
fi
stamp="$venv/.scrimp-installed"
if [ -f "$stamp" ] && [ "$stamp" -nt pyproject.toml ] && [ "$stamp" -nt setup.py ]; then
  echo "$venv/bin/python"
  exit 0  # nothing changed since the last install
fi
"$venv/bin/python" -m pip --disable-pip-version-check --quiet install -e ".[pogema]" "pytest>=8" "pytest-timeout>=2.3"
touch "$stamp"
echo "$venv/bin/python"
