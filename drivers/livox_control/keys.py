"""Livox Mid-360 parameter keys (0x0100 write / 0x0101 inquire / 0x0102 push): the key
numbers and names, the key/value lists those commands carry, work modes and states, value encoders
and readable decodings, and the entry lists the device writes after discovery."""

from __future__ import annotations

import ipaddress
import struct
from typing import Any, Dict, Iterable, List, Sequence, Tuple

from drivers.livox_control.frames import ControlError, ip_bytes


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


def key_name(key: int) -> str:
    return f"{KEY_NAMES.get(key, 'key')} ({key:#06x})"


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


def entries_text(entries: Iterable[Tuple[int, bytes]]) -> Dict[str, Any]:
    """{key name: readable value} for logs and ``scout status``."""
    return {KEY_NAMES.get(k, f"{k:#06x}"): describe_value(k, v) for k, v in entries}
