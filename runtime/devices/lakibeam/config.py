"""Config structs of the Lakibeam1 devices (``[devices.<name>]`` with ``type = "lakibeam"`` or
``"lakibeam-emulator"``) and their mapping onto the codec's assembler parameters.
"""

from __future__ import annotations

import math
from typing import Annotated, List, Literal, Tuple

import msgspec

from drivers import lakibeam as lk
from drivers.udp_link import normalize_ip
from runtime.settings.base import DeviceConfig, doc


# -- config ---------------------------------------------------------------------------------------


class MountingConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``[devices.<name>.mounting]``: where the sensor sits in base_link."""

    x: Annotated[float, doc("sensor origin, forward of base_link", "m")] = 0.0
    y: Annotated[float, doc("sensor origin, left of base_link", "m")] = 0.0
    yaw: Annotated[float, doc("sensor frame yaw in base_link", "rad", ge=-2 * math.pi, le=2 * math.pi)] = 0.0
    upside_down: Annotated[bool, doc("mounted rolled 180 deg about its x axis (applied before yaw)")] = False


class AzimuthConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``[devices.<name>.azimuth]``: the device's azimuth convention (unverified on hardware; see
    drivers/lakibeam/). Defaults follow Richbeam's ROS scan node: azimuth 0 points backwards
    (-pi in the sensor frame) and azimuth grows counter-clockwise."""

    zero: Annotated[float, doc("sensor-frame angle of device azimuth 0", "rad", ge=-2 * math.pi, le=2 * math.pi)] = -math.pi
    sense: Annotated[Literal["ccw", "cw"], doc("rotation sense of growing azimuth, seen from above")] = "ccw"


