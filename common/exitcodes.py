"""Exit codes shared by every command of the project (docs/cli.md, "Exit codes").

    0   OK         the command did what was asked
    1   FAILED     it ran and did not succeed: `pipeline verify` found problems, training diverged, a stage or
                   an evaluation failed
    2   BAD_INPUT  the command line, an option value, a config field or an input file is wrong (the message
                   names the file, record and key)
    75  BUSY       the output directory is being written by another run (EX_TEMPFAIL: retry when it is done;
                   the message names the holder's pid and host)

Under torchrun the launcher exits 1 whenever a worker fails; the worker's own code is in torchrun's report.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

OK, FAILED, BAD_INPUT, BUSY = 0, 1, 2, 75


class BadInput(SystemExit):
    """Raised by a command for bad input; `run_entry` prints "error: <message>" and exits BAD_INPUT. A
    SystemExit, so in-process callers that do not go through run_entry still stop."""

    def __init__(self, message: str) -> None:
        super().__init__(message)


class OutputLockError(RuntimeError):
    """Another process is writing the same output directory (exit BUSY; raised by pipeline.fsutil.OutputLock)."""


def run_entry(main: Callable[[list[str] | None], Any], argv: list[str] | None = None) -> int:
    """Run a command's `main(argv)` and map its outcome to the exit codes above."""
    try:
        main(argv)
    except BadInput as e:
        print(f"error: {e}", file=sys.stderr)
        return BAD_INPUT
    except OutputLockError as e:
        print(f"error: {e}", file=sys.stderr)
        return BUSY
    return OK
