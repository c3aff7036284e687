"""Optional extras: import a dependency that only some commands need, or say in one line which
extra to install (``pip install 'scout[ros]'``). The core install stays the six run-time packages."""

from __future__ import annotations

import importlib
from types import ModuleType

#: extra name -> the modules it provides (the first one is imported to test for it)
EXTRAS = {"ros": ("rosbags",), "foxglove": ("foxglove",)}


class MissingExtra(RuntimeError):
    """A command needs an extra that is not installed; ``str()`` is the one line to show."""


def need(module: str, extra: str, what: str) -> ModuleType:
    """``importlib.import_module(module)``, or :class:`MissingExtra` naming the extra for ``what``."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise MissingExtra(f"{what} needs the '{extra}' extra: pip install 'scout[{extra}]' ({e})") from None
