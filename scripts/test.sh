#!/usr/bin/env bash
# Install everything the tests need and run them: the default suite in .venv, then (with no arguments) the
# POGEMA integration's tests in .venv-pogema (scripts/setup_pogema.sh: POGEMA pins numpy <= 1.26).
#   scripts/test.sh                 both
#   scripts/test.sh [PYTEST ARGS]   the given pytest run in .venv only
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh all,ray,test
if [ "$#" -gt 0 ]; then
  exec .venv/bin/python -m pytest "$@"
fi
status=0
.venv/bin/python -m pytest || status=$?
scripts/setup_pogema.sh >/dev/null
.venv-pogema/bin/python -m pytest tests/test_pogema.py tests/test_pogema_toolbox.py || status=$?
exit "$status"
