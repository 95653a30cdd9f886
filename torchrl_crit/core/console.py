"""Exit statuses of the console scripts (``crit-evolve``, ``crit-eval``, ``crit-trials``)."""

from __future__ import annotations

import sys

__all__ = ["exit_status"]


def exit_status(stop: SystemExit) -> int:
    """The status a console script ends with for ``stop``: 2 for a message of ours, else the code it carries.

    A ``SystemExit("what was wrong and how to fix it")`` is a user's error: its message goes to stderr, without
    a traceback, and the status is 2 (argparse's own usage errors already carry 2; ``--help`` carries 0).

    Examples:
        >>> exit_status(SystemExit(0)), exit_status(SystemExit(None)), exit_status(SystemExit(2))
        (0, 0, 2)
    """
    if isinstance(stop.code, str):
        print(stop.code, file=sys.stderr)
        return 2
    return 0 if stop.code is None else int(stop.code)
