"""Blocks of independent work in spawned worker processes, each result kept as it arrives, none lost on a stop.

The long Monte Carlo references (``studies/go2_reference``) run thousands of episodes in blocks,
one seed each, and rewrite their output after every finished block. :func:`run_blocks` is their
loop: on Ctrl-C or SIGTERM it hands over every block that had finished (also those not yet
collected), stops the workers (no orphan keeps simulating) and exits 130 / 143 with how to resume.
"""

from __future__ import annotations

import multiprocessing
import signal
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from typing import Any

from torchrl_crit.core.console import Terminated, sigterm_as_interrupt

__all__ = ["run_blocks"]


def _ignore_sigint() -> None:
    """Workers leave Ctrl-C (sent to the whole process group) to the main process, which stops them."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_blocks(fn: Callable[..., Any], argsets: Sequence[tuple], *, workers: int,
               on_result: Callable[[Any], None], resume_hint: str = "run the same command again") -> None:
    """Run ``fn(*args)`` for every ``args`` of ``argsets`` on ``workers`` spawned processes.

    ``on_result`` gets each result in the order they finish (it saves it, e.g. rewrites the output
    file atomically). On Ctrl-C or SIGTERM, every block that finished is handed to ``on_result``
    first, the pending ones are cancelled, the running ones stopped, and the process exits with
    status 130 (Ctrl-C) or 143 (SIGTERM) and a one-line message ending in ``resume_hint``.

    Args:
        fn: a picklable, module-level function (the workers are spawned).
        argsets: the arguments of each block.
        workers: worker processes (>= 1).
        on_result: called in the main process with each block's result.
        resume_hint: the way on, for the message.

    Raises:
        SystemExit: 130 / 143 on an interrupt (after saving); a worker's exception propagates as it is.
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    handled: set[Future] = set()
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_ignore_sigint)
    futures: list[Future] = []
    with sigterm_as_interrupt():
        try:
            futures = [pool.submit(fn, *args) for args in argsets]
            for future in as_completed(futures):
                result = future.result()
                handled.add(future)
                on_result(result)
        except KeyboardInterrupt as stop:
            for future in futures:  # finished meanwhile, not yet collected: saved, not lost
                if future not in handled and future.done() and not future.cancelled() and future.exception() is None:
                    handled.add(future)
                    on_result(future.result())
            pool.shutdown(wait=False, cancel_futures=True)
            for child in multiprocessing.active_children():  # the running blocks: stopped, not orphaned
                child.terminate()
            for child in multiprocessing.active_children():
                child.join(timeout=10)
            status = stop.status if isinstance(stop, Terminated) else 130
            print(f"{'terminated' if isinstance(stop, Terminated) else 'interrupted'}: {len(handled)} of "
                  f"{len(futures)} blocks done and saved; {resume_hint} (it runs the other blocks)", file=sys.stderr)
            raise SystemExit(status) from None
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
