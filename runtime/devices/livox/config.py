"""Config structs of the Livox Mid-360 devices (``type = "livox"`` / ``"livox-emulator"``).
"""

from __future__ import annotations

import ipaddress
from typing import Annotated, List, Literal, Tuple

from runtime.settings.base import DeviceConfig, doc


Vec3 = Tuple[float, float, float]
PATTERN_NAMES = Literal["non-repetitive", "repetitive", "repetitive-low-rate"]


def _ip_problem(value: str, key: str) -> List[str]:
    try:
        ipaddress.IPv4Address(value)
    except ValueError:
        return [f"{key}: {value!r} is not an IPv4 address"]
    return []


class LivoxConfig(DeviceConfig, frozen=True, kw_only=True, tag="livox"):
    """``[devices.<name>] type = "livox"``: a Mid-360 on the network."""

    host: Annotated[str, doc("host address to bind the data and command sockets (this machine's IP on the sensor's network, or 0.0.0.0)")] = "192.168.1.5"
    advertise_ip: Annotated[str, doc("host IP written into the sensor as the data destination; empty = host")] = ""
    port: Annotated[int, doc("host UDP port for point packets (0 = any free port, needs configure)", ge=0, le=65535)] = 56301
    imu_port: Annotated[int, doc("host UDP port for IMU packets (0 = any free port, needs configure)", ge=0, le=65535)] = 56401
    cmd_port: Annotated[int, doc("host UDP port for control ACKs (0 = any free port)", ge=0, le=65535)] = 56101
    push_port: Annotated[int, doc("host UDP port for state pushes (0 = any free port)", ge=0, le=65535)] = 56201
    device_ip: Annotated[str, doc("the sensor's IP; packets from other addresses are ignored (with discover: the one to pick, empty = first found)")] = "192.168.1.12"
    lidar_cmd_port: Annotated[int, doc("sensor's control port", ge=1, le=65535)] = 56100
    lidar_point_port: Annotated[int, doc("sensor's point-data source port", ge=1, le=65535)] = 56300
    lidar_imu_port: Annotated[int, doc("sensor's IMU source port", ge=1, le=65535)] = 56400
    lidar_push_port: Annotated[int, doc("sensor's state-push source port", ge=1, le=65535)] = 56200
    configure: Annotated[bool, doc("run the control start-up sequence (host ports, data type, pattern, IMU, work mode)")] = True
    discover: Annotated[bool, doc("find the sensor by a discovery broadcast instead of trusting device_ip")] = False
    discovery_address: Annotated[str, doc("where discovery requests go (broadcast, or a unicast IP)")] = "255.255.255.255"
    discovery_port: Annotated[int, doc("host port discovery requests are sent from (0 = any free port)", ge=0, le=65535)] = 56000
    lidar_discovery_port: Annotated[int, doc("sensor's discovery port", ge=1, le=65535)] = 56000
    data_type: Annotated[Literal[1, 2, 3], doc("point format to request: 1 = int32 mm, 2 = int16 cm, 3 = spherical")] = 1
    pattern: Annotated[PATTERN_NAMES, doc("scan pattern to request")] = "non-repetitive"
    imu: Annotated[bool, doc("enable and publish the built-in IMU")] = True
    normal_on_start: Annotated[bool, doc("set work mode normal (sampling) when Scout starts")] = True
    standby_on_stop: Annotated[bool, doc("set work mode standby when Scout stops (motor off, no points)")] = True
    mount_xyz: Annotated[Vec3, doc("sensor position in base_link", "m")] = (0.0, 0.0, 0.0)
    mount_rpy: Annotated[Vec3, doc("sensor roll, pitch, yaw in base_link (fixed axes)", "rad")] = (0.0, 0.0, 0.0)
    frame_id: Annotated[str, doc("frame of published clouds and IMU samples", min_length=1)] = "base_link"
    frame_period: Annotated[float, doc("cloud period: points are grouped by sensor timestamp", "s", gt=0.005, le=2.0)] = 0.1
    reorder_window: Annotated[float, doc("how long a frame waits for reordered packets after its end", "s", ge=0, le=0.1)] = 0.002
    check_crc: Annotated[bool, doc("verify the data packets' CRC-32 when it is non-zero")] = True
    rcvbuf: Annotated[int, doc("SO_RCVBUF to request for the point socket (capped by net.core.rmem_max)", "bytes", ge=65536)] = 8 * 2**20
    control_timeout: Annotated[float, doc("wait for a control ACK before retrying (the SDK uses 1 s)", "s", gt=0, le=10)] = 1.0
    control_retries: Annotated[int, doc("retransmissions of a control request before it fails", ge=0, le=10)] = 2
    reconfigure_after: Annotated[float, doc("re-run the control start-up when no data arrived for this long (0 = never)", "s", ge=0)] = 5.0
    cloud_topic: Annotated[str, doc("topic for PointCloud messages", min_length=1)] = "cloud"
    imu_topic: Annotated[str, doc("topic for ImuSample messages", min_length=1)] = "imu.livox"

    def check(self) -> List[str]:
        out: List[str] = []
        out += _ip_problem(self.host, "host")
        if self.advertise_ip:
            out += _ip_problem(self.advertise_ip, "advertise_ip")
        if self.device_ip or not self.discover:
            out += _ip_problem(self.device_ip, "device_ip")
        if self.discover:
            out += _ip_problem(self.discovery_address, "discovery_address")
        if not self.configure:
            if self.port == 0 or self.imu_port == 0:
                out.append("port: 0 (any free port) only works with configure = true, which tells the sensor")
            if self.discover:
                out.append("discover: needs configure = true (a discovered sensor must be told where to send)")
        if self.configure and self.host == "0.0.0.0" and not self.advertise_ip:
            out.append("advertise_ip: required when host is 0.0.0.0 (the sensor must be told a real address)")
        ports = [p for p in (self.port, self.imu_port, self.cmd_port, self.push_port) if p]
        if len(set(ports)) != len(ports):
            out.append("port: port, imu_port, cmd_port and push_port must differ")
        return out


