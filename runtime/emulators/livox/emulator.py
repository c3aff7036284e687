"""The asyncio Mid-360 twin: sockets, control answers, the packet pacing loop.
"""

from __future__ import annotations

import asyncio
import logging
import math
import random
import struct
import time
import zlib
from typing import Any, Callable, Dict, Optional, Tuple

from drivers import livox_control as lc
from runtime.sim.world import World

from .geometry import IMU_PERIOD_NS, PACKET_PERIOD_NS, POINTS
from .packets import PacketSource
from .state import EmulatorOptions, TwinState

log = logging.getLogger("scout.emulator.livox")

# -- the asyncio twin ---------------------------------------------------------------------------------


class _Sock(asyncio.DatagramProtocol):
    def __init__(self, on_datagram: Optional[Callable[[bytes, Tuple[str, int]], None]] = None) -> None:
        self.on_datagram = on_datagram
        self.transport: Optional[asyncio.DatagramTransport] = None
        self.errors = 0

    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: Tuple[Any, ...]) -> None:
        if self.on_datagram is not None:
            self.on_datagram(data, (addr[0], addr[1]))

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable while nobody listens
        self.errors += 1


class LivoxEmulator:
    """The twin on the loop: bound to ``device_ip`` on the Mid-360's ports, paced by simulated time.

    ``clock()`` returns simulated seconds (a :class:`runtime.sim.scenario.Scenario`'s ``now``, or host
    time since start by default); every ``tick`` the packets that became due are sent.
    """

    def __init__(
        self,
        options: EmulatorOptions,
        pose: Any,
        world: Any = None,
        clock: Optional[Callable[[], float]] = None,
    ) -> None:
        if world is None:
            world = getattr(pose, "world", None)
        if world is None:
            world = World.default()
        self.opt = options
        self.state = TwinState(options)
        self.source = PacketSource(options, world, pose)
        self._t0 = time.monotonic()
        self.clock = clock or (lambda: time.monotonic() - self._t0)
        self._rand = random.Random(options.seed + 1)
        self._socks: Dict[str, _Sock] = {}
        self._task: Optional[asyncio.Task] = None
        self._held: Optional[Tuple[str, bytes, Tuple[str, int]]] = None  # (socket, data, dest)
        self._next_point_t: Optional[float] = None
        self._next_imu_t: Optional[float] = None
        self._silent_until = -math.inf
        self._reboot_pending = False
        self.counters: Dict[str, int] = {
            "point_packets": 0,
            "imu_packets": 0,
            "points": 0,
            "lost": 0,
            "reordered": 0,
            "duplicated": 0,
            "bad_crc": 0,
            "foreign": 0,
            "backlog_skipped": 0,
            "reboots": 0,
            "send_errors": 0,
        }

    @property
    def foreign_ip(self) -> str:
        if self.opt.foreign_ip:
            return self.opt.foreign_ip
        a = self.opt.device_ip.split(".")
        a[-1] = str((int(a[-1]) + 100) % 254 + 1)
        return ".".join(a)

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        o = self.opt

        async def bind(name: str, port: int, handler: Any = None, ip: Optional[str] = None) -> None:
            tr, proto = await loop.create_datagram_endpoint(lambda: _Sock(handler), local_addr=(ip or o.device_ip, port))
            self._socks[name] = proto  # type: ignore[assignment]

        try:
            await bind("cmd", o.cmd_port, self._on_control)
            if o.discovery_port:
                await bind("discovery", o.discovery_port, self._on_control)
            await bind("point", o.point_port)
            await bind("imu", o.imu_port)
            if o.faults.foreign > 0:
                await bind("foreign", o.point_port, ip=self.foreign_ip)
        except OSError:
            self.close()
            raise
        self._next_point_t = None
        self._task = asyncio.ensure_future(self._run())

    @property
    def cmd_address(self) -> Tuple[str, int]:
        tr = self._socks["cmd"].transport
        assert tr is not None
        return tr.get_extra_info("sockname")[:2]

    @property
    def discovery_address(self) -> Tuple[str, int]:
        tr = self._socks["discovery"].transport
        assert tr is not None
        return tr.get_extra_info("sockname")[:2]

    def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            self._task = None
        for s in self._socks.values():
            if s.transport is not None:
                s.transport.close()
        self._socks.clear()

    async def stop(self) -> None:
        task = self._task
        self.close()
        if task is not None:
            try:
                await task
            except asyncio.CancelledError:
                pass

    # -- control ----------------------------------------------------------------------------------
    def _on_control(self, data: bytes, src: Tuple[str, int]) -> None:
        now = time.monotonic()
        for reply, dest in self.state.handle(data, src, now):
            self._send("cmd", reply, dest)
        if self.state.reboot_requested is not None:
            self._silent_until = now + self.state.reboot_requested
            self.state.reboot_requested = None
            self.counters["reboots"] += 1
            self._reboot_pending = True

    # -- data -------------------------------------------------------------------------------------
    def _send(self, sock: str, data: bytes, dest: Tuple[str, int]) -> None:
        s = self._socks.get(sock)
        if s is None or s.transport is None:
            return
        try:
            s.transport.sendto(data, dest)
        except OSError:
            self.counters["send_errors"] += 1

    def _emit(self, sock: str, data: bytes, dest: Tuple[str, int], crc_offset_ok: bool) -> None:
        """Send one data packet through the fault injector."""
        f = self.opt.faults
        r = self._rand.random
        if f.loss and r() < f.loss:
            self.counters["lost"] += 1
            return
        if f.bad_crc and r() < f.bad_crc:
            self.counters["bad_crc"] += 1
            b = bytearray(data)
            if crc_offset_ok:  # point packet: a wrong non-zero crc32 the receiver will check
                b[24:28] = struct.pack("<I", (zlib.crc32(bytes(b[28:])) ^ 0x5A5A5A5A) or 1)
            else:  # IMU packet: corrupt a byte under the crc
                b[40] ^= 0x10
            data = bytes(b)
        if f.foreign and sock == "point" and r() < f.foreign:
            self.counters["foreign"] += 1
            self._send("foreign", data, dest)
        held = self._held
        if f.reorder and held is None and r() < f.reorder:
            self._held = (sock, data, dest)
            self.counters["reordered"] += 1
            return
        self._send(sock, data, dest)
        if f.duplicate and r() < f.duplicate:
            self.counters["duplicated"] += 1
            self._send(sock, data, dest)
        if held is not None:  # released behind the next packet, from its own port
            self._held = None
            self._send(held[0], held[1], held[2])

    def step(self, now_sim: float, host_now: float, max_packets: Optional[int] = None) -> None:
        """Send everything due up to simulated time ``now_sim`` (public for deterministic tests);
        with ``max_packets``, at most that many point packets now and the rest on later calls."""
        o = self.opt
        src = self.source
        if self._reboot_pending:
            self._reboot_pending = False
            src.reboot(now_sim + (self._silent_until - host_now))
            # parameters persist; the work mode is the "after boot" one (0 default = normal, 2 = standby)
            after = self.state.value(lc.KEY_WORK_MODE_AFTER_BOOT)
            self.state.params[lc.KEY_WORK_MODE] = lc.u8(lc.WORK_MODE_STANDBY if after == 2 else lc.WORK_MODE_NORMAL)
            self.state.mode_changed_at = self._silent_until
            self._next_point_t = self._next_imu_t = None
        if host_now < self._silent_until:
            self._next_point_t = self._next_imu_t = None
            return
        period = PACKET_PERIOD_NS * 1e-9
        if self._next_point_t is None:
            self._next_point_t = math.ceil(now_sim / period) * period
        if self._next_imu_t is None:
            self._next_imu_t = math.ceil(now_sim / (IMU_PERIOD_NS * 1e-9)) * IMU_PERIOD_NS * 1e-9
        # a packet leaves once its last point is measured
        due = int(math.floor((now_sim - self._next_point_t - 475e-6) / period)) + 1
        if due > 0:
            cap = int(o.max_backlog / period)
            if due > cap:
                self.counters["backlog_skipped"] += due - cap
                self._next_point_t += (due - cap) * period
                due = cap
            if max_packets is not None and due > max_packets:
                due = max_packets  # still due: the next call sends them
            if self.state.points_enabled(host_now):
                dt = self.state.value(lc.KEY_PCL_DATA_TYPE)
                pattern = self.state.value(lc.KEY_PATTERN_MODE)
                dest = self.state.host(lc.KEY_POINT_HOST)
                # built in chunks of 64 (bounded memory); max_packets bounds the time one call takes
                t = self._next_point_t
                for start in range(0, due, 64):
                    k = min(64, due - start)
                    for pkt in src.point_packets(t + start * period, k, dt, pattern):
                        self._emit("point", pkt, dest, True)
                    self.counters["point_packets"] += k
                    self.counters["points"] += k * POINTS
            self._next_point_t += due * period
        imu_period = IMU_PERIOD_NS * 1e-9
        while self._next_imu_t <= now_sim:
            if self.state.imu_enabled():
                pkt = src.imu_packet(self._next_imu_t)
                self._emit("imu", pkt, self.state.host(lc.KEY_IMU_HOST), False)
                self.counters["imu_packets"] += 1
            self._next_imu_t += imu_period

    async def _run(self) -> None:
        tick = self.opt.tick
        while True:
            try:
                self.step(self.clock(), time.monotonic(), self.opt.max_burst)
            except Exception:  # noqa: BLE001 - a twin bug must be visible, not kill the test silently
                log.exception("livox emulator step failed")
                raise
            await asyncio.sleep(tick)

    def stats(self) -> Dict[str, Any]:
        out: Dict[str, Any] = dict(self.counters)
        out["control"] = dict(self.state.counters)
        out["lut_builds"] = self.source.caster.lut_builds
        return out
