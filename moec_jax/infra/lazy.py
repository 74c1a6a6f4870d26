"""Lazy package attributes (PEP 562): a package lists its public names and the modules that define them,
and importing the package loads none of them; each is imported on first use.  So ``import moec_jax`` or
``from moec_jax.core import route`` costs only what it uses, and no package import starts XLA."""
from __future__ import annotations

import importlib
from typing import Callable, Iterable


def attach(package: str, names: dict[str, str], modules: Iterable[str] = ()) -> tuple[Callable, Callable, list[str]]:
    """``(__getattr__, __dir__, __all__)`` for ``package``.  ``names``: public name -> defining module
    (``"module:attr"`` where the attribute has another name there); ``modules``: sub-modules reachable as
    attributes (``package.memory``).  A resolved name is cached in the package's namespace."""
    modules = tuple(modules)

    def __getattr__(name: str):
        if name in modules:
            return importlib.import_module(f"{package}.{name}")
        if name in names:
            module, _, attr = names[name].partition(":")
            value = getattr(importlib.import_module(module), attr or name)
            setattr(importlib.import_module(package), name, value)
            return value
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__():
        return sorted(set(vars(importlib.import_module(package))) | set(names) | set(modules))

    return __getattr__, __dir__, sorted(names)
