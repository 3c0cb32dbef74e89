#!/usr/bin/env bash
# Install everything the tests need into .venv and run the default test suite.
#   scripts/test.sh [PYTEST ARGS...]
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh all,ray,test
exec .venv/bin/python -m pytest "$@"
