"""The Livox Mid-360 as Scout devices: ``livox`` (a real sensor) and ``livox-emulator`` (the twin).

Data path: the sensor sends point packets to the host's ``port`` (56301) and IMU packets to
``imu_port`` (56401). Each port is one socket per process shared by every Mid-360 that sends to it:
datagrams are routed by source IP to that sensor's codec (:class:`drivers.livox.LivoxDecoder`), and
datagrams from any other address are dropped and counted as ``foreign`` (protocols.md §5: several
LiDARs can share the ports; key everything on the source IP). The codec publishes one
:class:`~runtime.messages.PointCloud` per frame on ``cloud`` (base_link, mount transform applied) and
every :class:`~runtime.messages.ImuSample` on ``imu.livox`` (rotated into base_link).

Control path (protocols.md §2.6, the SDK's start-up order): optionally discover the sensor by
broadcast; write the host IP and ports for state pushes, points and IMU (0x0100 keys 0x0005-0x0007);
write data type, scan pattern, IMU enable and work mode normal; on stop, work mode standby (when
``standby_on_stop``). Requests are matched by seq_num and cmd_id, time out after ``control_timeout``
and are retried ``control_retries`` times; a refusal is reported with its decoded return code and key.
A failed configuration does not stop the data path (a sensor configured earlier keeps sending): it is
shown in status and retried with backoff, and re-run when the data stays silent for
``reconfigure_after`` seconds (a sensor that rebooted comes back in its boot work mode).

Recording and replay: :func:`feeder` is the one entry of received data packets (``ctx.raw`` first),
so ``scout replay`` drives the same codec with the same bytes and receive times.
"""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import json
import logging
import math
import socket
import sys
import time
import types
import weakref
from typing import TYPE_CHECKING, Annotated, Any, Awaitable, Callable, Dict, List, Literal, Optional, Tuple

import numpy as np

from drivers import livox as codec
from drivers import livox_control as lc
from drivers.udp_link import UdpLink, normalize_ip
from runtime.aio import wait_for
from runtime.commands.common import positive_float
from runtime.messages import ImuSample, PointCloud
from runtime.settings.base import DeviceConfig, doc

if TYPE_CHECKING:  # pragma: no cover
    from runtime.devices.base import DeviceContext

log = logging.getLogger("scout.livox")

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


# -- data pipeline (shared by live and replay) -------------------------------------------------------


def _make_decoder(ctx: "DeviceContext") -> codec.LivoxDecoder:
    cfg: LivoxConfig = ctx.config  # type: ignore[assignment]
    return codec.LivoxDecoder(
        ctx.name,
        frame_period=cfg.frame_period,
        reorder_window=cfg.reorder_window,
        mount=codec.Mount(tuple(cfg.mount_xyz), tuple(cfg.mount_rpy)),  # type: ignore[arg-type]
        frame_id=cfg.frame_id,
        imu_frame_id=cfg.frame_id,
        check_crc=cfg.check_crc,
    )


class Pipeline:
    """``feed(data, recv, source)``: a received data packet -> recorder tap, codec, bus."""

    def __init__(self, ctx: "DeviceContext") -> None:
        cfg: LivoxConfig = ctx.config  # type: ignore[assignment]
        self.ctx = ctx
        self.decoder = _make_decoder(ctx)
        self.cloud_topic = cfg.cloud_topic
        self.imu_topic = cfg.imu_topic
        self.publish_imu = cfg.imu
        self.device_ip: Optional[str] = cfg.device_ip or None
        self.foreign = 0
        self.last_data = -math.inf
        self.frames_published = 0

    def __call__(self, data: bytes, recv: float, source: str = "") -> None:
        ctx = self.ctx
        ctx.raw(data, recv, source)
        if source and self.device_ip is not None and source.rsplit(":", 1)[0] != self.device_ip:
            self.foreign += 1
            return
        if self.decoder.feed(data, recv):
            self.last_data = recv
        self._publish()

    def _publish(self) -> None:
        out = self.decoder.drain()
        if not out:
            return
        ctx = self.ctx
        for m in out:
            if isinstance(m, ImuSample):
                if self.publish_imu:
                    ctx.publish(self.imu_topic, m)
            elif isinstance(m, PointCloud):
                self.frames_published += 1
                ctx.publish(self.cloud_topic, m)
            else:
                ctx.log.warning("%s", m.detail)
                ctx.health.count(f"notice_{m.kind}")

    def poll(self, now: float) -> None:
        self.decoder.poll(now)
        self._publish()

    def flush(self) -> None:
        self.decoder.flush()
        self._publish()


