"""Livox Mid-360 control protocol: frames, CRCs, key/value lists, a sans-IO client, a thin UDP wrapper.

Wire facts (../shared/protocols.md §2.4-2.6; sources there: Livox-SDK2 ``sdk_core/comm/sdk_protocol.h/.cpp``,
``include/livox_lidar_def.h`` ``LivoxLidarCmdPacket`` / ``ParamKeyName`` /
``LivoxLidarAsyncControlResponse`` / ``LivoxLidarDiagInternalInfoResponse``, ``sdk_core/comm/define.h``,
``3rdparty/FastCRC/FastCRCsw.cpp``):

* Frame = 24-byte header + data, at most 1400 bytes: sof 0xAA, version 0, length u16 (24 + data),
  seq_num u32, cmd_id u16, cmd_type u8 (0 REQ, 1 ACK), sender_type u8 (0 host, 1 LiDAR), 6 reserved,
  crc16 u16 LE over bytes 0..17 (CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no xor),
  crc32 u32 over the data only (CRC-32/ISO-HDLC, zlib's), 0 when there is no data.
* 0x0000 discovery (REQ empty, broadcast to port 56000; ACK: ret_code, dev_type, sn[16], ip[4], cmd_port).
  0x0100 parameter write (key_num u16, rsvd u16, {key u16, length u16, value}...; ACK ret_code u8,
  error_key u16). 0x0101 inquire (key_num u16, rsvd u16, key u16...; ACK ret_code u8, key_num u16,
  {key, length, value}...). 0x0102 state push (LiDAR -> host port 56201; same key/value list as a
  0x0100 request, which is an inference: no source spells the push layout out). 0x0200 reboot.
* The SDK counts seq_num 1..65535 and wraps; an ACK echoes its request's seq_num and cmd_id, so that
  pair is what matches a reply to its request. The SDK gives up on a reply after 1000 ms.

:class:`ControlClient` is the sans-IO state machine (requests in, datagrams in, ``poll(now)`` for time;
transmissions, replies and failures out). :class:`ControlChannel` puts it on the loop: it sends through
whatever ``sendto`` it is given (a :class:`drivers.udp_link.UdpLink` or a shared port) and is fed the
datagrams that arrive on the host's command port.
"""

from __future__ import annotations

import asyncio
import binascii
import ipaddress
import struct
import zlib
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple, Union

from runtime.aio import wait_for

# -- constants ----------------------------------------------------------------------------------------

SOF = 0xAA
HEADER_SIZE = 24
MAX_FRAME = 1400
HEADER = struct.Struct("<BBHIHBB6sHI")
assert HEADER.size == HEADER_SIZE

REQ, ACK = 0, 1
SENDER_HOST, SENDER_LIDAR = 0, 1

CMD_DISCOVERY = 0x0000
CMD_PARAM_CONFIG = 0x0100
CMD_PARAM_INQUIRE = 0x0101
CMD_PUSH = 0x0102
CMD_REBOOT = 0x0200
CMD_FACTORY_RESET = 0x0201
CMD_TIME_SYNC = 0x0202
CMD_NAMES = {
    CMD_DISCOVERY: "discovery",
    CMD_PARAM_CONFIG: "parameter config",
    CMD_PARAM_INQUIRE: "parameter inquire",
    CMD_PUSH: "state push",
    CMD_REBOOT: "reboot",
    CMD_FACTORY_RESET: "factory reset",
    CMD_TIME_SYNC: "PPS/GPS time sync",
}

KEY_PCL_DATA_TYPE = 0x0000
KEY_PATTERN_MODE = 0x0001
KEY_POINT_SEND_EN = 0x0003
KEY_LIDAR_IPCFG = 0x0004
KEY_STATE_HOST = 0x0005
KEY_POINT_HOST = 0x0006
KEY_IMU_HOST = 0x0007
KEY_WORK_MODE = 0x001A
KEY_IMU_DATA_EN = 0x001C
KEY_WORK_MODE_AFTER_BOOT = 0x0020
KEY_SN = 0x8000
KEY_PRODUCT_INFO = 0x8001
KEY_VERSION_APP = 0x8002
KEY_CUR_WORK_STATE = 0x8006
KEY_NAMES = {
    KEY_PCL_DATA_TYPE: "pcl_data_type",
    KEY_PATTERN_MODE: "pattern_mode",
    0x0002: "dual_emit_en",
    KEY_POINT_SEND_EN: "point_send_en",
    KEY_LIDAR_IPCFG: "lidar_ipcfg",
    KEY_STATE_HOST: "state_info_host_ipcfg",
    KEY_POINT_HOST: "point_data_host_ipcfg",
    KEY_IMU_HOST: "imu_host_ipcfg",
    KEY_WORK_MODE: "work_tgt_mode",
    KEY_IMU_DATA_EN: "imu_data_en",
    KEY_WORK_MODE_AFTER_BOOT: "work_mode_after_boot",
    KEY_SN: "sn",
    KEY_PRODUCT_INFO: "product_info",
    KEY_VERSION_APP: "version_app",
    KEY_CUR_WORK_STATE: "cur_work_state",
}

