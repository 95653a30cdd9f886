"""A recipe's actors from checkpoint files: read safely, and refused with a clear message if of another layout.

``crit-evolve`` checks the recipe's baseline with :func:`load_actor` before anything runs (a missing
file, a file of another kind, or a network other than ``env.actor_hidden`` says so there, not after
the baseline's Monte Carlo); ``crit-eval`` loads ``--policy`` and the loop its rounds' policies with it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["load_actor", "read_checkpoint"]


def read_checkpoint(path: str | Path, what: str) -> dict[str, Any]:
    """The dict a checkpoint file holds, loaded with ``weights_only=True`` (safe for a file from elsewhere).

    Args:
        path: the file.
        what: what it should hold (``"policy"``, ``"criticality"``), for the messages.

    Raises:
        ValueError: the file is missing, is not a torch checkpoint, or holds no dict (saying what it holds).
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no {what} checkpoint at {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unreadable file: what it is, never "try weights_only=False"
        detail = str(err).splitlines()[0][:200] if str(err) else "no detail"
        if "weights_only" in detail:  # torch's advice to unpickle arbitrary objects: unsafe for a file from elsewhere
            detail = "not a file torch.save wrote, or one holding objects other than tensors and plain containers"
        raise ValueError(f"{path} is not a torch checkpoint a {what} can be read from "
                         f"({type(err).__name__}: {detail})") from None
    if not isinstance(state, dict):
        raise ValueError(f"{path} holds a {type(state).__name__}, not a {what} checkpoint (a dict of "
                         "tensors, as torch.save(module.state_dict()) or the loop's checkpoints write)")
    return state


def load_actor(domain: Any, env: Any, path: str | Path) -> Any:
    """The domain's actor with the weights of ``path``: a recipe baseline (``{"actor": ..., "config": ...}``)
    or a run's ``policy_*.pt`` (the state dict itself).

    Args:
        domain: builds the actor (``make_actor(env.actor_hidden)``).
        env: the recipe's ``env`` group (``actor_hidden``; ``task_heads`` where the domain has it).
        path: the checkpoint.

    Raises:
        ValueError: the file cannot be read, or holds an actor of another layout (the widths, the
            task heads), saying which setting to change.
    """
    state = read_checkpoint(path, "policy")
    heads = state.get("config", {}).get("task_heads") if isinstance(state.get("config"), dict) else None
    if heads is not None and bool(heads) != bool(getattr(domain, "task_heads", False)):
        raise ValueError(f"{path} has {'one network per task' if heads else 'one shared network'} but "
                         f"env.task_heads={bool(getattr(domain, 'task_heads', False))}: set "
                         f"env.task_heads={str(bool(heads)).lower()} (or point env.baseline at another checkpoint)")
    hidden = list(env.actor_hidden)
    actor = domain.make_actor(tuple(hidden))
    try:
        actor.load_state_dict(state.get("actor", state))
    except (RuntimeError, TypeError, AttributeError, KeyError) as err:
        lines = [line.strip() for line in str(err).splitlines() if line.strip()] or [type(err).__name__]
        raise ValueError(f"{path} is not an actor of this env with env.actor_hidden={hidden}"
                         + (f", env.task_heads={bool(env.task_heads)}" if getattr(env, "task_heads", None) is not None
                            else "")
                         + f" ({lines[min(1, len(lines) - 1)][:240]}): set env.actor_hidden to the checkpoint's "
                           "widths, or train a baseline for these env settings") from None
    return actor