def feeder(ctx: "DeviceContext") -> Pipeline:
    """The recording/replay contract: the callable every received data datagram goes through."""
    return Pipeline(ctx)


# -- the live device ----------------------------------------------------------------------------------


class _Live:
    """Sockets, control channel and bookkeeping of one running ``livox`` device."""

    def __init__(self, ctx: "DeviceContext") -> None:
        self.ctx = ctx
        self.cfg: LivoxConfig = ctx.config  # type: ignore[assignment]
        self.pipe = Pipeline(ctx)
        self.muxes: List[Tuple[_PortMux, str]] = []
        self.point: Optional[_PortMux] = None
        self.imu: Optional[_PortMux] = None
        self.cmd: Optional[_PortMux] = None
        self.push: Optional[_PortMux] = None
        self.channel: Optional[lc.ControlChannel] = None
        self.device_ip = self.cfg.device_ip
        self.configured = False
        self.control_error = ""
        self.counters: Dict[str, int] = {"configures": 0, "configure_failures": 0, "pushes": 0, "reconfigures": 0}
        self.work_state = ""
        self.sn = ""
        self.watch_from = time.monotonic()  # silence is measured from here or the last data packet

    # sockets -----------------------------------------------------------------------------------
    async def open(self) -> None:
        cfg = self.cfg
        ip = self.device_ip

        def data_cb(data: bytes, addr: Tuple[Any, ...], recv: float) -> None:
            self.pipe(data, recv, f"{addr[0]}:{addr[1]}")

        self.point = await self._acquire(cfg.port, cfg.rcvbuf, "livox-points", ip, data_cb)
        if cfg.imu:
            self.imu = await self._acquire(cfg.imu_port, 1 << 20, "livox-imu", ip, data_cb)
        if cfg.configure:
            self.cmd = await self._acquire(cfg.cmd_port, 1 << 18, "livox-cmd", ip, self._on_cmd)
            self.push = await self._acquire(cfg.push_port, 1 << 18, "livox-push", ip, self._on_push)
            self.channel = lc.ControlChannel(
                self._send_cmd,
                (ip, cfg.lidar_cmd_port),
                timeout=cfg.control_timeout,
                retries=cfg.control_retries,
            )

    async def _acquire(self, port: int, rcvbuf: int, name: str, ip: str, cb: Callable[..., None]) -> _PortMux:
        mux = await _acquire(self.cfg.host, port, rcvbuf, name, ip, cb)
        self.muxes.append((mux, ip))
        return mux

    def close(self) -> None:
        if self.channel is not None:
            self.channel.close()
        for mux, ip in self.muxes:
            _release(mux, ip)
        self.muxes.clear()

    def _send_cmd(self, data: bytes, addr: Tuple[str, int]) -> None:
        assert self.cmd is not None
        self.cmd.link.sendto(data, addr)

    def _on_cmd(self, data: bytes, addr: Tuple[Any, ...], recv: float) -> None:
        if self.channel is not None:
            self.channel.feed(data, (addr[0], addr[1]), recv)

    def _on_push(self, data: bytes, addr: Tuple[Any, ...], recv: float) -> None:
        try:
            f = lc.parse_frame(data)
            entries = lc.decode_kv(f.data) if f.cmd_id == lc.CMD_PUSH else []
        except lc.ControlError:
            self.ctx.health.count("bad_push")
            return
        self.counters["pushes"] += 1
        for k, v in entries:
            if k == lc.KEY_CUR_WORK_STATE:
                self.work_state = str(lc.describe_value(k, v))

    # control -----------------------------------------------------------------------------------
    def advertise(self) -> str:
        return self.cfg.advertise_ip or self.cfg.host

    async def discover(self) -> str:
        """Broadcast discovery on the host's discovery port; returns the chosen sensor's IP."""
        cfg = self.cfg
        replies: "asyncio.Queue[Tuple[bytes, Tuple[str, int]]]" = asyncio.Queue(maxsize=64)

        def on(data: bytes, addr: Tuple[Any, ...], recv: float) -> None:
            if not replies.full():
                replies.put_nowait((data, (addr[0], addr[1])))

        link = UdpLink(cfg.host, cfg.discovery_port, on, rcvbuf=1 << 18, name="livox-discovery")
        await link.open()
        try:
            assert link.sock is not None
            link.sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            found = await lc.discover(
                link.sendto,
                replies,
                (cfg.discovery_address, cfg.lidar_discovery_port),
                timeout=cfg.control_timeout,
                want=cfg.device_ip or None,
            )
        finally:
            link.close()
        if not found:
            raise lc.ControlTimeout(f"no Mid-360 answered discovery at {cfg.discovery_address}")
        pick = [f for f in found if not cfg.device_ip or f.ip == cfg.device_ip]
        if not pick:
            raise lc.ControlTimeout(
                f"discovery found {', '.join(f.ip for f in found)} but not device_ip {cfg.device_ip}"
            )
        info = pick[0]
        self.sn = info.sn
        self.ctx.log.info("discovered %s %s at %s (command port %d)", info.type_name, info.sn, info.ip, info.cmd_port)
        if info.ip != self.device_ip:
            await self._rekey(info.ip)
        if self.channel is not None:
            self.channel.dest = (info.ip, info.cmd_port)
        return info.ip

    async def _rekey(self, ip: str) -> None:
        """Route the ports for a newly learned sensor IP."""
        for mux, old in self.muxes:
            cb = mux.routes.pop(old, None)
            if cb is not None:
                mux.routes[ip] = cb
        self.muxes = [(m, ip) for m, _ in self.muxes]
        self.device_ip = ip
        self.pipe.device_ip = ip

    async def configure(self) -> None:
        """The SDK's start-up writes (protocols.md §2.6); raises ControlTimeout / ControlRejected."""
        cfg = self.cfg
        ch = self.channel
        assert ch is not None and self.point is not None
        if cfg.discover:
            await self.discover()
        entries = lc.configure_entries(
            self.advertise(),
            state_port=self.push.port if self.push is not None else cfg.push_port,
            point_port=self.point.port,
            imu_port=self.imu.port if self.imu is not None else cfg.imu_port,
            lidar_state_port=cfg.lidar_push_port,
            lidar_point_port=cfg.lidar_point_port,
            lidar_imu_port=cfg.lidar_imu_port,
        )
        await ch.write(entries)
        modes = [
            (lc.KEY_PCL_DATA_TYPE, lc.u8(cfg.data_type)),
            (lc.KEY_PATTERN_MODE, lc.u8(lc.PATTERNS[cfg.pattern])),
            (lc.KEY_IMU_DATA_EN, lc.u8(1 if cfg.imu else 0)),
        ]
        if cfg.normal_on_start:
            modes.append((lc.KEY_WORK_MODE, lc.u8(lc.WORK_MODE_NORMAL)))
        try:
            await ch.write(modes)
        except lc.ControlRejected as e:
            if e.ret_code != 0x21:  # "needs a reboot": accepted, takes effect later; say so
                raise
            self.ctx.log.warning("%s", e)
        try:
            info = await ch.inquire([lc.KEY_SN, lc.KEY_CUR_WORK_STATE])
            self.sn = str(lc.describe_value(lc.KEY_SN, info.get(lc.KEY_SN, b"")))
            self.work_state = str(lc.describe_value(lc.KEY_CUR_WORK_STATE, info.get(lc.KEY_CUR_WORK_STATE, b"")))
        except (lc.ControlRejected, lc.ControlTimeout, lc.ControlError) as e:
            self.ctx.log.info("inquire after configuration failed (not needed to run): %s", e)
        self.configured = True
        self.control_error = ""
        self.counters["configures"] += 1

    async def standby(self) -> None:
        if self.channel is None:
            return
        await self.channel.write([(lc.KEY_WORK_MODE, lc.u8(lc.WORK_MODE_STANDBY))])

    # status ------------------------------------------------------------------------------------
    def stats(self) -> Dict[str, int]:
        out: Dict[str, int] = dict(self.pipe.decoder.stats())
        out["foreign"] = self.pipe.foreign
        if self.point is not None:
            s = self.point.link.stats()
            out["foreign"] += self.point.foreign
            out["kernel_drops"] = s["kernel_drops"]
            out["rcvbuf_granted"] = s["rcvbuf_granted"]
            out["callback_errors"] = s["callback_errors"]
        if self.imu is not None:
            out["foreign"] += self.imu.foreign
            out["imu_kernel_drops"] = self.imu.link.stats()["kernel_drops"]
        if self.channel is not None:
            for k, v in self.channel.client.counters.items():
                out[f"control_{k}"] = v
        out.update(self.counters)
        return out

    def detail(self) -> str:
        cfg = self.cfg
        parts = [f"{self.device_ip} -> {cfg.host}:{self.point.port if self.point else cfg.port}"]
        if self.sn:
            parts.append(f"sn {self.sn}")
        if self.work_state:
            parts.append(f"state {self.work_state}")
        if self.control_error:
            parts.append(f"control: {self.control_error}")
        return ", ".join(parts)


