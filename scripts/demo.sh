#!/usr/bin/env bash
# The main job on the embedded default (README, command 1): robosuite's shipped Lift demos are replayed,
# rendered, ingested into a dataset directory, verified and summarised. Extra arguments go to `pipeline demo`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export PATH="$HOME/.local/bin:$PATH"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
exec uv run --locked pipeline demo "$@"
