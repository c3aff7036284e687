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

import asyncio
import logging
import socket
import time
import weakref
from typing import Any, Awaitable, Callable, Dict, List, Optional, Tuple

from drivers import livox_control as lc
from drivers.udp_link import UdpLink
from runtime.aio import wait_for
from runtime.devices.base import DeviceContext
from runtime.devices.contract import DeviceType, Feed

from . import decode as decode_cmd
from .config import LivoxConfig
from .pipeline import Pipeline, feeder
from .ports import _PortMux, _acquire, _release

log = logging.getLogger("scout.livox")

# -- the live device ----------------------------------------------------------------------------------


class _Live:
    """Sockets, control channel and bookkeeping of one running ``livox`` device."""

    def __init__(self, ctx: DeviceContext) -> None:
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
        out: Dict[str, int] = self.pipe.decoder.counters()
        out["foreign"] = self.pipe.foreign
        if self.point is not None:
            s = self.point.link.stats()
            out["foreign"] += self.point.foreign
            out["kernel_drops"] = s["kernel_drops"]
            out["rcvbuf_granted"] = s["rcvbuf_granted"]
            out["callback_errors"] = s["callback_errors"]
        if self.imu is not None:
            out["foreign"] += self.imu.foreign
            s = self.imu.link.stats()
            # (issue 17: a starved loop reads the IMU socket late too; what its buffer held, and lost)
            out["imu_kernel_drops"] = s["kernel_drops"]
            out["imu_rcvbuf_granted"] = s["rcvbuf_granted"]
        if self.channel is not None:
            for k, v in self.channel.client.counters().items():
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
    ctx: DeviceContext,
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


async def _shutdown(ctx: DeviceContext) -> None:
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


class Livox(DeviceType):
    """``type = "livox"``: a Livox Mid-360 (points, IMU) over UDP, configured through its control port."""

    name = "livox"
    config = LivoxConfig
    chain = True
    twin = "livox-emulator"
    decode_help = "decode Livox Mid-360 point/IMU packets (pcap, or raw concatenated payloads)"
    decoder = decode_cmd

    async def run(self, ctx: DeviceContext) -> None:
        await _run_driver(ctx)

    async def shutdown(self, ctx: DeviceContext) -> None:
        await _shutdown(ctx)

    def feeder(self, ctx: DeviceContext) -> Optional[Feed]:
        return feeder(ctx)
