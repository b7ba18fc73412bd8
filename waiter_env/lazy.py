"""Package attributes that load on first use (PEP 562), so that importing a package, or
``waiter --help``, does not import the simulator, CasADi or torch behind its names."""
from __future__ import annotations

import importlib
from collections.abc import Callable


def lazy_exports(package: str, exports: dict[str, str]) -> Callable[[str], object]:
    """A module ``__getattr__`` for ``package``: ``exports`` maps each public name to the module,
    relative to the package (``".problem"``, ``"..errors"``), that defines it."""

    def __getattr__(name: str):
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module, package), name)
        setattr(importlib.import_module(package), name, value)
        return value

    return __getattr__


def exports_of(modules: dict[str, tuple[str, ...]]) -> dict[str, str]:
    """``lazy_exports``' map from ``{module: names}``."""
    return {name: module for module, names in modules.items() for name in names}
