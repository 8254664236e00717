import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ARTIFACTS = (
    REPO / "tests" / "artifacts"
)  # reference data kept in the repository (copied from the shared fixtures)
sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault("MUJOCO_GL", "egl")


def artifact(*parts: str) -> Path:
    """A reference file under tests/artifacts; a missing one fails the test (never a skip)."""
    path = ARTIFACTS.joinpath(*parts)
    if not path.exists():
        pytest.fail(f"{path} is absent: the repository's test artifacts are incomplete")
    return path


@pytest.fixture
def run_cli():
    """Run `pipeline ...` in-process; returns (exit code, stdout, stderr)."""
    from pipeline.cli import main

    def _run(*argv: str, capsys=None):
        return main([str(a) for a in argv])

    return _run
