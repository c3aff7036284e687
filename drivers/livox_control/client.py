"""The sans-IO control client :class:`ControlClient`: request/ACK matching with timeout and retry,
and the events it hands to whatever does the I/O (:mod:`drivers.livox_control.channel` on the loop)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple, Union

from drivers.livox_control.frames import (
    ACK,
    REQ,
    SENDER_HOST,
    ControlError,
    ControlFrame,
    build_frame,
    parse_frame,
)


@dataclass
class Transmit:
    """Send ``data`` to ``dest`` (a request, or its retransmission)."""

    data: bytes
    dest: Tuple[str, int]


@dataclass
class Completed:
    """The ACK for request ``token`` arrived."""

    token: int
    cmd_id: int
    ack: ControlFrame
    attempts: int


@dataclass
class Failed:
    """Request ``token`` got no ACK after every retry."""

    token: int
    cmd_id: int
    reason: str
    attempts: int


@dataclass
class Unsolicited:
    """A valid frame that answers nothing pending (a push message, a late or foreign ACK)."""

    frame: ControlFrame
    source: Optional[Tuple[str, int]]


Event = Union[Transmit, Completed, Failed, Unsolicited]


@dataclass
class _Pending:
    token: int
    cmd_id: int
    seq: int
    frame: bytes
    dest: Tuple[str, int]
    deadline: float
    attempts: int = 1


@dataclass
class ControlClient:
    """Request/ACK matching with timeout and retry; no sockets, no clock (``now`` is passed in).

    The receive side has the :class:`drivers.codec.Codec` shape: :meth:`feed` takes a datagram from
    the command port and returns its events (:class:`Completed` for an ACK matched by (seq_num,
    cmd_id), else :class:`Unsolicited`; nothing for an invalid frame, which is counted). :meth:`request`
    returns the request's token and the :class:`Transmit` that sends it; :meth:`poll` returns the
    retransmissions of overdue requests (same seq_num, as the reply to the first attempt is just as
    good) and, after ``retries`` of them, :class:`Failed`.
    """

    timeout: float = 1.0
    retries: int = 2
    seq: int = 0
    c: Dict[str, int] = field(
        default_factory=lambda: {
            "requests": 0,
            "acks": 0,
            "retries": 0,
            "timeouts": 0,
            "unsolicited": 0,
            "rejected": 0,
        }
    )
    _pending: Dict[Tuple[int, int], _Pending] = field(default_factory=dict)
    _next_token: int = 1

    def next_seq(self) -> int:
        """1..65535, wrapping (as the SDK counts)."""
        self.seq = self.seq % 65535 + 1
        return self.seq

    def request(self, cmd_id: int, data: bytes, dest: Tuple[str, int], now: float) -> Tuple[int, Transmit]:
        """A REQ: the token its Completed/Failed event will carry, and the datagram to send."""
        seq = self.next_seq()
        while (seq, cmd_id) in self._pending:  # 65535 requests in flight cannot happen; be safe anyway
            seq = self.next_seq()
        frame = build_frame(ControlFrame(cmd_id=cmd_id, seq=seq, cmd_type=REQ, sender_type=SENDER_HOST, data=data))
        token = self._next_token
        self._next_token += 1
        self._pending[(seq, cmd_id)] = _Pending(token, cmd_id, seq, frame, dest, now + self.timeout)
        self.c["requests"] += 1
        return token, Transmit(frame, dest)

    def feed(self, data: bytes, recv: float, source: Optional[Tuple[str, int]] = None) -> List[Event]:
        """A datagram from the command port (received at ``recv``, from ``source``): its events."""
        try:
            frame = parse_frame(data)
        except ControlError as e:
            key = f"bad_{e.reason}"
            self.c[key] = self.c.get(key, 0) + 1
            return []
        p = self._pending.pop((frame.seq, frame.cmd_id), None) if frame.cmd_type == ACK else None
        if p is None:
            self.c["unsolicited"] += 1
            return [Unsolicited(frame, source)]
        self.c["acks"] += 1
        return [Completed(p.token, p.cmd_id, frame, p.attempts)]

    def counters(self) -> Dict[str, int]:
        return dict(self.c)

    def poll(self, now: float) -> List[Event]:
        """Retransmit or fail every request whose deadline has passed."""
        out: List[Event] = []
        for key, p in list(self._pending.items()):
            if now < p.deadline:
                continue
            if p.attempts > self.retries:
                del self._pending[key]
                self.c["timeouts"] += 1
                out.append(
                    Failed(p.token, p.cmd_id, f"no ACK after {p.attempts} attempt(s) of {self.timeout:g} s", p.attempts)
                )
                continue
            p.attempts += 1
            p.deadline = now + self.timeout
            self.c["retries"] += 1
            out.append(Transmit(p.frame, p.dest))
        return out

    def cancel(self, token: int) -> None:
        for key, p in list(self._pending.items()):
            if p.token == token:
                del self._pending[key]

    def next_deadline(self) -> Optional[float]:
        return min((p.deadline for p in self._pending.values()), default=None)

    @property
    def pending(self) -> int:
        return len(self._pending)