WORK_MODE_NORMAL = 0x01
WORK_MODE_STANDBY = 0x02  # the SDK's "WakeUp", the HAP wiki's standby/idle
PATTERNS = {"non-repetitive": 0, "repetitive": 1, "repetitive-low-rate": 2}
WORK_STATES = {
    1: "normal",
    2: "wake-up/standby",
    3: "sleep",
    4: "error",
    5: "power-on self-test",
    6: "motor starting",
    7: "motor stopping",
    8: "upgrade",
    9: "ready",
}
DEVICE_TYPES = {9: "Mid-360", 35: "Mid-360S", 10: "Industrial HAP", 15: "HAP"}

#: Return codes of ACKs (protocols.md §2.6, third-party header), with what a person should read.
RET_CODES = {
    0x00: "success",
    0x01: "failure",
    0x02: "not permitted in the current state",
    0x03: "value out of range",
    0x20: "parameter not supported",
    0x21: "parameter needs a reboot to take effect",
    0x22: "parameter is read-only",
    0x23: "invalid parameter length",
    0x24: "invalid key number",
}


def ret_code_text(code: int) -> str:
    """A readable return code, e.g. ``0x03 (value out of range)``."""
    return f"{code:#04x} ({RET_CODES.get(code, 'unknown return code')})"


def key_name(key: int) -> str:
    return f"{KEY_NAMES.get(key, 'key')} ({key:#06x})"


# -- CRCs ---------------------------------------------------------------------------------------------


def crc16_ccitt_false(data: Union[bytes, bytearray, memoryview]) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, xorout 0); check 0x29B1."""
    return binascii.crc_hqx(bytes(data), 0xFFFF)


def crc32(data: Union[bytes, bytearray, memoryview]) -> int:
    """CRC-32/ISO-HDLC (zlib): poly 0x04C11DB7 reflected, init and xorout 0xFFFFFFFF; check 0xCBF43926."""
    return zlib.crc32(data) & 0xFFFFFFFF


# -- frames -------------------------------------------------------------------------------------------


class ControlError(ValueError):
    """A datagram that is not a valid control frame; ``reason`` is a short counter key."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


@dataclass(frozen=True)
class ControlFrame:
    """One control frame. ``data`` is the payload after the 24-byte header."""

    cmd_id: int
    seq: int
    cmd_type: int = REQ
    sender_type: int = SENDER_HOST
    data: bytes = b""
    version: int = 0

    def encode(self) -> bytes:
        return build_frame(self)

    @property
    def is_ack(self) -> bool:
        return self.cmd_type == ACK


def build_frame(f: ControlFrame) -> bytes:
    """Serialise a frame with both CRCs (raises ``ValueError`` when it would exceed 1400 bytes)."""
    length = HEADER_SIZE + len(f.data)
    if length > MAX_FRAME:
        raise ValueError(f"control frame of {length} bytes exceeds {MAX_FRAME}")
    head = struct.pack("<BBHIHBB6s", SOF, f.version, length, f.seq & 0xFFFFFFFF, f.cmd_id, f.cmd_type, f.sender_type, b"")
    c16 = crc16_ccitt_false(head)
    c32 = crc32(f.data) if f.data else 0
    return head + struct.pack("<HI", c16, c32) + bytes(f.data)