_LIVE: "weakref.WeakKeyDictionary[Any, _Live]" = weakref.WeakKeyDictionary()


async def _control_loop(live: _Live) -> None:
    """Configure with backoff; re-run it when data stays silent (a sensor that rebooted)."""
    cfg = live.cfg
    ctx = live.ctx
    delay = 1.0
    while True:
        try:
            await live.configure()
            ctx.log.info("configured: %s", live.detail())
            delay = 1.0
        except (lc.ControlTimeout, lc.ControlRejected, lc.ControlError, OSError) as e:
            live.counters["configure_failures"] += 1
            live.control_error = str(e)
            ctx.log.warning("configuration failed (retry in %.0f s): %s", delay, e)
            await asyncio.sleep(delay)
            delay = min(delay * 2.0, 30.0)
            continue
        # watch for silence
        while True:
            await asyncio.sleep(0.5)
            if cfg.reconfigure_after <= 0:
                continue
            idle = time.monotonic() - max(live.pipe.last_data, live.watch_from)
            if idle > cfg.reconfigure_after:
                live.counters["reconfigures"] += 1
                ctx.log.warning("no data for %.1f s: configuring the sensor again", idle)
                live.watch_from = time.monotonic()
                break


async def _run_driver(
    ctx: "DeviceContext",
    on_stats: Optional[Callable[[Dict[str, int]], None]] = None,
    on_open: Optional[Callable[[], Awaitable[None]]] = None,
    before_close: Optional[Callable[[], Awaitable[None]]] = None,
) -> None:
    """Bind (with backoff), configure, publish; ``on_open`` runs once the sockets are bound and
    routed, ``before_close`` before they are released (the twin's start and stop: on a shared port a
    twin that streams while its route is absent would count as the other sensors' foreign traffic)."""
    cfg: LivoxConfig = ctx.config  # type: ignore[assignment]
    delay = 1.0
    while True:
        live = _Live(ctx)
        try:
            await live.open()
        except OSError as e:
            live.close()
            ctx.health.lost(f"cannot bind {cfg.host} ports {cfg.port}/{cfg.imu_port}: {e}")
            await asyncio.sleep(delay)
            delay = min(delay * 2.0, 30.0)
            continue
        break
    _LIVE[ctx] = live
    control: Optional["asyncio.Future[None]"] = None
    try:
        if on_open is not None:
            await on_open()
        ctx.health.connected(live.detail())
        control = asyncio.ensure_future(_control_loop(live)) if cfg.configure else None
        while True:
            for _ in range(10):
                await asyncio.sleep(0.05)
                live.pipe.poll(time.monotonic())
            stats = live.stats()
            if on_stats is not None:
                on_stats(stats)
            ctx.health.set_counters(stats)
            ctx.health.detail = live.detail()
    finally:
        if control is not None:
            control.cancel()
            try:
                await control
            except (asyncio.CancelledError, Exception):  # noqa: BLE001 - closing anyway
                pass
        try:
            if before_close is not None:
                await before_close()
        finally:
            live.pipe.flush()
            live.close()
            _LIVE.pop(ctx, None)


