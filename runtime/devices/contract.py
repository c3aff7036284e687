"""The typed device contract: every config ``type`` is one :class:`DeviceType` subclass.

Why a base class and not a module namespace: the registry used to read ``TYPE``/``TYPES``/``Config``/
``run``/``DECODE_NAME``/``ORDER``/``CHAIN`` off modules with ``getattr`` and defaults, so each device
spelled its contract a little differently and a typo only showed at run time. A class states every
field once, with its type and default, and :func:`validate` checks a subclass when the registry
discovers it (in the spirit of python-can's ``BusABC``: one abstract interface, one implementation
per hardware family, found without a hand-written list).

A device type provides:

* ``name`` — the config ``type`` string; also the ``tag`` of ``config`` (checked).
* ``config`` — its :class:`runtime.settings.base.DeviceConfig` subclass.
* ``run(ctx)`` — the supervised coroutine (handles expected failures itself, raises only on bugs).
* ``shutdown(ctx)`` — optional; awaited before cancellation at stop (override to use it).
* ``feeder(ctx)`` — the record/replay entry point ``feed(data, recv, source)`` where it applies
  (None for devices that take no bytes in replay).
* ``twin`` — the name of the emulator device type that exercises this one over real wire bytes
  (on the real type), and ``twin_of`` — the real type's name (on the emulator type).
* ``decode_help`` + ``decoder`` — ``scout decode <name>``: ``decoder`` is the device's decode
  module (a :class:`DecodeCommand`: ``add_decode_args(parser)``, ``decode(args)``,
  ``bench_decode()``); the methods of the same names delegate to it. Declared by ``decode_help``.
* ``bench_decode()`` — optional codec throughput figures for ``scout bench decode``.
* ``order`` — the shutdown group (:mod:`runtime.supervisor` ``ORDER_*``); ``chain`` — a failure
  stops the rover.
"""

from __future__ import annotations

import argparse
from abc import ABC, abstractmethod
from typing import Any, Callable, ClassVar, Dict, List, Optional, Protocol, Type

from runtime.devices.base import DeviceContext
from runtime.settings.base import DeviceConfig
from runtime.supervisor import ORDER_DEVICE

#: What ``feeder(ctx)`` returns: called with each serial chunk / UDP datagram, receive time, source.
Feed = Callable[[bytes, float, str], None]


class DecodeCommand(Protocol):
    """What a device's decode module provides (``runtime/devices/<device>/decode.py``)."""

    def add_decode_args(self, parser: argparse.ArgumentParser) -> None:
        """Arguments of ``scout decode <name>`` beyond INPUT."""

    def decode(self, args: argparse.Namespace) -> int:
        """JSON lines on stdout, a summary on stderr; the exit code."""

    def bench_decode(self) -> Dict[str, Any]:
        """The codec's throughput (messages/s on one core, multiple of the line rate)."""


class DeviceType(ABC):
    """One device type (see the module docstring for the fields). Subclasses are singletons."""

    name: ClassVar[str] = ""
    config: ClassVar[Type[DeviceConfig]] = DeviceConfig
    order: ClassVar[int] = ORDER_DEVICE
    chain: ClassVar[bool] = False
    twin: ClassVar[Optional[str]] = None
    twin_of: ClassVar[Optional[str]] = None
    decode_help: ClassVar[str] = ""
    decoder: ClassVar[Optional[DecodeCommand]] = None

    @abstractmethod
    async def run(self, ctx: DeviceContext) -> None:
        """The device's supervised coroutine."""

    async def shutdown(self, ctx: DeviceContext) -> None:
        """Awaited before cancellation at stop; only used when a subclass overrides it."""

    @property
    def has_shutdown(self) -> bool:
        return type(self).shutdown is not DeviceType.shutdown

    def feeder(self, ctx: DeviceContext) -> Optional[Feed]:
        """The replay entry point, or None when this type takes no recorded bytes."""
        return None

    @property
    def decodes(self) -> bool:
        """Whether ``scout decode <name>`` exists for this type."""
        return bool(self.decode_help)

    def add_decode_args(self, parser: argparse.ArgumentParser) -> None:
        """Arguments of ``scout decode <name>`` beyond INPUT."""
        if self.decoder is not None:
            self.decoder.add_decode_args(parser)

    def decode(self, args: argparse.Namespace) -> int:
        """``scout decode <name>``: JSON lines on stdout, a summary on stderr; the exit code."""
        if self.decoder is None:
            raise NotImplementedError(f"{self.name}: no decode command")
        return self.decoder.decode(args)

    def bench_decode(self) -> Optional[Dict[str, Any]]:
        """Codec throughput for ``scout bench decode`` (None: this type has no codec of its own)."""
        return self.decoder.bench_decode() if self.decoder is not None else None

    def __repr__(self) -> str:
        return f"<device type {self.name}>"



class Twin:
    """Put first in an emulator type's bases (``class LakibeamTwin(Twin, Lakibeam)``): the emulator
    inherits the real type's order, chain, shutdown and feeder, and has no twin and no decode command
    of its own (``scout decode`` is the real type's)."""

    twin: ClassVar[Optional[str]] = None
    decode_help: ClassVar[str] = ""
    decoder: ClassVar[Optional[DecodeCommand]] = None

def validate(dt: DeviceType) -> List[str]:
    """Contract problems of one device type (empty when it is well formed)."""
    cls = type(dt)
    where = f"{cls.__module__}.{cls.__qualname__}"
    out: List[str] = []
    if not isinstance(dt.name, str) or not dt.name:
        return [f"{where}: name must be a non-empty string"]
    if not (isinstance(dt.config, type) and issubclass(dt.config, DeviceConfig)) or dt.config is DeviceConfig:
        out.append(f"{where}: config must be a DeviceConfig subclass")
    elif dt.config.__struct_config__.tag != dt.name:
        out.append(f"{where}: config tag {dt.config.__struct_config__.tag!r} != name {dt.name!r}")
    if not isinstance(dt.order, int) or isinstance(dt.order, bool):
        out.append(f"{where}: order must be an int")
    if not isinstance(dt.chain, bool):
        out.append(f"{where}: chain must be a bool")
    for key in ("twin", "twin_of"):
        v = getattr(dt, key)
        if v is not None and (not isinstance(v, str) or not v):
            out.append(f"{where}: {key} must be a type name or None")
    has_decode = dt.decoder is not None or cls.decode is not DeviceType.decode
    if dt.decodes and not has_decode:
        out.append(f"{where}: decode_help is set but there is no decoder (nor a decode() override)")
    if not dt.decodes and has_decode:
        out.append(f"{where}: a decoder is set but decode_help is empty")
    return out


def validate_table(table: Dict[str, DeviceType]) -> List[str]:
    """Problems across types: twins must name registered types that point back."""
    out: List[str] = []
    for name, dt in table.items():
        out += validate(dt)
        if dt.twin is not None:
            other = table.get(dt.twin)
            if other is None:
                out.append(f"{name}: twin {dt.twin!r} is not a registered device type")
            elif other.twin_of != name:
                out.append(f"{name}: twin {dt.twin!r} has twin_of {other.twin_of!r}")
        if dt.twin_of is not None and dt.twin_of not in table:
            out.append(f"{name}: twin_of {dt.twin_of!r} is not a registered device type")
    return out
