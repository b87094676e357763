#!/usr/bin/env bash
# Creates .venv with Python 3.12 if it is missing and installs the project into it (idempotent:
# it reinstalls only when pyproject.toml changed). Used by `make run` and `make test`.
set -euo pipefail
cd "$(dirname "$0")/.."
find_python() {
  for c in "${PYTHON:-}" python3.12 "$HOME/.pyenv/versions/3.12"*/bin/python3.12 /usr/local/bin/python3.12 /usr/bin/python3.12; do
    [ -n "$c" ] || continue
    if "$c" -c 'import sys; assert sys.version_info[:2] == (3, 12)' >/dev/null 2>&1; then echo "$c"; return 0; fi
  done
  echo "error: Python 3.12 not found; install it or set PYTHON=/path/to/python3.12" >&2
  return 1
}
if [ ! -x .venv/bin/python ]; then
  py=$(find_python)
  echo "creating .venv with $py" >&2
  "$py" -m venv .venv
  .venv/bin/python -m pip install -q --upgrade pip
fi
stamp=.venv/.hclsm-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "installing hclsm and its stack into .venv (torch 2.11, lerobot[pusht] 0.6.1, gym-pusht 0.1.8, ...)" >&2
  .venv/bin/python -m pip install -q -e ".[dev]"
  touch "$stamp"
fi
