"""Lakibeam1 2D LiDAR as Scout devices: ``lakibeam`` (the sensor) and ``lakibeam-emulator`` (its twin).

``lakibeam`` binds ``host:port`` (UDP, :class:`drivers.udp_link.UdpLink`), accepts datagrams from
``device_ip`` only, runs them through :class:`drivers.lakibeam.ScanAssembler` and publishes
:class:`runtime.messages.LaserScan` in base_link on ``topic`` (``scan``). With ``[http] enabled`` it
reads ``/api/v1/sensor/overview`` at start (waiting out the device's ~65 s boot), warns about every
disagreement with this config, optionally applies frequency, window and laser-on
(``[http] apply``) and switches the laser off when a mapping session stops
(``[http] laser_off_when_idle``; leave it off on a rover that avoids obstacles with this LiDAR). All
HTTP runs on a one-thread executor, never on the loop.

Status (``scout status``): the device's ``counters`` hold every codec and transport counter (packet
rejections by reason, duplicates, reordering, loss estimates, rejected turns by reason, foreign
datagrams, kernel drops, receive buffer); the ``lakibeam:<name>`` section adds packet and scan rates,
the measured rotation frequency, the scan latency (last packet received -> scan published) and the
HTTP state. The UDP socket is reopened with backoff when binding fails (interface down).

``lakibeam-emulator`` starts :class:`runtime.emulators.lakibeam.LakibeamEmulator` bound to
``device_ip`` (a 127.0.0.x address), posed by the process-wide scenario (``[sim]``) or a static pose,
plus the REST fake when ``[http] enabled``, and then runs exactly the ``lakibeam`` driver against it.

Example (also in tests/lakibeam_example.toml)::

    [devices.lidar]
    type = "lakibeam-emulator"
    port = 2368
    frequency = 30
    resolution = 0.1
    [devices.lidar.mounting]
    x = 0.10
    yaw = 0.0
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import os
import sys
import time
import types
import weakref
from typing import TYPE_CHECKING, Annotated, Any, Callable, Dict, List, Literal, Optional, Tuple

import msgspec
import numpy as np

from drivers import lakibeam as lk
from drivers.lakibeam_http import AsyncLakibeamHttp, HttpError, LakibeamHttp, compare_overview
from drivers.udp_link import UdpLink, normalize_ip
from runtime.commands.common import finite_float, nonneg_float, port_number, positive_int
from runtime.messages import LaserScan, MappingEvent
from runtime.settings.base import DeviceConfig, doc
from runtime.stats import RateMeter, Window

if TYPE_CHECKING:  # pragma: no cover
    from runtime.devices.base import DeviceContext

log = logging.getLogger("scout.lakibeam")

CHAIN = True  # a dead LiDAR must stop the rover
DECODE_NAME = "lakibeam"
DECODE_HELP = "Lakibeam1 UDP payloads (pcap/pcapng or raw 1206-byte payloads) -> one JSON scan per line"


# -- config ---------------------------------------------------------------------------------------


class MountingConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``[devices.<name>.mounting]``: where the sensor sits in base_link."""

    x: Annotated[float, doc("sensor origin, forward of base_link", "m")] = 0.0
    y: Annotated[float, doc("sensor origin, left of base_link", "m")] = 0.0
    yaw: Annotated[float, doc("sensor frame yaw in base_link", "rad", ge=-2 * math.pi, le=2 * math.pi)] = 0.0
    upside_down: Annotated[bool, doc("mounted rolled 180 deg about its x axis (applied before yaw)")] = False


class AzimuthConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``[devices.<name>.azimuth]``: the device's azimuth convention (unverified on hardware; see
    drivers/lakibeam.py). Defaults follow Richbeam's ROS scan node: azimuth 0 points backwards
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


# -- the feed path (shared by live and replay) ------------------------------------------------------


