"""Options, faults and the device state (parameters, work mode, clocks) of the Mid-360 twin.
"""

from __future__ import annotations

import logging
import math
import struct
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

from drivers import livox_control as lc


log = logging.getLogger("scout.emulator.livox")

# -- options and device state -------------------------------------------------------------------------


@dataclass
class Faults:
    """Per-packet probabilities (0..1) of injected faults, and control requests to ignore."""

    loss: float = 0.0
    reorder: float = 0.0
    duplicate: float = 0.0
    bad_crc: float = 0.0
    foreign: float = 0.0
    drop_requests: int = 0  # ignore the first N control requests (ACK timeout + retry)
    mute_control: bool = False  # ignore every control request


@dataclass
class EmulatorOptions:
    device_ip: str = "127.0.0.2"
    sn: str = "47MDLEMU0000001"
    cmd_port: int = 56100
    point_port: int = 56300
    imu_port: int = 56400
    state_port: int = 56200
    discovery_port: int = 56000
    #: where the "factory" config sends data before a host writes 0x0005-0x0007 (port 0 = nowhere)
    host_ip: str = "127.0.0.1"
    host_point_port: int = 56301
    host_imu_port: int = 56401
    host_state_port: int = 56201
    data_type: int = 1
    pattern: int = 0
    work_mode: int = lc.WORK_MODE_NORMAL
    imu_enabled: bool = True
    spin_up: float = 0.2  # s from standby to points flowing again
    #: sensor pose in base_link (m, rad) and base_link's height above the floor (m)
    mount_xyz: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    mount_rpy: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    base_height: float = 0.3
    ceiling: Optional[float] = None
    min_range: float = 0.1
    max_range: float = 40.0
    range_noise: float = 0.02  # m, 1 sigma (Mid-360 spec: 2 cm at 10 m)
    gyro_noise: float = 0.002  # rad/s
    accel_noise: float = 0.003  # g
    boot_time: float = 25.0  # s the sensor has been powered at simulated time 0
    ptp_after: Optional[float] = None  # simulated s after which time_type becomes 1 (PTP)
    ptp_epoch: float = 1_765_000_000.0  # PTP seconds at simulated time 0
    tick: float = 0.004  # s between send bursts
    max_backlog: float = 1.0  # s of packets sent at most in one burst after a stall
    #: packets built and sent per tick at most; a backlog goes out over the next ticks, with the event
    #: loop running in between (one ray-cast burst of a second's packets held a shared loop ~1 s)
    max_burst: int = 128
    foreign_ip: str = ""  # source of injected foreign packets; default device_ip + 100 in the last octet
    faults: Faults = field(default_factory=Faults)
    seed: int = 0


