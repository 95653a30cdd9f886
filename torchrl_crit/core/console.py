"""Exit statuses of the console scripts (``crit-evolve``, ``crit-eval``, ``crit-trials``, the study scripts)."""

from __future__ import annotations

import contextlib
import signal
import sys
from collections.abc import Iterator

__all__ = ["Terminated", "exit_status", "sigterm_as_interrupt"]


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread as an interrupt (so that the code Ctrl-C runs, runs); exit 143."""

    status = 128 + signal.SIGTERM


def _terminated(signum: int, frame: object) -> None:
    raise Terminated(f"signal {signum}")


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`Terminated` (a ``KeyboardInterrupt``) instead of killing the
    process outright, so a script saves what it finished before it ends (``kill``, ``timeout``, a batch
    system's stop); the previous handler comes back after the block. Main thread only.
    """
    previous = signal.signal(signal.SIGTERM, _terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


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