async def _run_livox(ctx: "DeviceContext") -> None:
    await _run_driver(ctx)


async def _shutdown(ctx: "DeviceContext") -> None:
    """Work mode standby before the sockets close (when configured to)."""
    live = _LIVE.get(ctx)
    cfg: LivoxConfig = ctx.config  # type: ignore[assignment]
    if live is None or not cfg.configure or not cfg.standby_on_stop or live.channel is None:
        return
    try:
        await wait_for(live.standby(), cfg.control_timeout * (cfg.control_retries + 1) + 0.5)
        ctx.log.info("sensor set to standby")
    except (lc.ControlTimeout, lc.ControlRejected, asyncio.TimeoutError, OSError) as e:
        ctx.log.warning("could not set standby on stop: %s", e)


# -- the emulator device ------------------------------------------------------------------------------


def emulator_options(cfg: LivoxEmulatorConfig) -> Any:
    from runtime.emulators import livox as emu

    return emu.EmulatorOptions(
        device_ip=cfg.device_ip,
        cmd_port=cfg.lidar_cmd_port,
        point_port=cfg.lidar_point_port,
        imu_port=cfg.lidar_imu_port,
        state_port=cfg.lidar_push_port,
        discovery_port=cfg.lidar_discovery_port if cfg.discover else 0,
        host_ip=cfg.advertise_ip or cfg.host,
        # with ephemeral host ports the twin has no destination until the driver configures it
        # (port 0 = silent), instead of spraying the default ports of whatever else runs here
        host_point_port=cfg.port,
        host_imu_port=cfg.imu_port,
        host_state_port=cfg.push_port,
        data_type=cfg.boot_data_type,
        work_mode=lc.WORK_MODE_STANDBY if cfg.boot_standby else lc.WORK_MODE_NORMAL,
        mount_xyz=tuple(cfg.mount_xyz),  # type: ignore[arg-type]
        mount_rpy=tuple(cfg.mount_rpy),  # type: ignore[arg-type]
        base_height=cfg.base_height,
        ceiling=cfg.ceiling or None,
        range_noise=cfg.range_noise,
        ptp_after=cfg.ptp_after or None,
        faults=emu.Faults(
            loss=cfg.loss,
            reorder=cfg.reorder,
            duplicate=cfg.duplicate,
            bad_crc=cfg.bad_crc,
            foreign=cfg.foreign,
            drop_requests=cfg.drop_requests,
        ),
        seed=cfg.seed,
    )


