"""The run directory: the loop's only state.

Layout: ``config.yaml`` (the composed config), ``state.json`` (completed units, in order),
``metrics.jsonl`` (one record per completed unit), ``timings.json`` (wall seconds per unit, kept apart
so that a resumed run's metrics equal an uninterrupted one's), ``checkpoints/`` (criticality and policy
weights), ``rollouts/`` (episode records as memory-mapped tensordicts), ``eval/`` (per-episode
outcomes), ``report.md`` and ``plots/``. A unit writes its outputs first and is marked complete
last (atomically), so a run killed anywhere resumes at the first incomplete unit without losing
or duplicating data; units are seeded, so a resumed run reproduces an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_crit.core.io import atomic_torch_save, atomic_write_json, atomic_write_text

__all__ = ["CorruptRunState", "RunDir", "RunDirInUse"]


class CorruptRunState(RuntimeError):
    """``state.json`` of a run directory cannot be read."""


class RunDirInUse(RuntimeError):
    """Another process holds the run directory's lock."""


class RunDir:
    """Access to a run directory (see the module docstring).

    Args:
        path: the folder (created).
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        for sub in ("checkpoints", "rollouts", "eval", "plots"):
            (self.path / sub).mkdir(parents=True, exist_ok=True)

    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """Hold the run directory exclusively (``fcntl.flock`` on ``.lock``, which records the holder's PID).

        The lock goes with the process (a killed run leaves no stale lock); the file stays.

        Raises:
            RunDirInUse: another process holds it (the message names its PID).
        """
        fd = os.open(self.path / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise RunDirInUse(f"{self.path} is in use by another process (PID {holder}): wait for it to finish, "
                              f"stop it, or pass another --run-dir") from None
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, str(os.getpid()).encode(), 0)
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    # -- units ------------------------------------------------------------------------------
    @property
    def state_file(self) -> Path:
        return self.path / "state.json"

    @property
    def previous_state_file(self) -> Path:
        """The state before the last completed unit (``state.json.prev``)."""
        return self.path / "state.json.prev"

    def completed(self) -> list[str]:
        """Names of the completed units, in completion order.

        Raises:
            CorruptRunState: if ``state.json`` is not a valid state (with the path and the ways on).
        """
        if not self.state_file.exists():
            return []
        try:
            completed = json.loads(self.state_file.read_text())["completed"]
            if not isinstance(completed, list) or not all(isinstance(u, str) for u in completed):
                raise TypeError("'completed' is not a list of unit names")
        except (ValueError, KeyError, TypeError) as err:
            raise CorruptRunState(
                f"{self.state_file} is corrupted ({type(err).__name__}: {err}). Ways on: restore the state "
                f"before the last unit with `cp {self.previous_state_file} {self.state_file}` and --resume "
                f"(that unit runs again), or delete {self.state_file} to run every unit again"
            ) from None
        return list(completed)

    def is_done(self, unit: str) -> bool:
        return unit in self.completed()

    def mark_done(self, unit: str, metrics: dict[str, Any] | None = None) -> None:
        """Append the unit's metrics record, then mark it complete (the commit point)."""
        done = self.completed()
        if unit in done:
            return
        if metrics is not None:
            records = [r for r in self.metrics() if r.get("unit") != unit]  # drop a half-written twin
            records.append({"unit": unit, **metrics})
            atomic_write_text(self.path / "metrics.jsonl", "".join(json.dumps(r) + "\n" for r in records))
        if self.state_file.exists():  # the way back should state.json ever be damaged
            atomic_write_text(self.previous_state_file, self.state_file.read_text())
        atomic_write_json(self.state_file, {"completed": [*done, unit]})

    @property
    def timings_file(self) -> Path:
        return self.path / "timings.json"

    def record_seconds(self, unit: str, seconds: float) -> None:
        """Store the wall seconds ``unit`` took (``timings.json``; a unit run again replaces its time)."""
        atomic_write_json(self.timings_file, {**self.timings(), unit: float(seconds)})

    def timings(self) -> dict[str, float]:
        """Wall seconds per unit that ran in this folder (units of an interrupted attempt are not there)."""
        return json.loads(self.timings_file.read_text()) if self.timings_file.exists() else {}

    def metrics(self) -> list[dict[str, Any]]:
        """All metrics records."""
        path = self.path / "metrics.jsonl"
        if not path.exists():
            return []
        records = []
        for number, line in enumerate(path.read_text().splitlines(), start=1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
                if not isinstance(record, dict):
                    raise TypeError("a record is a JSON object")
            except (ValueError, TypeError) as err:  # written whole and atomically: damaged from outside
                raise CorruptRunState(
                    f"{path} line {number} is not a unit's record ({type(err).__name__}: {err}); crit-evolve writes "
                    f"the file whole, so it was damaged from outside. Ways on: restore it, or delete that line and "
                    f"remove its unit from {self.state_file}'s \"completed\" list so that the unit runs again on "
                    "--resume, or start a fresh --run-dir"
                ) from None
            records.append(record)
        return records

    def metric(self, unit: str) -> dict[str, Any]:
        """The record of ``unit``."""
        for record in self.metrics():
            if record.get("unit") == unit:
                return record
        raise KeyError(f"no metrics for unit {unit!r} in {self.path}")

    # -- artefacts --------------------------------------------------------------------------
    def save_rollouts(self, name: str, steps: TensorDictBase) -> Path:
        """Store episode steps as a memory-mapped tensordict (written aside, then renamed)."""
        final = self.path / "rollouts" / name
        staging = final.with_name(f".{name}.partial")
        for folder in (staging, final):
            if folder.exists():
                shutil.rmtree(folder)
        steps.memmap(staging)
        os.replace(staging, final)
        return final

    def load_rollouts(self, name: str) -> TensorDictBase:
        return TensorDict.load_memmap(self.path / "rollouts" / name)

    def save_tensors(self, name: str, tensors: dict[str, torch.Tensor]) -> Path:
        return atomic_torch_save(tensors, self.path / "eval" / f"{name}.pt")

    def load_tensors(self, name: str) -> dict[str, torch.Tensor]:
        return torch.load(self.path / "eval" / f"{name}.pt", weights_only=True)

    def checkpoint(self, name: str) -> Path:
        return self.path / "checkpoints" / name
