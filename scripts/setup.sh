#!/usr/bin/env bash
# Create (or update) the project's virtual environment in .venv and install the project into it.
#   scripts/setup.sh [EXTRAS]     e.g. scripts/setup.sh all,test   (default: no extras)
# torch comes as the CPU build on machines without an NVIDIA GPU: it is installed first, pinned, and
# the project's torch range is then already satisfied. Set SCRIMP_TORCH to choose another pin, and
# SCRIMP_PYTHON for another interpreter.
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-}"
python="${SCRIMP_PYTHON:-python3}"
venv=.venv

if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
fi
pip=("$venv/bin/python" -m pip --disable-pip-version-check --quiet)

stamp="$venv/.scrimp-installed-${extras:-core}"
if [ -f "$stamp" ] && [ "$stamp" -nt pyproject.toml ] && [ "$stamp" -nt setup.py ] && [ "$stamp" -nt scrimp_runtime/world/_bfs.c ] && [ "$stamp" -nt scrimp_runtime/world/_keyed.c ] && [ "$stamp" -nt scrimp_runtime/world/_observe.c ] && [ "$stamp" -nt scrimp_runtime/planning/_pibt.c ]; then
  exit 0  # nothing changed since the last install
fi

needs_torch=0
case ",$extras," in *,train,*|*,all,*) needs_torch=1 ;; esac
if [ "$needs_torch" = 1 ] && ! "$venv/bin/python" -c "import torch" 2>/dev/null; then
  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi >/dev/null 2>&1; then
    "${pip[@]}" install "torch${SCRIMP_TORCH:->=2.3,<2.15}"
  else
    # the CPU build: on this project's machines pip finds it in the local wheel folder
    "${pip[@]}" install "torch==${SCRIMP_TORCH:-2.13.0}"
  fi
fi

target="."
[ -n "$extras" ] && target=".[$extras]"
"${pip[@]}" install -e "$target"
touch "$stamp"
