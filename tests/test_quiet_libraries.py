"""Library notes that say nothing to our users are silenced at our entry points, and only those."""

from __future__ import annotations

import os
import subprocess
import sys

from conftest import REPO

NOISE = (
    "No private macro file found",
    "It is recommended to use a private macro file",
    "setup_macros.py",
    "SyntaxWarning",
)


def _stderr(code: str) -> str:
    env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONDONTWRITEBYTECODE": "1"}  # uncached: the warning fires
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr
    return proc.stderr


def test_robosuite_import_notes_are_dropped_and_its_other_warnings_kept():
    plain = _stderr("import robosuite")
    assert all(n in plain for n in NOISE), plain  # what a bare import prints (the test's control)
    quiet = _stderr(
        "from common.libero_offline import setup_libero\n"
        "setup_libero(render=False)\n"
        "import robosuite\n"
        "from robosuite.utils.log_utils import ROBOSUITE_DEFAULT_LOGGER\n"
        "ROBOSUITE_DEFAULT_LOGGER.warning('a real robosuite warning')\n"
        "import pipeline.sources.robosuite.replay\n"
    )
    assert not [n for n in NOISE if n in quiet], quiet
    assert "a real robosuite warning" in quiet