class Feeder:
    """``feed(data, recv, source)``: raw tap, codec, publish (the recording/replay contract).

    Deterministic for the same bytes and receive times: nothing here reads a clock. Returns the
    number of scans published, so the live transport can time the latency around it.
    """

    def __init__(self, ctx: "DeviceContext") -> None:
        cfg: LakibeamConfig = ctx.config  # type: ignore[assignment]
        self.ctx = ctx
        self.topic = cfg.topic
        self.assembler = lk.ScanAssembler(assembler_params(cfg, ctx.name))
        self.packets = RateMeter(2.0)
        self.last_packet: Optional[float] = None

    def __call__(self, data: bytes, recv: float, source: str = "") -> int:
        ctx = self.ctx
        ctx.raw(data, recv, source)
        self.packets.tick(recv)
        self.last_packet = recv
        scans = self.assembler.feed(data, recv)
        for s in scans:
            ctx.publish(self.topic, s)
        return len(scans)


def feeder(ctx: "DeviceContext") -> Feeder:
    return Feeder(ctx)


# -- the live driver ---------------------------------------------------------------------------------

#: running drivers by device context (tests and diagnostics read their live counters)
_DRIVERS: "weakref.WeakKeyDictionary[Any, _Driver]" = weakref.WeakKeyDictionary()


