"""The solution methods, one registered :class:`~worker.engine.methods.registry.Method` per module.

Every module of this package but :mod:`~worker.engine.methods.registry` declares one method;
importing the package imports them all, so a new method is a new file here.
"""

from __future__ import annotations

import importlib
import pkgutil

from .registry import DEFAULT, REGISTRY, Method, get, names

__all__ = ["DEFAULT", "REGISTRY", "Method", "get", "names"]

for _info in pkgutil.iter_modules(__path__):
    if _info.name != "registry" and not _info.ispkg:
        importlib.import_module(f"{__name__}.{_info.name}")