async def _run_emulator(ctx: "DeviceContext") -> None:
    from runtime.emulators import livox as emu
    from runtime.sim.scenario import scenario_for

    cfg: LivoxEmulatorConfig = ctx.config  # type: ignore[assignment]
    sc = scenario_for(ctx.app)
    twin = emu.LivoxEmulator(emulator_options(cfg), sc, world=sc.world, clock=sc.now)

    async def start() -> None:
        # after the driver's sockets are routed: a sensor on a shared port streaming before its
        # route exists is counted as foreign by the port (CI saw 34 such packets at start)
        await twin.start()
        ctx.log.info("Mid-360 twin on %s", cfg.device_ip)
        _TWINS[ctx] = twin

    async def stop() -> None:
        _TWINS.pop(ctx, None)
        await twin.stop()

    def merge(stats: Dict[str, int]) -> None:
        for k, v in twin.counters.items():
            stats[f"emu_{k}"] = v

    try:
        await _run_driver(ctx, merge, on_open=start, before_close=stop)
    finally:
        await stop()


_TWINS: "weakref.WeakKeyDictionary[Any, Any]" = weakref.WeakKeyDictionary()


# -- scout decode livox -------------------------------------------------------------------------------


def add_decode_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--frames", action="store_true", help="one object per assembled frame instead of per packet")
    p.add_argument("--device-ip", default="", help="only packets from this source (pcap); default: every source")
    p.add_argument("--frame-period", type=positive_float, default=0.1, help="frame period for --frames (s, default 0.1)")
    p.add_argument("--no-points", action="store_true", help="counts and times only, no point arrays")