class _Driver:
    """Transport, status and HTTP around one :class:`Feeder`."""

    def __init__(self, ctx: "DeviceContext", http_port: Optional[int] = None) -> None:
        self.ctx = ctx
        self.cfg: LakibeamConfig = ctx.config  # type: ignore[assignment]
        self.feed = feeder(ctx)
        self.latency = Window(1024)
        self.link: Optional[UdpLink] = None
        self.http: Optional[AsyncLakibeamHttp] = None
        self.http_state = "disabled"
        self.http_warnings: List[str] = []
        self.overview: Dict[str, Any] = {}
        self._http_port = http_port if http_port is not None else self.cfg.http.port
        self._tasks: List[asyncio.Task] = []
        self._warned_hz = False
        self._silent_reported = False
        self._last_diag = -math.inf
        self._open_time = time.monotonic()

    # transport callback: time the feed path here, not inside it (it must stay clock-free)
    def _on_datagram(self, data: bytes, addr: Tuple[Any, ...], recv: float) -> None:
        if self.feed(data, recv, f"{addr[0]}:{addr[1]}"):
            self.latency.add(time.monotonic() - recv)

    async def open(self) -> None:
        cfg = self.cfg
        self.link = UdpLink(
            cfg.host,
            cfg.port,
            self._on_datagram,
            source_ip=cfg.device_ip,
            source_port=cfg.device_port or None,
            rcvbuf=cfg.rcvbuf,
            name=f"lakibeam:{self.ctx.name}",
        )
        await self.link.open()
        self._open_time = time.monotonic()
        self.ctx.health.connected(self.link.describe())
        self._silent_reported = False

    def counters(self) -> Dict[str, int]:
        out = dict(self.feed.assembler.stats())
        if self.link is not None:
            for k, v in self.link.stats().items():
                out[f"udp_{k}"] = int(v)
        return out

    def status(self) -> Dict[str, Any]:
        a = self.feed.assembler
        now = time.monotonic()
        return {
            "listen": self.link.describe() if self.link is not None else "closed",
            "packet_rate_hz": round(self.feed.packets.rate(now), 2),
            "expected_packet_rate_hz": round(lk.nominal_packet_rate(self.cfg.frequency, self.cfg.resolution), 2),
            "scan_rate_hz": round(self.ctx.health.rate.rate(now), 2),
            "measured_frequency_hz": None if math.isnan(a.measured_hz) else round(a.measured_hz, 3),
            "beams": a.n,
            "latency_ms": self.latency.summary(1e3),
            "rejections": lk.describe_rejections(a.stats()),
            "http": {"state": self.http_state, "warnings": list(self.http_warnings), "overview": self.overview},
        }

    async def run(self) -> None:
        ctx, cfg = self.ctx, self.cfg
        name = ctx.name
        _DRIVERS[ctx] = self
        ctx.app.status_providers[f"lakibeam:{name}"] = self.status
        if cfg.http.enabled:
            client = LakibeamHttp(cfg.device_ip, self._http_port, timeout=cfg.http.timeout, retries=cfg.http.retries)
            self.http = AsyncLakibeamHttp(client)
            self._tasks.append(asyncio.ensure_future(self._http_start()))
            if cfg.http.laser_off_when_idle:
                self._tasks.append(asyncio.ensure_future(self._follow_mapping()))
        delay = cfg.retry_initial
        try:
            while True:
                if self.link is None or not self.link.is_open:
                    try:
                        await self.open()
                        delay = cfg.retry_initial
                    except OSError as e:
                        ctx.health.lost(f"cannot bind udp {cfg.host}:{cfg.port}: {e.strerror or e}")
                        await asyncio.sleep(delay)
                        delay = min(delay * 2, cfg.retry_max)
                        continue
                await self._watch()
                self.link.close()
                await asyncio.sleep(delay)
        finally:
            for t in self._tasks:
                t.cancel()
            if self.link is not None:
                self.link.close()
            if self.http is not None:
                self.http.close()
            ctx.app.status_providers.pop(f"lakibeam:{name}", None)
            _DRIVERS.pop(ctx, None)

    async def _watch(self) -> None:
        """Refresh counters twice a second; notice silence and a closed socket."""
        ctx, cfg = self.ctx, self.cfg
        assert self.link is not None
        while self.link.is_open:
            await asyncio.sleep(0.5)
            ctx.health.set_counters(self.counters())
            now = time.monotonic()
            a = self.feed.assembler
            if not self._warned_hz and not math.isnan(a.measured_hz) and abs(a.measured_hz - cfg.frequency) > 0.1 * cfg.frequency:
                self._warned_hz = True
                log.warning("%s: the sensor turns at %.1f Hz, the config says %d Hz", ctx.name, a.measured_hz, cfg.frequency)
            last = self.feed.last_packet
            silent = now - (last if last is not None and last > self._open_time else self._open_time)
            if silent > max(3 * cfg.stale_after, 1.0):
                if not self._silent_reported:
                    self._silent_reported = True
                    ctx.health.lost(f"no packets from {cfg.device_ip} for {silent:.1f} s", state="stale")
                if self.http is not None and silent > cfg.http.diagnose_after and now - self._last_diag > 10.0:
                    self._last_diag = now
                    self._tasks.append(asyncio.ensure_future(self._diagnose()))
            elif self._silent_reported and last is not None and now - last < 1.0:
                self._silent_reported = False
                ctx.health.connected(self.link.describe())
        ctx.health.lost(f"socket closed: {self.link.last_error or 'unknown'}")

    async def _http_start(self) -> None:
        cfg, ctx = self.cfg, self.ctx
        assert self.http is not None
        self.http_state = "waiting for the device"
        try:
            ov = await self.http.wait_overview(cfg.http.boot_wait)
            self._check(ov)
            if cfg.http.apply:
                self.http_state = "applying config"
                window = (int(round(cfg.window[0])), int(round(cfg.window[1])))
                await self.http.call("set_scanfreq", cfg.frequency)
                await self.http.call("set_scan_range", window[0], window[1], (ov.scan_start or 45, ov.scan_stop or 315))
                await self.http.call("set_laser", cfg.http.laser)
                log.info(
                    "%s: applied %d Hz, window %d..%d deg, laser %s", ctx.name, cfg.frequency, *window, "on" if cfg.http.laser else "off"
                )
                self._check(await self.http.call("overview"))
            self.http_state = "ok" if not self.http_warnings else "disagrees with config"
        except (HttpError, ValueError) as e:
            self.http_state = f"failed: {e}"
            log.warning("%s: REST API: %s", ctx.name, e)

    def _check(self, ov: Any) -> None:
        cfg = self.cfg
        self.overview = ov.as_dict()
        port = self.link.local_address[1] if self.link is not None and self.link.local_address else cfg.port
        self.http_warnings = compare_overview(ov, cfg.frequency, cfg.resolution, cfg.window, cfg.host, port)
        for w in self.http_warnings:
            log.warning("%s: device and config disagree: %s", self.ctx.name, w)

    async def _diagnose(self) -> None:
        assert self.http is not None
        try:
            ov = await self.http.call("overview")
        except HttpError as e:
            self.ctx.health.lost(f"no packets, and the REST API does not answer ({e})", state="stale")
            return
        self._check(ov)
        if ov.laser_enable is False:
            self.ctx.health.lost("no packets: laser disabled on the device (laser_enable = false)", state="stale")

    async def _follow_mapping(self) -> None:
        """Laser on when a mapping session starts, off when it stops."""
        ctx = self.ctx
        sub = ctx.bus.subscribe("mapping", f"{ctx.name}.laser", depth=ctx.app.cfg.bus.event_depth, policy="all")
        try:
            async for ev in sub:
                if not isinstance(ev, MappingEvent) or self.http is None:
                    continue
                want: Optional[bool] = {"started": True, "stopped": False}.get(ev.event)
                if want is None:
                    continue
                try:
                    await self.http.call("set_laser", want)
                    log.info("%s: laser %s (mapping %s)", ctx.name, "on" if want else "off", ev.event)
                except HttpError as e:
                    log.warning("%s: could not switch the laser %s: %s", ctx.name, "on" if want else "off", e)
        finally:
            sub.close()


