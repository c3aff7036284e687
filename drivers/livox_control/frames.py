"""Livox Mid-360 control frames on the wire: header, CRCs, discovery ACKs.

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
"""

from __future__ import annotations

import binascii
import ipaddress
import struct
import zlib
from dataclasses import dataclass
from typing import Union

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


def ip_bytes(ip: str) -> bytes:
    return ipaddress.IPv4Address(ip).packed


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
