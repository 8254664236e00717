#!/usr/bin/env bash
# The test suite (README, command 2; .ci/run calls exactly this). Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export PATH="$HOME/.local/bin:$PATH"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
# tooling first (pyproject.toml: ruff rules, mypy files): a lint, format or type error fails the run
uv run --locked ruff check .
uv run --locked ruff format --check .
uv run --locked mypy
# pytest-xdist: test files spread over TEST_WORKERS processes (default 2; one file's tests and module fixtures
# stay in one process). Measured here: 1.6x on a 260 s subset on 2 cores. `-n 0` among the arguments runs serially.
exec uv run --locked pytest -q -n "${TEST_WORKERS:-2}" --dist loadfile "$@"