async def run(ctx: "DeviceContext") -> None:
    await _Driver(ctx).run()


# -- the emulator device ---------------------------------------------------------------------------

#: running twins by device context, (emulator, REST fake or None): for tests and diagnostics
_TWINS: "weakref.WeakKeyDictionary[Any, Tuple[Any, Any]]" = weakref.WeakKeyDictionary()


async def run_emulator(ctx: "DeviceContext") -> None:
    from runtime.emulators.lakibeam import Faults, LakibeamEmulator, LakibeamHttpFake, StaticPose

    cfg: LakibeamEmulatorConfig = ctx.config  # type: ignore[assignment]
    e = cfg.emulator
    if e.pose == "static":
        from runtime.sim.world import World

        pose: Any = StaticPose(*e.static_pose)
        world: Any = World.default()
        time_source: Any = None
    else:
        from runtime.sim.scenario import scenario_for

        sc = scenario_for(ctx.app)
        pose, world, time_source = sc, sc.world, sc
    m = cfg.mounting
    dest_host = "127.0.0.1" if cfg.host in ("0.0.0.0", "") else cfg.host
    emu = LakibeamEmulator(
        world,
        pose,
        (dest_host, cfg.port),
        bind=(cfg.device_ip, e.source_port),
        frequency=cfg.frequency,
        resolution=cfg.resolution,
        window=cfg.window,
        mounting=lk.Mounting(m.x, m.y, m.yaw, m.upside_down),
        convention=lk.AzimuthConvention(cfg.azimuth.zero, 1 if cfg.azimuth.sense == "ccw" else -1),
        scan_height=e.scan_height,
        max_range=e.max_range,
        noise=e.noise,
        faults=Faults(e.loss, e.reorder, e.duplicate, e.truncate, e.foreign, e.corrupt),
        foreign_ip=e.foreign_ip,
        timestamp_start=e.timestamp_start,
        time_source=time_source,
        seed=e.seed,
        keep_truth=0,
    )
    fake: Optional[LakibeamHttpFake] = None
    http_port: Optional[int] = None
    if cfg.http.enabled:
        fake = LakibeamHttpFake(
            cfg.device_ip, cfg.http.port, emulator=emu, loop=asyncio.get_running_loop(), host_ip=dest_host, host_port=cfg.port
        ).start()
        http_port = fake.address[1]
    drv = _Driver(ctx, http_port=http_port)
    _TWINS[ctx] = (emu, fake)
    started = False
    try:
        # open the driver's socket first so the twin's first packets have somewhere to go
        while True:
            try:
                await drv.open()
                break
            except OSError as err:
                ctx.health.lost(f"cannot bind udp {cfg.host}:{cfg.port}: {err.strerror or err}")
                await asyncio.sleep(cfg.retry_initial)
        assert drv.link is not None and drv.link.local_address is not None
        emu.dest = (dest_host, drv.link.local_address[1])  # the real port when port = 0
        if fake is not None:
            fake.state["host"] = {"ip": dest_host, "port": emu.dest[1]}
        try:
            await emu.start()
        except OSError as err:
            raise RuntimeError(f"emulator cannot bind {cfg.device_ip}:{e.source_port}: {err.strerror or err}") from err
        started = True
        ctx.app.status_providers[f"lakibeam-emulator:{ctx.name}"] = emu.stats
        await drv.run()
    finally:
        if started:
            await emu.stop()
        if fake is not None:
            fake.close()
        _TWINS.pop(ctx, None)
        ctx.app.status_providers.pop(f"lakibeam-emulator:{ctx.name}", None)


