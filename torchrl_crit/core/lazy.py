"""Lazy re-exports: a package-level ``__getattr__`` that imports a name's module on first use."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["lazy_dir", "lazy_exports", "lazy_getattr"]


def lazy_getattr(package: str, names: Mapping[str, str]) -> Callable[[str], Any]:
    """A module ``__getattr__`` resolving ``names[name]`` (a module path) on first access.

    Args:
        package: the package's name, for the error message.
        names: public name -> module that defines it.

    Returns:
        The ``__getattr__`` function to assign in the package's ``__init__``.
    """

    def __getattr__(name: str) -> Any:
        if name in names:
            return getattr(importlib.import_module(names[name]), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__


def lazy_dir(namespace: Mapping[str, Any], names: Mapping[str, str]) -> Callable[[], list[str]]:
    """A module ``__dir__`` listing the lazy names beside the ones already defined.

    ``dir(package)`` (and tab completion) then shows every public name before any is imported.

    Args:
        namespace: the package's ``globals()``.
        names: the lazy names (as given to :func:`lazy_getattr`).
    """

    def __dir__() -> list[str]:
        return sorted({*namespace, *names})

    return __dir__


def lazy_exports(namespace: dict[str, Any], modules: Mapping[str, list[str]]) -> dict[str, str]:
    """Give a package lazy public names: ``__getattr__``, ``__dir__`` and ``__all__`` in one call.

    Args:
        namespace: the package's ``globals()``; names already in its ``__all__`` are kept first.
        modules: module path -> the public names it defines.

    Returns:
        The name -> module map.

    Examples:
        >>> ns = {"__name__": "pkg"}
        >>> names = lazy_exports(ns, {"math": ["sqrt"]})
        >>> ns["__all__"], ns["__getattr__"]("sqrt")(4.0)
        (['sqrt'], 2.0)
    """
    names = {name: module for module, public in modules.items() for name in public}
    namespace["__getattr__"] = lazy_getattr(namespace["__name__"], names)
    namespace["__dir__"] = lazy_dir(namespace, names)
    namespace["__all__"] = [*namespace.get("__all__", []), *names]
    return names