class LivoxEmulatorConfig(LivoxConfig, frozen=True, kw_only=True, tag="livox-emulator"):
    """``type = "livox-emulator"``: the Mid-360 twin on loopback plus the real driver against it.

    Motion and world come from the process's ``[sim]`` scenario. Fault rates are per packet.
    """

    host: Annotated[str, doc("host address (loopback)")] = "127.0.0.1"
    device_ip: Annotated[str, doc("loopback address the twin binds (127.x.y.z)")] = "127.0.0.2"
    base_height: Annotated[float, doc("height of base_link above the floor in the simulated world", "m", ge=0)] = 0.3
    ceiling: Annotated[float, doc("ceiling height of the simulated world (0 = the tallest wall)", "m", ge=0)] = 0.0
    boot_data_type: Annotated[Literal[1, 2, 3], doc("data type the twin sends before it is configured")] = 1
    boot_standby: Annotated[bool, doc("the twin powers on in standby (needs work mode normal to send points)")] = False
    range_noise: Annotated[float, doc("range noise, 1 sigma", "m", ge=0)] = 0.02
    ptp_after: Annotated[float, doc("switch the twin's time_type to PTP after this many simulated seconds (0 = never)", "s", ge=0)] = 0.0
    loss: Annotated[float, doc("injected packet loss", ge=0, le=1)] = 0.0
    reorder: Annotated[float, doc("injected reordering (packet held behind the next)", ge=0, le=1)] = 0.0
    duplicate: Annotated[float, doc("injected duplicates", ge=0, le=1)] = 0.0
    bad_crc: Annotated[float, doc("injected packets with a wrong CRC-32", ge=0, le=1)] = 0.0
    foreign: Annotated[float, doc("injected copies of point packets from a foreign address", ge=0, le=1)] = 0.0
    drop_requests: Annotated[int, doc("control requests the twin ignores at start (exercises retries)", ge=0)] = 0
    seed: Annotated[int, doc("random seed of noise and faults")] = 0

    def check(self) -> List[str]:
        out = super().check()
        if not self.device_ip.startswith("127."):
            out.append("device_ip: the emulator binds a loopback address (127.x.y.z)")
        if self.discover and self.discovery_address.endswith(".255"):
            out.append(
                "discovery_address: a broadcast never reaches the twin's socket bound to a 127.x address; "
                "use device_ip"
            )
        return out