# -- decode -------------------------------------------------------------------------------------------


def add_decode_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--resolution", default="auto", help="0.25, 0.1 or auto (from the first valid packet)")
    p.add_argument("--frequency", type=positive_int, default=25, help="nominal scan frequency (a starting guess; it is measured)")
    p.add_argument("--device-ip", default=None, help="pcap: keep only datagrams from this address")
    p.add_argument("--port", type=port_number, default=None, help="pcap: keep only datagrams to this UDP port")
    p.add_argument("--max-missing-packets", type=nonneg_float, default=2.0,
                   help="drop a turn missing more packets' worth of beams than this (as the config key; default 2)")
    p.add_argument("--yaw", type=finite_float, default=0.0, help="mounting yaw (rad)")
    p.add_argument("--upside-down", action="store_true", help="sensor mounted upside down (rolled 180 deg, applied before --yaw)")
    p.add_argument("--no-arrays", action="store_true", help="omit ranges/intensities/time_offsets (summary lines)")


def _scan_json(s: LaserScan, arrays: bool) -> Dict[str, Any]:
    out: Dict[str, Any] = {
        "stamp": round(s.stamp, 6),
        "recv": round(s.recv, 6),
        "device": s.device,
        "frame_id": s.frame_id,
        "angle_min": s.angle_min,
        "angle_increment": s.angle_increment,
        "beams": int(s.ranges.shape[0]),
        "valid": int(np.isfinite(s.ranges).sum()),
        "range_min": s.range_min,
        "range_max": s.range_max,
        "scan_time": round(s.scan_time, 7),
        "origin": list(s.origin),
    }
    if arrays:
        r = np.round(s.ranges.astype(np.float64), 4)
        out["ranges"] = [None if not math.isfinite(v) else v for v in r.tolist()]
        out["intensities"] = np.round(s.intensities.astype(np.float64), 1).tolist()
        out["time_offsets"] = np.round(s.time_offsets.astype(np.float64), 7).tolist()
    return out


def _payloads(path: str, args: argparse.Namespace, summary: Dict[str, Any]) -> Any:
    """(payload, recv) from a pcap/pcapng (capture time) or a raw payload file (time from the
    packets' own µs timestamps, unwrapped: raw files have no receive times)."""
    from drivers.formats import pcap

    if pcap.is_capture(path):
        st = pcap.PcapStats()
        want_ip = normalize_ip(args.device_ip) if args.device_ip else None
        skipped = 0
        for d in pcap.read_udp(path, st):
            if (want_ip and d.src_ip != want_ip) or (args.port and d.dst_port != args.port):
                skipped += 1
                continue
            yield d.payload, d.ts
        summary["pcap"] = st.as_dict()
        summary["pcap"]["filtered_out"] = skipped
        return
    sp = lk.PayloadSplitter()
    t = 0.0
    last_ts: Optional[int] = None
    with open(path, "rb") as f:
        while True:
            chunk = f.read(1 << 16)
            if not chunk:
                break
            for pkt in sp.feed(chunk):
                ts = int.from_bytes(pkt[1200:1204], "little")
                if last_ts is not None:
                    dt = ((ts - last_ts + 0x80000000) & 0xFFFFFFFF) - 0x80000000
                    if dt > 0:
                        t += dt * 1e-6
                        last_ts = ts
                else:
                    last_ts = ts
                yield pkt, t
    sp.finish()
    summary["raw"] = {"packets": sp.packets, "rejected_bytes": sp.rejected_bytes}


def _guess_resolution(path: str, args: argparse.Namespace) -> float:
    for data, _ in _payloads(path, args, {}):
        try:
            pk = lk.decode_packet(data)
        except lk.PacketError:
            continue
        if not math.isnan(pk.step):
            return min(lk.RESOLUTIONS, key=lambda r: abs(r * 100 - pk.step))
    return 0.25