def _points_json(xyz: np.ndarray, refl: np.ndarray, tag: np.ndarray) -> List[List[float]]:
    xyz = np.round(xyz.astype(np.float64), 4)
    return [[float(a), float(b), float(c), int(r), int(t)] for (a, b, c), r, t in zip(xyz.tolist(), refl.tolist(), tag.tolist())]


def _iter_input(path: str, stats: Dict[str, Any]) -> Any:
    """(recv seconds, source "ip:port", payload) from a pcap/pcapng or a raw payload file."""
    from drivers.formats import pcap

    if pcap.is_capture(path):
        pst = pcap.PcapStats()
        stats["pcap"] = pst
        for d in pcap.read_udp(path, pst):
            yield d.ts, f"{d.src_ip}:{d.src_port}", d.payload
        return
    with open(path, "rb") as f:
        blob = f.read()
    stats["raw_skipped_bytes"] = 0
    for _off, payload, skipped in codec.split_raw(blob):
        stats["raw_skipped_bytes"] += skipped
        if payload is None:
            continue
        ts = codec.HEADER.unpack_from(payload)[-1]
        yield ts * 1e-9, "", payload


def decode(args: argparse.Namespace) -> int:
    """``scout decode livox FILE``: JSON per packet (or per frame); a rejection summary on stderr."""
    stats: Dict[str, Any] = {}
    decoders: Dict[str, codec.LivoxDecoder] = {}
    rejected: Dict[str, int] = {}
    controls = 0
    n_out = 0
    want = args.device_ip
    out = sys.stdout

    def emit(obj: Dict[str, Any]) -> None:
        nonlocal n_out
        out.write(json.dumps(obj, allow_nan=False) + "\n")
        n_out += 1

    def frame_obj(src: str, m: Any) -> Dict[str, Any]:
        o: Dict[str, Any] = {
            "type": "frame",
            "source": src,
            "stamp": round(m.stamp, 9),
            "points": int(m.xyz.shape[0]),
            "span_s": round(float(m.time_offsets[-1]) if m.xyz.shape[0] else 0.0, 6),
        }
        if not args.no_points:
            o["xyz_refl_tag"] = _points_json(m.xyz, m.reflectivity, m.tag)
            o["time_offsets"] = [round(float(t), 7) for t in m.time_offsets.tolist()]
        return o

    try:
        for recv, src, payload in _iter_input(args.input, stats):
            ip = src.rsplit(":", 1)[0] if src else ""
            if want and ip != want:
                rejected["other_source"] = rejected.get("other_source", 0) + 1
                continue
            if payload[:1] == b"\xaa":
                try:
                    f = lc.parse_frame(payload)
                except lc.ControlError as e:
                    rejected[f"control_{e.reason}"] = rejected.get(f"control_{e.reason}", 0) + 1
                    continue
                controls += 1
                if not args.frames:
                    emit(
                        {
                            "type": "control",
                            "source": src,
                            "recv": recv,
                            "cmd_id": f.cmd_id,
                            "cmd": lc.CMD_NAMES.get(f.cmd_id, "unknown"),
                            "ack": f.is_ack,
                            "seq": f.seq,
                            "data": f.data.hex(),
                        }
                    )
                continue
            if args.frames:
                dec = decoders.get(ip)
                if dec is None:
                    dec = decoders[ip] = codec.LivoxDecoder(ip or "livox", frame_period=args.frame_period)
                dec.feed(payload, recv)
                for m in dec.drain():
                    if isinstance(m, PointCloud):
                        emit(frame_obj(src, m))
                continue
            try:
                p = codec.decode_packet(payload)
            except codec.PacketError as e:
                rejected[e.reason] = rejected.get(e.reason, 0) + 1
                continue
            h = p.header
            o: Dict[str, Any] = {
                "type": "imu" if isinstance(p, codec.ImuPacket) else "points",
                "source": src,
                "recv": recv,
                "data_type": h.data_type,
                "udp_cnt": h.udp_cnt,
                "timestamp_ns": h.timestamp,
                "time_type": h.time_type,
                "dot_num": h.dot_num,
            }
            if isinstance(p, codec.ImuPacket):
                o["gyro"] = [round(v, 7) for v in p.gyro]
                o["accel"] = [round(v, 6) for v in p.accel]
            else:
                o["time_interval_us"] = h.time_interval / 10.0
                o["points_valid"] = int(p.xyz.shape[0])
                o["points_zero"] = p.zero
                if not args.no_points:
                    o["xyz_refl_tag"] = _points_json(p.xyz, p.reflectivity, p.tag)
            emit(o)
        for ip, dec in decoders.items():
            dec.flush()
            for m in dec.drain():
                if isinstance(m, PointCloud):
                    emit(frame_obj(ip, m))
    except OSError as e:
        print(f"scout decode livox: {e}", file=sys.stderr)
        return 1
    except Exception as e:  # pcap.PcapError and the like: a clean message, not a traceback
        from drivers.formats import pcap

        if isinstance(e, pcap.PcapError):
            print(f"scout decode livox: {args.input}: {e}", file=sys.stderr)
            return 1
        raise
    summary: Dict[str, Any] = {"output_objects": n_out, "control_frames": controls, "rejected": rejected}
    for ip, dec in decoders.items():
        summary.setdefault("streams", {})[ip or "raw"] = {k: v for k, v in dec.stats().items() if v}
    if "pcap" in stats:
        summary["pcap"] = stats["pcap"].as_dict()
    if "raw_skipped_bytes" in stats:
        summary["raw_skipped_bytes"] = stats["raw_skipped_bytes"]
    print("livox: " + json.dumps(summary), file=sys.stderr)
    return 0