class HttpSettings(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``[devices.<name>.http]``: the REST API on the device (TCP port 80)."""

    enabled: Annotated[bool, doc("read the device state at start and warn about disagreements")] = False
    port: Annotated[int, doc("HTTP port of the device (0 = the emulator's own)", ge=0, le=65535)] = 80
    timeout: Annotated[float, doc("per-request timeout (the vendor drivers use 3 s)", "s", gt=0, le=60)] = 3.0
    retries: Annotated[int, doc("extra attempts per request", ge=0, le=10)] = 2
    boot_wait: Annotated[float, doc("how long to wait for the device's web server at start (~65 s boot)", "s", ge=0, le=600)] = 90.0
    apply: Annotated[bool, doc("write frequency, window and the laser state below to the device at start")] = False
    laser: Annotated[bool, doc("laser state written at start when apply = true (false stops motor and stream)")] = True
    laser_off_when_idle: Annotated[
        bool, doc("switch the laser off when a mapping session stops, on when one starts (not for obstacle avoidance)")
    ] = False
    diagnose_after: Annotated[float, doc("silent for this long: read the overview to say why", "s", gt=0)] = 5.0


class LakibeamConfig(DeviceConfig, frozen=True, kw_only=True, tag="lakibeam"):
    """``[devices.<name>] type = "lakibeam"``: a Lakibeam1 on the network."""

    host: Annotated[str, doc("local address to bind (the host's IP on the sensor network, 0.0.0.0 = any)")] = "0.0.0.0"
    port: Annotated[int, doc("local UDP port the device sends to (0 = any free port: emulator tests only)", ge=0, le=65535)] = 2368
    device_ip: Annotated[str, doc("the sensor's IP address; datagrams from others are ignored")] = "192.168.198.2"
    device_port: Annotated[int, doc("the sensor's source UDP port (0 = any)", ge=0, le=65535)] = 0
    frequency: Annotated[int, doc("scan frequency: 10, 20, 25 or 30", "Hz")] = 25
    resolution: Annotated[float, doc("angular resolution: 0.25 or 0.1 (what the device reports)", "deg", gt=0)] = 0.25
    window: Annotated[Tuple[float, float], doc("scan window start, stop in device azimuth, 45..315", "deg")] = (45.0, 315.0)
    mounting: Annotated[MountingConfig, doc("sub-table: x, y (m), yaw (rad), upside_down of the sensor in base_link")] = MountingConfig()
    azimuth: Annotated[AzimuthConfig, doc("sub-table: zero (rad, default -pi), sense (ccw|cw) of the device azimuth")] = AzimuthConfig()
    max_missing_packets: Annotated[
        float, doc("a turn missing more packets' worth of beams than this is dropped", "packets", ge=0, le=20)
    ] = 2.0
    range_min: Annotated[float, doc("closer returns are invalid (NaN: never clear free space)", "m", ge=0)] = 0.05
    range_max: Annotated[float, doc("farther returns are no return (+inf: nothing within range)", "m", gt=0)] = 100.0
    rcvbuf: Annotated[int, doc("socket receive buffer to ask for (capped by net.core.rmem_max)", "bytes", ge=65536)] = 4 * 2**20
    topic: Annotated[str, doc("bus topic of the scans", min_length=1)] = "scan"
    frame_id: Annotated[str, doc("frame of the published scans", min_length=1)] = "base_link"
    http: Annotated[
        HttpSettings,
        doc("sub-table: enabled, port, timeout, retries, boot_wait, apply, laser, laser_off_when_idle, diagnose_after"),
    ] = HttpSettings()
    stale_after: Annotated[float, doc("no scan for this long shows the device as stale", "s", gt=0)] = 0.5
    retry_initial: Annotated[float, doc("first delay before rebinding after a socket error", "s", gt=0)] = 0.5
    retry_max: Annotated[float, doc("longest delay between rebind attempts", "s", gt=0)] = 10.0

    def check(self) -> List[str]:
        out: List[str] = []
        if self.frequency not in lk.FREQUENCIES:
            out.append(f"frequency: must be one of {', '.join(map(str, lk.FREQUENCIES))} Hz")
        units = self.resolution * 100
        if abs(units - round(units)) > 1e-6 or round(units) <= 0 or lk.AZIMUTH_UNITS % round(units):
            out.append("resolution: must divide 360 deg in steps of 0.01 deg (the device uses 0.25 or 0.1)")
        lo, hi = self.window
        if not 45 <= lo < hi <= 315:
            out.append("window: need 45 <= start < stop <= 315")
        for key in ("host", "device_ip"):
            try:
                normalize_ip(getattr(self, key))
            except ValueError:
                out.append(f"{key}: not an IP address")
        if self.range_max <= self.range_min:
            out.append("range_max: must be > range_min")
        if self.retry_max < self.retry_initial:
            out.append("retry_max: must be >= retry_initial")
        if self.port == 0 and self.type_name == "lakibeam":
            out.append("port: a real sensor needs a fixed port (the one set on the device, 2368 by default)")
        return out


class EmulatorSettings(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``[devices.<name>.emulator]``: the twin's behaviour and injected faults."""

    pose: Annotated[Literal["scenario", "static"], doc("scenario = the [sim] motion; static = static_pose")] = "scenario"
    static_pose: Annotated[Tuple[float, float, float], doc("x, y (m), yaw (rad) in the world when pose = static")] = (8.25, 9.3, 0.0)
    source_port: Annotated[int, doc("UDP source port of the emulated sensor (0 = any free)", ge=0, le=65535)] = 2368
    noise: Annotated[float, doc("range noise standard deviation", "m", ge=0, le=1)] = 0.005
    max_range: Annotated[float, doc("farthest return the twin reports", "m", gt=0, le=100)] = 40.0
    scan_height: Annotated[float, doc("height of the scan plane (lower furniture is not seen)", "m", ge=0)] = 0.3
    timestamp_start: Annotated[
        int, doc("first packet timestamp (us); the default wraps 30 s in, to exercise the u32 wrap", ge=0, le=2**32 - 1)
    ] = 2**32 - 30_000_000
    loss: Annotated[float, doc("probability a packet is lost", ge=0, le=1)] = 0.0
    reorder: Annotated[float, doc("probability a packet is sent after the next one", ge=0, le=1)] = 0.0
    duplicate: Annotated[float, doc("probability a packet is sent twice", ge=0, le=1)] = 0.0
    truncate: Annotated[float, doc("probability a packet is cut short", ge=0, le=1)] = 0.0
    foreign: Annotated[float, doc("probability of an extra packet from another address", ge=0, le=1)] = 0.0
    corrupt: Annotated[float, doc("probability one byte of a packet is flipped", ge=0, le=1)] = 0.0
    foreign_ip: Annotated[str, doc("source address of the foreign packets")] = "127.0.0.99"
    seed: Annotated[int, doc("random seed (noise, faults)")] = 0


class LakibeamEmulatorConfig(LakibeamConfig, frozen=True, kw_only=True, tag="lakibeam-emulator"):
    """``[devices.<name>] type = "lakibeam-emulator"``: the twin on loopback plus the real driver."""

    host: Annotated[str, doc("loopback address the driver binds", min_length=1)] = "127.0.0.1"
    device_ip: Annotated[str, doc("loopback address the twin sends from (127.0.0.x)")] = "127.0.0.2"
    http: Annotated[HttpSettings, doc("sub-table as for lakibeam; port 0 = the twin's REST fake on a free port")] = HttpSettings(port=0)
    emulator: Annotated[
        EmulatorSettings,
        doc("sub-table: pose, static_pose, source_port, noise, max_range, scan_height, timestamp_start, loss, "
            "reorder, duplicate, truncate, foreign, corrupt, foreign_ip, seed"),
    ] = EmulatorSettings()


def assembler_params(cfg: LakibeamConfig, device: str) -> lk.AssemblerParams:
    m = cfg.mounting
    return lk.AssemblerParams(
        resolution=cfg.resolution,
        frequency=float(cfg.frequency),
        max_missing_packets=cfg.max_missing_packets,
        range_min=cfg.range_min,
        range_max=cfg.range_max,
        mounting=lk.Mounting(m.x, m.y, m.yaw, m.upside_down),
        convention=lk.AzimuthConvention(cfg.azimuth.zero, 1 if cfg.azimuth.sense == "ccw" else -1),
        device=device,
        frame_id=cfg.frame_id,
    )
