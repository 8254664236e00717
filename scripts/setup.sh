#!/usr/bin/env bash
# Installs what the project needs on a fresh machine: uv (if missing) and the locked environment (.venv).
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v uv >/dev/null 2>&1; then
  export PATH="$HOME/.local/bin:$PATH"
  if ! command -v uv >/dev/null 2>&1; then
    echo "[setup] installing uv from PyPI" >&2
    python3 -m pip install --quiet --user uv 2>/dev/null || python3 -m pip install --quiet uv
  fi
fi
echo "[setup] uv sync --locked (one environment: data, model, training, simulation)" >&2
uv sync --locked --quiet
