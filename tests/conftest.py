import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault("MUJOCO_GL", "egl")


def shared_path(*parts: str) -> Path:
    """A path under ../shared; skip (or fail under CI=true) when the folder is absent."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        msg = f"{path} is absent (the project's shared fixtures folder, expected beside the repository)"
        if os.environ.get("CI") == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return path


@pytest.fixture
def run_cli():
    """Run `pipeline ...` in-process; returns (exit code, stdout, stderr)."""
    from pipeline.cli import main

    def _run(*argv: str, capsys=None):
        return main([str(a) for a in argv])

    return _run
