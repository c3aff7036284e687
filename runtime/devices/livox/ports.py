"""The shared UDP ports: one socket per (host, port) per process, datagrams routed by source IP.

Several Mid-360s may send to the same host ports (protocols.md §5), so a port is bound once and each
sensor registers its IP; datagrams from any other address are counted as ``foreign``.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any, Callable, Dict, Tuple

from drivers.udp_link import UdpLink, normalize_ip

log = logging.getLogger("scout.livox")

# -- shared ports ---------------------------------------------------------------------------------


class _PortMux:
    """One bound socket, datagrams routed by source IP; unknown sources counted as foreign."""

    def __init__(self, host: str, port: int, rcvbuf: int, name: str) -> None:
        self.key = (host, port)
        self.routes: Dict[str, Callable[[bytes, Tuple[Any, ...], float], None]] = {}
        self.link = UdpLink(host, port, self._dispatch, rcvbuf=rcvbuf, name=name)
        self.foreign = 0
        self.last_foreign = ""
        self.refs = 0
        self.ready: "asyncio.Future[None]"

    def _dispatch(self, data: bytes, addr: Tuple[Any, ...], recv: float) -> None:
        cb = self.routes.get(addr[0])
        if cb is None:
            try:
                cb = self.routes.get(normalize_ip(addr[0]))
            except ValueError:
                cb = None
        if cb is None:
            self.foreign += 1
            self.last_foreign = f"{addr[0]}:{addr[1]}"
            return
        cb(data, addr, recv)

    @property
    def port(self) -> int:
        la = self.link.local_address
        return int(la[1]) if la else self.key[1]


_MUXES: Dict[Tuple[int, str, int], _PortMux] = {}


async def _acquire(host: str, port: int, rcvbuf: int, name: str, ip: str, cb: Callable[..., None]) -> _PortMux:
    """The process's socket on (host, port), with ``cb`` routed for packets from ``ip``.

    The mux is registered before its socket is opened, so devices starting concurrently share it
    instead of racing to bind the same port.
    """
    loop_id = id(asyncio.get_running_loop())
    key = (loop_id, host, port)
    mux = _MUXES.get(key) if port else None
    if mux is None:
        mux = _PortMux(host, port, rcvbuf, name)
        mux.ready = asyncio.get_running_loop().create_future()
        if port:
            _MUXES[key] = mux
        try:
            await mux.link.open()
        except OSError as e:
            if _MUXES.get(key) is mux:
                del _MUXES[key]
            mux.ready.set_exception(e)
            mux.ready.exception()  # retrieved: waiters re-raise it themselves
            raise
        mux.ready.set_result(None)
    else:
        await asyncio.shield(mux.ready)
    if ip in mux.routes:
        if mux.refs <= 0:
            mux.link.close()
        raise OSError(f"{host}:{port} already receives for {ip} (two devices with the same device_ip?)")
    mux.routes[ip] = cb
    mux.refs += 1
    return mux


def _release(mux: _PortMux, ip: str) -> None:
    mux.routes.pop(ip, None)
    mux.refs -= 1
    if mux.refs <= 0:
        mux.link.close()
        for k, v in list(_MUXES.items()):
            if v is mux:
                del _MUXES[k]