class TwinState:
    """The sensor's parameters and the control protocol, without sockets (replies are returned)."""

    WRITABLE = {
        lc.KEY_PCL_DATA_TYPE: (1, lambda v: v[0] in (1, 2, 3)),
        lc.KEY_PATTERN_MODE: (1, lambda v: v[0] in (0, 1, 2)),
        lc.KEY_POINT_SEND_EN: (1, lambda v: v[0] in (0, 1)),
        lc.KEY_STATE_HOST: (8, lambda v: True),
        lc.KEY_POINT_HOST: (8, lambda v: True),
        lc.KEY_IMU_HOST: (8, lambda v: True),
        lc.KEY_WORK_MODE: (1, lambda v: v[0] in (lc.WORK_MODE_NORMAL, lc.WORK_MODE_STANDBY)),
        lc.KEY_IMU_DATA_EN: (1, lambda v: v[0] in (0, 1)),
        lc.KEY_WORK_MODE_AFTER_BOOT: (1, lambda v: v[0] in (0, 1, 2)),
    }

    def __init__(self, opt: EmulatorOptions) -> None:
        self.opt = opt
        self.params: Dict[int, bytes] = {
            lc.KEY_PCL_DATA_TYPE: lc.u8(opt.data_type),
            lc.KEY_PATTERN_MODE: lc.u8(opt.pattern),
            lc.KEY_POINT_SEND_EN: lc.u8(0),
            lc.KEY_STATE_HOST: lc.host_ipcfg(opt.host_ip, opt.host_state_port, opt.state_port),
            lc.KEY_POINT_HOST: lc.host_ipcfg(opt.host_ip, opt.host_point_port, opt.point_port),
            lc.KEY_IMU_HOST: lc.host_ipcfg(opt.host_ip, opt.host_imu_port, opt.imu_port),
            lc.KEY_WORK_MODE: lc.u8(opt.work_mode),
            lc.KEY_IMU_DATA_EN: lc.u8(1 if opt.imu_enabled else 0),
            lc.KEY_WORK_MODE_AFTER_BOOT: lc.u8(0),
        }
        self.requests_seen = 0
        self.counters: Dict[str, int] = {"requests": 0, "acks": 0, "ignored": 0, "bad_frames": 0, "writes": 0}
        self.reboot_requested: Optional[float] = None  # seconds of silence asked for
        self.mode_changed_at: float = -math.inf  # host time of the last switch to normal

    def value(self, key: int) -> int:
        return self.params[key][0]

    def host(self, key: int) -> Tuple[str, int]:
        ip, hp, _lp = lc.parse_host_ipcfg(self.params[key])
        return ip, hp

    def _read(self, key: int) -> Optional[bytes]:
        if key in self.params:
            return self.params[key]
        if key == lc.KEY_SN:
            return self.opt.sn.encode("ascii")[:16].ljust(16, b"\0")
        if key == lc.KEY_PRODUCT_INFO:
            return b"Livox Mid-360 (Scout emulator)".ljust(64, b"\0")
        if key == lc.KEY_VERSION_APP:
            return bytes([13, 18, 2, 44])
        if key == lc.KEY_CUR_WORK_STATE:
            return lc.u8(self.value(lc.KEY_WORK_MODE))
        if key == lc.KEY_LIDAR_IPCFG:
            return lc.ip_bytes(self.opt.device_ip) + bytes([255, 255, 255, 0]) + lc.ip_bytes(self.opt.device_ip)[:3] + b"\x01"
        return None

    def handle(self, data: bytes, src: Tuple[str, int], now: float) -> List[Tuple[bytes, Tuple[str, int]]]:
        """One datagram on the command (or discovery) port -> the replies to send."""
        try:
            req = lc.parse_frame(data)
        except lc.ControlError:
            self.counters["bad_frames"] += 1
            return []
        if req.cmd_type != lc.REQ:
            return []
        self.counters["requests"] += 1
        self.requests_seen += 1
        f = self.opt.faults
        if f.mute_control or self.requests_seen <= f.drop_requests:
            self.counters["ignored"] += 1
            return []
        out = self._answer(req, now)
        if out is None:
            return []
        self.counters["acks"] += 1
        ack = lc.ControlFrame(cmd_id=req.cmd_id, seq=req.seq, cmd_type=lc.ACK, sender_type=lc.SENDER_LIDAR, data=out)
        return [(lc.build_frame(ack), src)]

    def _answer(self, req: lc.ControlFrame, now: float) -> Optional[bytes]:
        if req.cmd_id == lc.CMD_DISCOVERY:
            return lc.encode_discovery_ack(9, self.opt.sn, self.opt.device_ip, self.opt.cmd_port)
        if req.cmd_id == lc.CMD_PARAM_CONFIG:
            try:
                entries = lc.decode_kv(req.data)
            except lc.ControlError:
                return lc.encode_config_ack(0x24, 0)
            for key, value in entries:
                rule = self.WRITABLE.get(key)
                if rule is None:
                    return lc.encode_config_ack(0x22 if key >= 0x8000 else 0x20, key)
                if len(value) != rule[0]:
                    return lc.encode_config_ack(0x23, key)
                if not rule[1](value):
                    return lc.encode_config_ack(0x03, key)
            for key, value in entries:  # all valid: apply them together
                if key == lc.KEY_WORK_MODE and value[0] == lc.WORK_MODE_NORMAL and self.value(key) != lc.WORK_MODE_NORMAL:
                    self.mode_changed_at = now
                self.params[key] = bytes(value)
            self.counters["writes"] += 1
            return lc.encode_config_ack(0, 0)
        if req.cmd_id == lc.CMD_PARAM_INQUIRE:
            try:
                keys = lc.decode_inquire(req.data)
            except lc.ControlError:
                return lc.encode_inquire_ack(0x24, [])
            entries = []
            for k in keys:
                v = self._read(k)
                if v is None:
                    return lc.encode_inquire_ack(0x20, [])
                entries.append((k, v))
            return lc.encode_inquire_ack(0, entries)
        if req.cmd_id == lc.CMD_REBOOT:
            (ms,) = struct.unpack_from("<H", req.data, 0) if len(req.data) >= 2 else (100,)
            self.reboot_requested = ms / 1000.0
            return lc.encode_config_ack(0, 0)[:1]
        return lc.encode_config_ack(0x01, 0)[:1]

    def points_enabled(self, now: float) -> bool:
        return (
            self.host(lc.KEY_POINT_HOST)[1] != 0  # host port 0: no destination configured yet
            and self.value(lc.KEY_WORK_MODE) == lc.WORK_MODE_NORMAL
            and self.value(lc.KEY_POINT_SEND_EN) == 0
            and now - self.mode_changed_at >= self.opt.spin_up
        )

    def imu_enabled(self) -> bool:
        return self.value(lc.KEY_IMU_DATA_EN) == 1 and self.host(lc.KEY_IMU_HOST)[1] != 0
