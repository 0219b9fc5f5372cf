#!/usr/bin/env bash
# Create .venv with Python 3.12 and install the locked dependencies plus this project (editable).
# Idempotent: a second run only checks. Needs Python 3.12 (python3.12, or pyenv's 3.12.x).
set -euo pipefail
cd "$(dirname "$0")/.."

find_python() {
  for cand in "${PYTHON:-}" python3.12 "$HOME/.pyenv/versions/3.12.1/bin/python"; do
    [ -n "$cand" ] || continue
    if "$cand" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' 2>/dev/null; then
      echo "$cand"; return 0
    fi
  done
  if command -v pyenv >/dev/null; then
    local v; v=$(pyenv versions --bare | grep -E '^3\.12' | tail -1 || true)
    [ -n "$v" ] && { echo "$(pyenv root)/versions/$v/bin/python"; return 0; }
  fi
  echo "error: Python 3.12 not found (install it, or set PYTHON=/path/to/python3.12)" >&2
  return 1
}

if [ ! -x .venv/bin/python ]; then
  PY=$(find_python)
  echo "creating .venv with $PY"
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --disable-pip-version-check uv
# The lock pins every package (torch's PyPI wheel is the CUDA build: about 6 GB, ~3 min).
# Bytecode is compiled here, once: uv does not by default, and where PYTHONDONTWRITEBYTECODE is
# set (this machine) every process would compile torch, transformers and lerobot from source
# again (the imports of `serve` took 22 s of CPU instead of 9).
.venv/bin/python -m uv pip install -q --compile-bytecode --python .venv/bin/python \
  -r requirements.lock
.venv/bin/python -m uv pip install -q --python .venv/bin/python --no-deps -e .
# Our tasks as a LeRobot env plugin (lerobot imports distributions named lerobot_env_*):
.venv/bin/python -m uv pip install -q --python .venv/bin/python --no-deps \
  -e plugins/lerobot_env_so100_tabletop
echo "installed: $(.venv/bin/smolvla-playground --help | head -1)"
