"""The control client on the asyncio loop (:class:`ControlChannel`: awaited requests, writes and
inquiries) and sensor :func:`discover`; both send go through whatever ``sendto`` it is given."""

from __future__ import annotations

import asyncio
from typing import Callable, Dict, List, Optional, Sequence, Tuple

from drivers.livox_control.client import ControlClient, Completed, Event, Failed, Transmit, Unsolicited
from drivers.livox_control.frames import (
    ACK,
    CMD_DISCOVERY,
    CMD_NAMES,
    CMD_PARAM_CONFIG,
    CMD_PARAM_INQUIRE,
    REQ,
    SENDER_HOST,
    ControlError,
    ControlFrame,
    DiscoveryInfo,
    build_frame,
    decode_discovery_ack,
    parse_frame,
    ret_code_text,
)
from drivers.livox_control.keys import (
    KeyValues,
    decode_config_ack,
    decode_inquire_ack,
    encode_inquire,
    encode_kv,
    key_name,
)
from runtime.aio import wait_for


class ControlTimeout(Exception):
    """No ACK after every retry."""


class ControlRejected(Exception):
    """The sensor answered with a non-zero return code; the message names the code and the key."""

    def __init__(self, cmd_id: int, ret_code: int, error_key: Optional[int] = None) -> None:
        self.cmd_id = cmd_id
        self.ret_code = ret_code
        self.error_key = error_key
        what = CMD_NAMES.get(cmd_id, f"command {cmd_id:#06x}")
        key = f" for {key_name(error_key)}" if error_key is not None else ""
        super().__init__(f"{what} rejected{key}: {ret_code_text(ret_code)}")


SendTo = Callable[[bytes, Tuple[str, int]], None]


class ControlChannel:
    """The client on the loop: requests are awaited, ACKs come in through :meth:`feed`.

    ``sendto(data, addr)`` is the transport's send (a UdpLink on the host command port, or a port shared
    by several sensors); the owner feeds every datagram received on that port to :meth:`feed`. One
    timer (``call_at`` on the next deadline) drives timeouts and retries.
    """

    def __init__(
        self,
        sendto: SendTo,
        dest: Tuple[str, int],
        *,
        timeout: float = 1.0,
        retries: int = 2,
        on_unsolicited: Optional[Callable[[Unsolicited], None]] = None,
        clock: Optional[Callable[[], float]] = None,
    ) -> None:
        self.client = ControlClient(timeout=timeout, retries=retries)
        self.sendto = sendto
        self.dest = dest
        self.on_unsolicited = on_unsolicited
        self._clock = clock
        self._futures: Dict[int, asyncio.Future] = {}
        self._timer: Optional[asyncio.TimerHandle] = None
        self.send_errors = 0

    def _now(self) -> float:
        if self._clock is not None:
            return self._clock()
        return asyncio.get_running_loop().time()

    def _process(self, events: List[Event]) -> None:
        for ev in events:
            if isinstance(ev, Transmit):
                try:
                    self.sendto(ev.data, ev.dest)
                except (OSError, ConnectionError):
                    self.send_errors += 1  # retried by the timer like a lost datagram
            elif isinstance(ev, (Completed, Failed)):
                fut = self._futures.pop(ev.token, None)
                if fut is not None and not fut.done():
                    fut.set_result(ev)
            elif isinstance(ev, Unsolicited) and self.on_unsolicited is not None:
                self.on_unsolicited(ev)
        self._arm()

    def _arm(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        deadline = self.client.next_deadline()
        if deadline is not None:
            loop = asyncio.get_running_loop()
            delay = max(0.0, deadline - self._now())
            self._timer = loop.call_later(delay, self._tick)

    def _tick(self) -> None:
        self._timer = None
        self._process(self.client.poll(self._now()))

    def feed(self, data: bytes, addr: Tuple[str, int], recv: Optional[float] = None) -> None:
        """A datagram from the command port."""
        self._process(self.client.feed(data, self._now(), (addr[0], addr[1])))

    async def call(self, cmd_id: int, data: bytes = b"", dest: Optional[Tuple[str, int]] = None) -> ControlFrame:
        """Send a request and return its ACK; raises :class:`ControlTimeout` after every retry."""
        loop = asyncio.get_running_loop()
        token, send = self.client.request(cmd_id, data, dest or self.dest, self._now())
        fut: asyncio.Future = loop.create_future()
        self._futures[token] = fut
        self._process([send])
        try:
            ev = await fut
        except asyncio.CancelledError:
            self.client.cancel(token)
            self._futures.pop(token, None)
            raise
        if isinstance(ev, Failed):
            raise ControlTimeout(f"{CMD_NAMES.get(cmd_id, hex(cmd_id))} to {(dest or self.dest)[0]}: {ev.reason}")
        return ev.ack

    async def write(self, entries: KeyValues) -> None:
        """0x0100 parameter write; raises :class:`ControlRejected` naming the failing key."""
        ack = await self.call(CMD_PARAM_CONFIG, encode_kv(entries))
        ret, key = decode_config_ack(ack.data)
        if ret != 0:
            raise ControlRejected(CMD_PARAM_CONFIG, ret, key)

    async def inquire(self, keys: Sequence[int]) -> Dict[int, bytes]:
        """0x0101 inquire; returns {key: raw value}."""
        ack = await self.call(CMD_PARAM_INQUIRE, encode_inquire(keys))
        ret, entries = decode_inquire_ack(ack.data)
        if ret != 0:
            raise ControlRejected(CMD_PARAM_INQUIRE, ret)
        return dict(entries)

    def close(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        for fut in self._futures.values():
            if not fut.done():
                fut.cancel()
        self._futures.clear()


async def discover(
    sendto: SendTo,
    replies: "asyncio.Queue[Tuple[bytes, Tuple[str, int]]]",
    target: Tuple[str, int],
    timeout: float = 1.0,
    attempts: int = 3,
    want: Optional[str] = None,
) -> List[DiscoveryInfo]:
    """Broadcast (or unicast) discovery requests and collect the ACKs that arrive on ``replies``.

    The Mid-360 broadcasts its ACK, so a reply is matched by cmd_id and type, not by seq_num (several
    sensors answer the same request). Returns every distinct sensor that answered within ``timeout``,
    by IP; with ``want`` (an IP) it returns as soon as that sensor has answered.
    """
    loop = asyncio.get_running_loop()
    found: Dict[str, DiscoveryInfo] = {}
    for attempt in range(attempts):
        frame = build_frame(ControlFrame(cmd_id=CMD_DISCOVERY, seq=attempt + 1, cmd_type=REQ, sender_type=SENDER_HOST))
        try:
            sendto(frame, target)
        except (OSError, ConnectionError):
            pass
        end = loop.time() + timeout
        while True:
            left = end - loop.time()
            if left <= 0:
                break
            try:
                data, _addr = await wait_for(replies.get(), left)
            except asyncio.TimeoutError:
                break
            try:
                f = parse_frame(data)
            except ControlError:
                continue
            if f.cmd_id != CMD_DISCOVERY or f.cmd_type != ACK:
                continue
            try:
                info = decode_discovery_ack(f.data)
            except ControlError:
                continue
            found[info.ip] = info
            if want is not None and info.ip == want:
                return list(found.values())
        if found:
            break
    return list(found.values())