def parse_frame(data: Union[bytes, bytearray, memoryview]) -> ControlFrame:
    """Validate (protocols.md §5 order: SOF, version, length, CRC16, CRC32) and decode a frame."""
    n = len(data)
    if n < HEADER_SIZE:
        raise ControlError("short", f"{n} bytes")
    sof, version, length, seq, cmd_id, cmd_type, sender, _r, c16, c32 = HEADER.unpack_from(data)
    if sof != SOF:
        raise ControlError("sof", f"{sof:#04x}")
    if version != 0:
        raise ControlError("version", str(version))
    if not HEADER_SIZE <= length <= MAX_FRAME or length != n:
        raise ControlError("length", f"field {length}, datagram {n}")
    mv = memoryview(data)
    if crc16_ccitt_false(mv[:18]) != c16:
        raise ControlError("crc16", f"field {c16:#06x}")
    body = bytes(mv[HEADER_SIZE:])
    if (crc32(body) if body else 0) != c32:
        raise ControlError("crc32", f"field {c32:#010x}")
    return ControlFrame(cmd_id=cmd_id, seq=seq, cmd_type=cmd_type, sender_type=sender, data=body, version=version)


# -- key/value lists ----------------------------------------------------------------------------------

KeyValues = Sequence[Tuple[int, bytes]]


def encode_kv(entries: KeyValues) -> bytes:
    """key_num u16, rsvd u16, then {key u16, length u16, value} per entry (0x0100 data, 0x0102 data)."""
    out = [struct.pack("<HH", len(entries), 0)]
    for key, value in entries:
        out.append(struct.pack("<HH", key, len(value)))
        out.append(bytes(value))
    return b"".join(out)


def _decode_entries(data: bytes, off: int, count: int) -> List[Tuple[int, bytes]]:
    out = []
    for i in range(count):
        if off + 4 > len(data):
            raise ControlError("kv", f"entry {i} of {count} truncated")
        key, ln = struct.unpack_from("<HH", data, off)
        off += 4
        if off + ln > len(data):
            raise ControlError("kv", f"value of {key_name(key)} truncated ({ln} bytes announced)")
        out.append((key, data[off : off + ln]))
        off += ln
    if off != len(data):
        raise ControlError("kv", f"{len(data) - off} bytes after {count} entries")
    return out


def decode_kv(data: bytes) -> List[Tuple[int, bytes]]:
    """Inverse of :func:`encode_kv` (raises :class:`ControlError` ``kv`` on any inconsistency)."""
    if len(data) < 4:
        raise ControlError("kv", "shorter than key_num + rsvd")
    (count,) = struct.unpack_from("<H", data, 0)
    return _decode_entries(data, 4, count)


def encode_inquire(keys: Sequence[int]) -> bytes:
    """0x0101 request data: key_num u16, rsvd u16, key u16 per key."""
    return struct.pack(f"<HH{len(keys)}H", len(keys), 0, *keys)


def decode_inquire(data: bytes) -> List[int]:
    if len(data) < 4:
        raise ControlError("kv", "inquire shorter than key_num + rsvd")
    (count,) = struct.unpack_from("<H", data, 0)
    if len(data) != 4 + 2 * count:
        raise ControlError("kv", f"inquire of {count} keys has {len(data) - 4} key bytes")
    return list(struct.unpack_from(f"<{count}H", data, 4))


def encode_inquire_ack(ret_code: int, entries: KeyValues) -> bytes:
    """0x0101 ACK data: ret_code u8, key_num u16, then {key, length, value}."""
    out = [struct.pack("<BH", ret_code, len(entries))]
    for key, value in entries:
        out.append(struct.pack("<HH", key, len(value)) + bytes(value))
    return b"".join(out)


def decode_inquire_ack(data: bytes) -> Tuple[int, List[Tuple[int, bytes]]]:
    if len(data) < 3:
        raise ControlError("kv", "inquire ACK shorter than 3 bytes")
    ret, count = struct.unpack_from("<BH", data, 0)
    if ret != 0 and len(data) == 3:
        return ret, []
    return ret, _decode_entries(data, 3, count)


def encode_config_ack(ret_code: int, error_key: int = 0) -> bytes:
    return struct.pack("<BH", ret_code, error_key)


def decode_config_ack(data: bytes) -> Tuple[int, int]:
    """0x0100 ACK data -> (ret_code, error_key)."""
    if len(data) < 3:
        raise ControlError("kv", f"config ACK of {len(data)} bytes (expected 3)")
    ret, key = struct.unpack_from("<BH", data, 0)
    return ret, key


# -- values -------------------------------------------------------------------------------------------


def ip_bytes(ip: str) -> bytes:
    return ipaddress.IPv4Address(ip).packed


def host_ipcfg(host_ip: str, host_port: int, lidar_port: int) -> bytes:
    """Value of keys 0x0005/0x0006/0x0007: host_ip u8[4], host_port u16, lidar_port u16."""
    return ip_bytes(host_ip) + struct.pack("<HH", host_port, lidar_port)


