"""The one shape of every sans-IO codec in ``drivers/``: :class:`Codec`.

Why one shape: the codecs grew five calling conventions (``feed -> list``, ``feed -> int`` plus
``take()``, ``feed -> bool`` plus ``drain()``, ``feed -> None`` plus ``events()``, a bare function),
so every caller (device feeders, ``scout decode``, benchmarks, tests) had to know which one it held.
Now:

* ``feed(data, recv) -> list`` takes the bytes of one read (serial chunk, UDP datagram, I²C block,
  input_event records) and the host receive time (s), and returns every message those bytes
  completed, oldest first. Nothing is kept back for a later call to collect: what ``feed`` returns is
  all there is. Codecs never read a clock; ``recv`` is the only time they know.
* ``counters() -> dict[str, int]`` returns cumulative progress and rejection counters (what status
  and ``scout decode`` summaries show). Names are the codec's own; every value is an int.
* ``flush(recv) -> list`` (only :class:`FlushingCodec`) emits what a codec held back waiting for
  more input (a partial scan or frame) at the end of a stream or after a silence; ``recv`` is the
  time to use as the receive time of what it emits.

Codecs stay sans-IO: no sockets, files, threads or clocks; the transports in ``drivers/*_link.py``
and the device wiring in ``runtime/devices`` do the I/O and call ``feed``.
"""

from __future__ import annotations

from typing import Dict, List, Protocol, TypeVar, runtime_checkable

Msg = TypeVar("Msg", covariant=True)


@runtime_checkable
class Codec(Protocol[Msg]):
    """Bytes + receive time in, messages out (see the module docstring)."""

    def feed(self, data: bytes, recv: float) -> List[Msg]:
        """Every message ``data`` completed, oldest first."""
        ...

    def counters(self) -> Dict[str, int]:
        """Cumulative progress and rejection counters."""
        ...


@runtime_checkable
class FlushingCodec(Codec[Msg], Protocol[Msg]):
    """A codec that holds messages back until more input shows they are complete."""

    def flush(self, recv: float) -> List[Msg]:
        """Emit what is held back (end of stream, silence)."""
        ...
