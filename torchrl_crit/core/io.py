"""Atomic file writes: write to a temporary file beside the target, then rename.

A crash or a bad input never leaves a half-written checkpoint, manifest or report on disk:
the target either keeps its old content or holds the complete new one. The file gets the
permissions a plain ``open(path, "w")`` would give it (the old file's where one is replaced, else
``0o666`` less the umask), not ``tempfile``'s private ``0o600``.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

__all__ = ["atomic_path", "atomic_torch_save", "atomic_write_json", "atomic_write_text", "unwritable_reason"]


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` if the block succeeds.

    Args:
        path: the final destination; its parent folder is created if missing.

    Yields:
        A temporary path in the same folder (same filesystem, so the rename is atomic). The block
        writes a file there; on success it takes :func:`_plain_file_mode` before the rename.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, _plain_file_mode(path))
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def _plain_file_mode(path: Path) -> int:
    """The mode ``open(path, "w")`` would leave: the existing file's, else ``0o666 & ~umask``."""
    try:
        return path.stat().st_mode & 0o7777
    except FileNotFoundError:
        umask = os.umask(0)  # the only portable way to read the umask is to set it and put it back
        os.umask(umask)
        return 0o666 & ~umask


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically and return the path."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def atomic_write_json(path: str | os.PathLike, obj: Any, *, indent: int = 2) -> Path:
    """Serialise ``obj`` as JSON (fails before touching ``path`` if it cannot) and write it."""
    text = json.dumps(obj, indent=indent, sort_keys=False, allow_nan=True)
    return atomic_write_text(path, text + "\n")


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` to ``path`` atomically and return the path."""
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
    return Path(path)


def unwritable_reason(path: str | os.PathLike) -> str | None:
    """Why ``path`` cannot be written as a file by :func:`atomic_path` (``None``: it can), checked before work.

    Examples:
        >>> import tempfile
        >>> folder = tempfile.mkdtemp()
        >>> unwritable_reason(Path(folder) / "new" / "result.json") is None  # missing folders are created
        True
        >>> unwritable_reason(folder).endswith("is a folder: name a file in it")
        True
    """
    path = Path(path)
    if path.is_dir():
        return f"{path} is a folder: name a file in it"
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        return f"{parent} is a file, not a folder"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"no permission to write in {parent}"
    return None

