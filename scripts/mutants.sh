#!/usr/bin/env bash
# Mutation check of model/: one-line mis-wirings, the model tests against each, survivors listed.
# Usage: bash scripts/mutants.sh [--only NAME...] [--report FILE] [--list]   (see scripts/mutants.py)
set -euo pipefail
cd "$(dirname "$0")/.."
export PATH="$HOME/.local/bin:$PATH"
bash scripts/setup.sh
exec uv run --locked python scripts/mutants.py "$@"