def decode(args: argparse.Namespace) -> int:
    path = args.input
    if not os.path.isfile(path):
        print(f"scout decode lakibeam: no such file: {path}", file=sys.stderr)
        return 2
    try:
        res = _guess_resolution(path, args) if args.resolution == "auto" else float(args.resolution)
        asm = lk.ScanAssembler(
            lk.AssemblerParams(
                resolution=res,
                frequency=float(args.frequency),
                max_missing_packets=args.max_missing_packets,
                mounting=lk.Mounting(yaw=args.yaw, upside_down=args.upside_down),
            )
        )
    except (ValueError, OSError) as e:
        print(f"scout decode lakibeam: {e}", file=sys.stderr)
        return 2
    summary: Dict[str, Any] = {}
    out = sys.stdout
    n = 0
    last = 0.0
    try:
        for data, recv in _payloads(path, args, summary):
            last = recv
            for s in asm.feed(data, recv):
                out.write(json.dumps(_scan_json(s, not args.no_arrays), allow_nan=False) + "\n")
                n += 1
        for s in asm.flush(last):
            out.write(json.dumps(_scan_json(s, not args.no_arrays), allow_nan=False) + "\n")
            n += 1
    except BrokenPipeError:  # `| head`: stop quietly
        return 0
    except Exception as e:  # noqa: BLE001 - a damaged file must give a message, not a traceback
        from drivers.formats.pcap import PcapError

        if isinstance(e, PcapError):
            print(f"scout decode lakibeam: {e}", file=sys.stderr)
            return 2
        raise
    st = asm.stats()
    summary.update(
        {
            "scans": n,
            "resolution_deg": res,
            "beams": asm.n,
            "packets": st["packets"],
            "accepted": st["accepted"],
            "rejected": {k: v for k, v in st.items() if v and k not in ("packets", "accepted", "scans")},
        }
    )
    print(f"lakibeam: {n} scan(s) from {st['packets']} packet(s); rejected: {lk.describe_rejections(st)}", file=sys.stderr)
    print(json.dumps(summary), file=sys.stderr)
    return 0


# -- benchmark -------------------------------------------------------------------------------------


def bench_decode() -> Dict[str, Any]:
    """Packets/s through the full codec + assembler on one core, as a multiple of the sensor's
    fastest packet rate (30 Hz at 0.1°: 562.5 packets/s). Budget: >= 20x."""
    from runtime.emulators.lakibeam import LakibeamEmulator, StaticPose
    from runtime.sim.world import World

    emu = LakibeamEmulator(
        World.default(), StaticPose(8.25, 9.3, 0.3), ("127.0.0.1", 9), frequency=30, resolution=0.1,
        keep_truth=0, timestamp_start=2**32 - 1_000_000,
    )
    emu.reset_timeline(0.0)
    pkts = [emu.packet(p * lk.POINTS_PER_PACKET) for p in range(1125)]  # 2 s of stream, across the u32 wrap
    period = emu.point_period * lk.POINTS_PER_PACKET
    runs = []
    scans = 0
    for _ in range(5):
        asm = lk.ScanAssembler(lk.AssemblerParams(resolution=0.1, frequency=30.0))
        t0 = time.perf_counter()
        k = 0
        for i, d in enumerate(pkts):
            k += len(asm.feed(d, 100.0 + (i + 1) * period))
        runs.append(time.perf_counter() - t0)
        scans = k
    med = float(np.median(runs))
    rate = len(pkts) / med
    line = lk.nominal_packet_rate(30, 0.1)
    return {
        "packets_per_s": round(rate, 1),
        "line_rate_packets_per_s": line,
        "multiple_of_line_rate": round(rate / line, 2),
        "us_per_packet": round(1e6 * med / len(pkts), 2),
        "scans": scans,
        "runs": len(runs),
        "target_multiple": 20.0,
    }


TYPES = {
    "lakibeam": types.SimpleNamespace(
        Config=LakibeamConfig,
        run=run,
        feeder=feeder,
        decode=decode,
        add_decode_args=add_decode_args,
        bench_decode=bench_decode,
        CHAIN=True,
        DECODE_NAME=DECODE_NAME,
        DECODE_HELP=DECODE_HELP,
    ),
    "lakibeam-emulator": types.SimpleNamespace(Config=LakibeamEmulatorConfig, run=run_emulator, feeder=feeder, CHAIN=True),
}
