"""Where device types, tasks, CLI commands and benchmarks are found, without importing any by name.

* **Devices.** Every concrete :class:`runtime.devices.contract.DeviceType` subclass defined in a
  module under :mod:`runtime.devices` (packages are walked recursively) is one device type; the
  registry instantiates it once and validates the contract (:func:`runtime.devices.contract.validate`).
* **Tasks.** Each module in :mod:`runtime.tasks` has ``build(app) -> list[TaskSpec]``.
* **Commands.** Each module in :mod:`runtime.commands` has ``NAME``, ``HELP`` and
  ``register(parser)`` (adds arguments and sets ``func``).
* **Benchmarks.** Each module in :mod:`runtime.bench` has ``NAME``, ``BUDGET`` and ``run(args) -> dict``.

Discovery walks the package folders, so a new module is picked up without editing a list.
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import types
from functools import lru_cache
from typing import Dict, List

from runtime.devices.contract import DeviceType, validate_table

_SKIP = {"base", "common"}


def _modules(package: str) -> List[types.ModuleType]:
    pkg = importlib.import_module(package)
    out = []
    for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda i: i.name):
        if info.name.startswith("_") or info.name in _SKIP:
            continue
        out.append(importlib.import_module(f"{package}.{info.name}"))
    return out


def _walk(package: str) -> None:
    """Import every module under ``package`` so that its DeviceType subclasses exist."""
    pkg = importlib.import_module(package)
    for info in pkgutil.walk_packages(pkg.__path__, prefix=f"{package}."):
        if info.name.rsplit(".", 1)[-1].startswith("_"):
            continue
        importlib.import_module(info.name)


def _concrete(cls: type) -> List[type]:
    out = []
    for sub in cls.__subclasses__():
        if not inspect.isabstract(sub) and sub.__dict__.get("name"):
            out.append(sub)
        out += _concrete(sub)
    return out


@lru_cache(maxsize=None)
def _device_table() -> Dict[str, DeviceType]:
    _walk("runtime.devices")
    table: Dict[str, DeviceType] = {}
    for cls in _concrete(DeviceType):
        if not cls.__module__.startswith("runtime.devices."):
            continue  # e.g. a test's own subclass
        dt = cls()
        if dt.name in table:
            raise RuntimeError(f"device type {dt.name!r} defined twice ({cls.__module__}, {type(table[dt.name]).__module__})")
        table[dt.name] = dt
    problems = validate_table(table)
    if problems:
        raise RuntimeError("device contract: " + "; ".join(problems))
    return table


def device_types() -> List[str]:
    """Every config ``type`` string known to this installation, sorted."""
    return sorted(_device_table())


def device(type_name: str) -> DeviceType:
    """The :class:`DeviceType` of one config ``type``."""
    try:
        return _device_table()[type_name]
    except KeyError:
        raise KeyError(f"unknown device type {type_name!r} (known: {', '.join(device_types())})") from None


def task_modules() -> List[types.ModuleType]:
    """Every task module; each must offer ``build(app)`` (helpers a task uses live in its package or
    elsewhere in runtime/, never loose in runtime/tasks)."""
    mods = _modules("runtime.tasks")
    bad = [m.__name__ for m in mods if not callable(getattr(m, "build", None))]
    if bad:
        raise TypeError(f"task modules without build(app): {', '.join(bad)}")
    return mods


def command_modules() -> List[types.ModuleType]:
    return _modules("runtime.commands")


def bench_modules() -> Dict[str, types.ModuleType]:
    return {m.NAME: m for m in _modules("runtime.bench") if hasattr(m, "NAME")}