def parse_host_ipcfg(value: bytes) -> Tuple[str, int, int]:
    if len(value) != 8:
        raise ControlError("value", f"host ip config of {len(value)} bytes (expected 8)")
    hp, lp = struct.unpack_from("<HH", value, 4)
    return str(ipaddress.IPv4Address(value[:4])), hp, lp


def u8(v: int) -> bytes:
    return struct.pack("<B", v)


def describe_value(key: int, value: bytes) -> Any:
    """A JSON-friendly reading of a known key's value (hex for the rest)."""
    try:
        if key in (KEY_STATE_HOST, KEY_POINT_HOST, KEY_IMU_HOST):
            ip, hp, lp = parse_host_ipcfg(value)
            return {"host_ip": ip, "host_port": hp, "lidar_port": lp}
        if key == KEY_LIDAR_IPCFG and len(value) == 12:
            return {
                "ip": str(ipaddress.IPv4Address(value[0:4])),
                "mask": str(ipaddress.IPv4Address(value[4:8])),
                "gateway": str(ipaddress.IPv4Address(value[8:12])),
            }
        if key == KEY_CUR_WORK_STATE and len(value) == 1:
            return WORK_STATES.get(value[0], value[0])
        if key in (KEY_SN, KEY_PRODUCT_INFO):
            return value.split(b"\0", 1)[0].decode("ascii", "replace")
        if key == KEY_VERSION_APP and len(value) == 4:
            return ".".join(str(b) for b in value)
        if len(value) == 1:
            return value[0]
    except (ControlError, ValueError):
        pass
    return value.hex()


@dataclass(frozen=True)
class DiscoveryInfo:
    """A 0x0000 ACK: who answered and where its command port is."""

    ret_code: int
    dev_type: int
    sn: str
    ip: str
    cmd_port: int

    @property
    def type_name(self) -> str:
        return DEVICE_TYPES.get(self.dev_type, f"type {self.dev_type}")


DISCOVERY_ACK = struct.Struct("<BB16s4sH")
assert DISCOVERY_ACK.size == 24


def encode_discovery_ack(dev_type: int, sn: str, ip: str, cmd_port: int, ret_code: int = 0) -> bytes:
    return DISCOVERY_ACK.pack(ret_code, dev_type, sn.encode("ascii")[:16], ip_bytes(ip), cmd_port)


def decode_discovery_ack(data: bytes) -> DiscoveryInfo:
    if len(data) != DISCOVERY_ACK.size:
        raise ControlError("kv", f"discovery ACK of {len(data)} bytes (expected 24)")
    ret, typ, sn, ip, port = DISCOVERY_ACK.unpack(data)
    return DiscoveryInfo(ret, typ, sn.split(b"\0", 1)[0].decode("ascii", "replace"), str(ipaddress.IPv4Address(ip)), port)


# -- sans-IO client -----------------------------------------------------------------------------------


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



# -- asyncio wrapper ----------------------------------------------------------------------------------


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


def configure_entries(
    host_ip: str,
    *,
    state_port: int,
    point_port: int,
    imu_port: int,
    lidar_state_port: int = 56200,
    lidar_point_port: int = 56300,
    lidar_imu_port: int = 56400,
) -> List[Tuple[int, bytes]]:
    """The SDK's first 0x0100 after discovery: where to send state pushes, points and IMU data."""
    return [
        (KEY_STATE_HOST, host_ipcfg(host_ip, state_port, lidar_state_port)),
        (KEY_POINT_HOST, host_ipcfg(host_ip, point_port, lidar_point_port)),
        (KEY_IMU_HOST, host_ipcfg(host_ip, imu_port, lidar_imu_port)),
    ]


def mode_entries(data_type: int, pattern: int, imu: bool, work_mode: int = WORK_MODE_NORMAL) -> List[Tuple[int, bytes]]:
    """Point data type, scan pattern, IMU on/off and the target work mode, in one 0x0100."""
    return [
        (KEY_PCL_DATA_TYPE, u8(data_type)),
        (KEY_PATTERN_MODE, u8(pattern)),
        (KEY_IMU_DATA_EN, u8(1 if imu else 0)),
        (KEY_WORK_MODE, u8(work_mode)),
    ]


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


def entries_text(entries: Iterable[Tuple[int, bytes]]) -> Dict[str, Any]:
    """{key name: readable value} for logs and ``scout status``."""
    return {KEY_NAMES.get(k, f"{k:#06x}"): describe_value(k, v) for k, v in entries}
