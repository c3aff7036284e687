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

import asyncio
import logging
import math
import time
import weakref
from typing import Any, Dict, List, Optional, Tuple

from drivers import lakibeam as lk
from drivers.lakibeam_http import AsyncLakibeamHttp, HttpError, LakibeamHttp, compare_overview
from drivers.udp_link import UdpLink
from runtime.devices.base import DeviceContext
from runtime.devices.contract import DeviceType, Feed
from runtime.messages import MappingEvent
from runtime.stats import RateMeter, Window

from . import decode as decode_cmd
from .config import LakibeamConfig, assembler_params

log = logging.getLogger("scout.lakibeam")

# -- the feed path (shared by live and replay) ------------------------------------------------------


class Feeder:
    """``feed(data, recv, source)``: raw tap, codec, publish (the recording/replay contract).

    Deterministic for the same bytes and receive times: nothing here reads a clock. Returns the
    number of scans published, so the live transport can time the latency around it.
    """

    def __init__(self, ctx: DeviceContext) -> None:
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


def feeder(ctx: DeviceContext) -> Feeder:
    return Feeder(ctx)


# -- the live driver ---------------------------------------------------------------------------------

#: running drivers by device context (tests and diagnostics read their live counters)
_DRIVERS: "weakref.WeakKeyDictionary[Any, _Driver]" = weakref.WeakKeyDictionary()


class _Driver:
    """Transport, status and HTTP around one :class:`Feeder`."""

    def __init__(self, ctx: DeviceContext, http_port: Optional[int] = None) -> None:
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
        out = dict(self.feed.assembler.counters())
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
            "rejections": lk.describe_rejections(a.counters()),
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


async def run(ctx: DeviceContext) -> None:
    await _Driver(ctx).run()


class Lakibeam(DeviceType):
    """``type = "lakibeam"``: the Lakibeam1 2D LiDAR over UDP (plus its REST API when enabled)."""

    name = "lakibeam"
    config = LakibeamConfig
    chain = True  # a dead LiDAR must stop the rover
    twin = "lakibeam-emulator"
    decode_help = "Lakibeam1 UDP payloads (pcap/pcapng or raw 1206-byte payloads) -> one JSON scan per line"
    decoder = decode_cmd

    async def run(self, ctx: DeviceContext) -> None:
        await run(ctx)

    def feeder(self, ctx: DeviceContext) -> Optional[Feed]:
        return feeder(ctx)