# -- benchmark ----------------------------------------------------------------------------------------


def bench_decode() -> Dict[str, Any]:
    """Decode throughput on one core (codec only, synthetic line-rate traffic), per data type."""
    out: Dict[str, Any] = {}
    for dt in (1, 2, 3):
        r = codec.bench(packets=10_000, data_type=dt, repeats=5)
        out[f"type{dt}"] = {
            "packets_per_s": r["point_packets_per_s"],
            "points_per_s": r["points_per_s"],
            "line_rate_multiple": r["line_rate_multiple"],
        }
    out["line_rate_points_per_s"] = codec.LINE_RATE_POINTS
    out["line_rate_multiple"] = min(v["line_rate_multiple"] for k, v in out.items() if k.startswith("type"))
    out["target"] = ">= 10x"
    return out


TYPES = {
    "livox": types.SimpleNamespace(
        Config=LivoxConfig,
        run=_run_livox,
        shutdown=_shutdown,
        CHAIN=True,
        decode=decode,
        add_decode_args=add_decode_args,
        DECODE_HELP="decode Livox Mid-360 point/IMU packets (pcap, or raw concatenated payloads)",
        bench_decode=bench_decode,
        feeder=feeder,
    ),
    "livox-emulator": types.SimpleNamespace(
        Config=LivoxEmulatorConfig,
        run=_run_emulator,
        shutdown=_shutdown,
        CHAIN=True,
        feeder=feeder,
    ),
}
