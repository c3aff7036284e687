"""IMU devices: ``wt61c`` (serial), ``wit-i2c`` (JY901-style registers over smbus2) and
``wt61c-emulator`` (the WT61C twin on a pty with the real serial driver on its slave).

All three publish :class:`ImuSample` on topic ``imu`` (in ``imu_link`` unless ``frame = "base_link"``,
in which case ``mounting_rpy`` is applied here). The control commands ``imu.calibrate``,
``imu.zero-yaw``, ``imu.mount`` and ``imu.baud`` reach the device; they are refused while the device
is moving, as the imu task's stillness detector judges it (``force`` overrides), because a calibration
taken in motion is worse than none. Commands are never acknowledged by the device
(protocols.md §3.3), so ``zero-yaw`` and ``baud`` verify themselves by watching the stream.

Example config::

    [devices.imu]
    type = "wt61c"
    port = "/dev/ttyS3"          # or /dev/ttyUSB0, /dev/serial/by-id/...
    baud = 115200
    silence_timeout = 0.5        # s without bytes -> reopen
    mounting_rpy = [0.0, 0.0, 0.0]   # rad, imu_link -> base_link

    [devices.imu-i2c]
    type = "wit-i2c"
    bus = 1
    address = 0x50
    rate = 100.0

    [devices.imu-sim]
    type = "wt61c-emulator"
    motion = "scripted"          # or "scenario" ([sim] table)
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import shutil
import statistics
import sys
import tempfile
import time
import types
import weakref
from typing import Annotated, Any, Dict, List, Literal, Optional, Tuple

import msgspec

from drivers import wit_i2c
from drivers import wt61c as codec
from drivers.serial_link import SerialLink
from runtime.commands.common import nonneg_float, positive_int
from runtime.control import CommandError
from runtime.devices.base import DeviceContext
from runtime.messages import ImuSample
from runtime.settings.base import DeviceConfig, doc

# -- configuration ------------------------------------------------------------------------------

Rpy = Tuple[float, float, float]


class _ImuCommon(DeviceConfig, frozen=True, kw_only=True, forbid_unknown_fields=True):
    frame: Annotated[
        Literal["imu_link", "base_link"],
        doc("frame of published samples: imu_link (raw axes; the imu task rotates) or base_link (rotated here)"),
    ] = "imu_link"
    mounting_rpy: Annotated[
        Rpy, doc("rotation imu_link -> base_link as roll, pitch, yaw (R = Rz Ry Rx)", "rad")
    ] = (0.0, 0.0, 0.0)
    stale_after: Annotated[
        float, doc("a device whose last sample is older than this is reported stale", "s", gt=0)
    ] = 0.5


class Wt61cConfig(_ImuCommon, frozen=True, kw_only=True, tag="wt61c"):
    """``type = "wt61c"``: WitMotion WT61C / JY61 on a TTL serial port."""

    port: Annotated[str, doc("serial device path", min_length=1)] = "/dev/ttyS3"
    baud: Annotated[Literal[9600, 115200], doc("line rate (the device outputs 100 Hz at 115200, 20 Hz at 9600)", "baud")] = 115200
    silence_timeout: Annotated[
        float, doc("no bytes for this long closes and reopens the port (unplugged / hung adapter)", "s", gt=0)
    ] = 0.5
    autobaud: Annotated[
        bool, doc("when no valid frame arrives for autobaud_after, try the other baud rate (after a baud change)")
    ] = True
    autobaud_after: Annotated[float, doc("time without a valid frame before switching baud rate", "s", gt=0)] = 2.0
    backoff_max: Annotated[float, doc("longest wait between reopen attempts", "s", gt=0)] = 5.0

    def check(self) -> List[str]:
        if self.autobaud and self.autobaud_after <= self.silence_timeout:
            return ["autobaud_after: must be longer than silence_timeout"]
        return []


class WitI2cConfig(_ImuCommon, frozen=True, kw_only=True, tag="wit-i2c"):
    """``type = "wit-i2c"``: a JY901/WT901/JY61P-class WitMotion IMU on an I²C bus."""

    bus: Annotated[int, doc("I²C bus number (/dev/i2c-N)", ge=0)] = 1
    address: Annotated[int, doc("7-bit device address", ge=0x03, le=0x77)] = 0x50
    rate: Annotated[float, doc("block reads of AX..Yaw per second", "Hz", gt=0, le=500)] = 100.0
    max_errors: Annotated[int, doc("consecutive bus errors after which the bus is reopened", ge=1)] = 3
    backoff_max: Annotated[float, doc("longest wait between reopen attempts", "s", gt=0)] = 5.0
    calibration_time: Annotated[float, doc("how long the device calibrates after imu.calibrate", "s", gt=0, le=30)] = 3.0


class Wt61cEmulatorConfig(_ImuCommon, frozen=True, kw_only=True, tag="wt61c-emulator"):
    """``type = "wt61c-emulator"``: a WT61C twin on a pty, read by the real ``wt61c`` driver."""

    port: Annotated[str, doc("path of the pty symlink the driver opens; empty = a private temporary folder")] = ""
    baud: Annotated[Literal[9600, 115200], doc("line rate the driver opens the port at", "baud")] = 115200
    device_baud: Annotated[Literal[9600, 115200], doc("line rate the emulated device starts at", "baud")] = 115200
    silence_timeout: Annotated[float, doc("driver: no bytes for this long reopens the port", "s", gt=0)] = 0.5
    autobaud: Annotated[bool, doc("driver: try the other baud rate when no valid frame arrives")] = True
    autobaud_after: Annotated[float, doc("driver: time without a valid frame before switching baud", "s", gt=0)] = 2.0
    backoff_max: Annotated[float, doc("driver: longest wait between reopen attempts", "s", gt=0)] = 2.0
    motion: Annotated[
        Literal["scenario", "scripted"],
        doc("motion source: the shared [sim] scenario, or the built-in 30 s script (rest, turns, roll)"),
    ] = "scenario"
    gyro_bias: Annotated[Rpy, doc("constant gyro bias of the emulated sensor", "rad/s")] = (0.0052, -0.0035, 0.0087)
    noise: Annotated[bool, doc("add white sensor noise")] = True
    seed: Annotated[int, doc("random seed of noise and corruption")] = 0
    bit_flip: Annotated[float, doc("probability per byte of a flipped bit", ge=0, le=1)] = 0.0
    drop: Annotated[float, doc("probability per byte of a lost byte", ge=0, le=1)] = 0.0
    junk: Annotated[float, doc("probability per reading of random junk bytes before it", ge=0, le=1)] = 0.0
    filler: Annotated[int, doc("0x00 filler bytes after each frame", "bytes", ge=0, le=64)] = 0
    unplug_every: Annotated[float, doc("unplug the pty this often (0 = never)", "s", ge=0)] = 0.0
    unplug_duration: Annotated[float, doc("how long each unplug lasts", "s", gt=0)] = 1.0
    pause_every: Annotated[float, doc("stop sending this often (0 = never)", "s", ge=0)] = 0.0
    pause_duration: Annotated[float, doc("how long each pause lasts", "s", gt=0)] = 1.0

    def check(self) -> List[str]:
        if self.autobaud and self.autobaud_after <= self.silence_timeout:
            return ["autobaud_after: must be longer than silence_timeout"]
        return []


# -- shared helpers -----------------------------------------------------------------------------


def _mount_matrix(rpy: Rpy) -> Optional[Tuple[Tuple[float, ...], ...]]:
    if not any(abs(v) > 0 for v in rpy):
        return None
    from algos.imu import rpy_matrix

    m = rpy_matrix(*rpy)
    return tuple(tuple(float(x) for x in row) for row in m)


def _rot(r: Tuple[Tuple[float, ...], ...], v: Tuple[float, float, float]) -> Tuple[float, float, float]:
    return (
        r[0][0] * v[0] + r[0][1] * v[1] + r[0][2] * v[2],
        r[1][0] * v[0] + r[1][1] * v[1] + r[1][2] * v[2],
        r[2][0] * v[0] + r[2][1] * v[1] + r[2][2] * v[2],
    )


class _Publisher:
    """Publishing common to the serial and I²C devices: frame handling, last sample, waiters."""

    def __init__(self, ctx: DeviceContext, cfg: Any) -> None:
        self.ctx = ctx
        self.frame_id = cfg.frame
        self.r = _mount_matrix(cfg.mounting_rpy) if cfg.frame == "base_link" else None
        self.last: Optional[ImuSample] = None
        self.published = 0

    def publish(self, s: ImuSample) -> None:
        if self.r is not None:
            s = msgspec.structs.replace(s, accel=_rot(self.r, s.accel), gyro=_rot(self.r, s.gyro))
        self.last = s
        self.published += 1
        self.ctx.publish("imu", s)

    async def wait_sample(self, after: float, pred: Any = None, timeout: float = 1.0) -> Optional[ImuSample]:
        """The first sample received after host time ``after`` that satisfies ``pred`` (or None)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            s = self.last
            if s is not None and s.recv > after and (pred is None or pred(s)):
                return s
            await asyncio.sleep(0.01)
        return None


class SerialImu(_Publisher):
    """The ``wt61c`` driver: SerialLink + Wt61cDecoder, autobaud, commands."""

    kind = "wt61c"

    def __init__(self, ctx: DeviceContext, cfg: Any, port: Optional[str] = None) -> None:
        super().__init__(ctx, cfg)
        self.cfg = cfg
        self.decoder = codec.Wt61cDecoder(ctx.name, cfg.frame, cfg.baud)
        self.link = SerialLink(
            port or cfg.port,
            cfg.baud,
            self._on_data,
            on_connect=self._on_connect,
            on_lost=self._on_lost,
            silence_timeout=cfg.silence_timeout,
            backoff_max=cfg.backoff_max,
            name=ctx.name,
        )
        self._last_frame = time.monotonic()
        self._frames_seen = 0
        self._last_switch = time.monotonic()
        self.baud_switches = 0

    def _on_data(self, data: bytes, recv: float) -> None:
        self.ctx.raw(data, recv)
        if self.decoder.feed(data, recv):
            for s in self.decoder.take():
                self.publish(s)

    def _on_connect(self) -> None:
        self.decoder.reset()
        self.decoder.set_baud(self.link.baud)
        self.ctx.health.connected(f"{self.link.port} @ {self.link.baud} baud")

    def _on_lost(self, reason: str) -> None:
        self.decoder.reset()
        self.ctx.health.lost(reason)

    def counters(self) -> Dict[str, int]:
        c = self.decoder.counters()
        lc = self.link.counters
        for k in ("connects", "disconnects", "open_failures", "read_errors", "silence_timeouts",
                  "write_overflows", "bytes_out"):
            c[k] = lc[k]
        c["baud"] = self.link.baud
        c["baud_switches"] = self.baud_switches
        return c

    async def _supervise(self) -> None:
        """Copy counters into health and switch baud rate when only garbage (or nothing) arrives."""
        other = {115200: 9600, 9600: 115200}
        while True:
            await asyncio.sleep(0.25)
            now = time.monotonic()
            ok = self.decoder.parser.frames_ok
            if ok != self._frames_seen:
                self._frames_seen = ok
                self._last_frame = now
            self.ctx.health.set_counters(self.counters())
            if (
                self.cfg.autobaud
                and now - self._last_frame > self.cfg.autobaud_after
                and now - self._last_switch > self.cfg.autobaud_after
            ):
                nb = other[self.link.baud]
                self._last_switch = now
                self.baud_switches += 1
                self.ctx.log.warning(
                    "no valid frame for %.1f s at %d baud: trying %d", now - self._last_frame, self.link.baud, nb
                )
                self.decoder.set_baud(nb)
                self.link.reopen(baud=nb, reason=f"no valid frames at {self.link.baud} baud: trying {nb}")

    async def run(self) -> None:
        sup = asyncio.ensure_future(self._supervise())
        try:
            await self.link.run()
        finally:
            sup.cancel()
            try:
                await sup
            except asyncio.CancelledError:
                pass

    # -- commands --
    async def _send(self, cmd: bytes) -> None:
        if not self.link.connected:
            raise CommandError(f"{self.ctx.name}: not connected ({self.ctx.health.detail or 'no port'})")
        if not self.link.write(cmd):
            raise CommandError(f"{self.ctx.name}: the command could not be queued")
        if not await self.link.drain(1.0):
            raise CommandError(f"{self.ctx.name}: the command was not sent within 1 s")

    async def calibrate(self) -> Dict[str, Any]:
        await self._send(codec.CMD_ACC_CALIBRATION)
        return {"sent": codec.CMD_ACC_CALIBRATION.hex(" "), "note": "accelerometer calibration: keep the device level and still for a few seconds"}

    async def zero_yaw(self) -> Dict[str, Any]:
        t = time.monotonic()
        await self._send(codec.CMD_ZERO_YAW)
        s = await self.wait_sample(t, lambda s: s.device_rpy is not None and abs(s.device_rpy[2]) < math.radians(2.0))
        return {"sent": codec.CMD_ZERO_YAW.hex(" "), "verified": s is not None}

    async def mount(self, mounting: str) -> Dict[str, Any]:
        try:
            cmd = codec.mount_command(mounting)
        except ValueError as e:
            raise CommandError(str(e)) from None
        await self._send(cmd)
        return {"sent": cmd.hex(" "), "mounting": mounting}

    async def set_baud(self, baud: int) -> Dict[str, Any]:
        try:
            cmd = codec.baud_command(int(baud))
        except (ValueError, TypeError) as e:
            raise CommandError(str(e)) from None
        await self._send(cmd)
        t = time.monotonic()
        self._last_switch = t
        self._last_frame = t
        self.decoder.set_baud(int(baud))
        self.link.reopen(baud=int(baud), reason=f"baud change to {baud}")
        s = await self.wait_sample(t + 0.05, timeout=2.0)
        return {"sent": cmd.hex(" "), "baud": int(baud), "verified": s is not None}


class I2cImu(_Publisher):
    """The ``wit-i2c`` driver."""

    kind = "wit-i2c"

    def __init__(self, ctx: DeviceContext, cfg: WitI2cConfig, bus_factory: Any = None) -> None:
        super().__init__(ctx, cfg)
        self.cfg = cfg
        self._last_stamp = -math.inf
        self.transport = wit_i2c.WitI2cTransport(
            cfg.bus,
            cfg.address,
            cfg.rate,
            self._on_block,
            on_connect=lambda: ctx.health.connected(f"bus {cfg.bus} address {cfg.address:#04x}"),
            on_lost=ctx.health.lost,
            bus_factory=bus_factory,
            max_errors=cfg.max_errors,
            backoff_max=cfg.backoff_max,
            name=ctx.name,
        )

    def _on_block(self, block: bytes, stamp: float, recv: float) -> None:
        self.ctx.raw(block, recv, source=f"i2c-{self.cfg.bus}:{self.cfg.address:#04x}")
        stamp = max(stamp, self._last_stamp)
        self._last_stamp = stamp
        self.publish(wit_i2c.decode_block(block, stamp, recv, self.ctx.name, self.frame_id))

    async def run(self) -> None:
        async def counters() -> None:
            while True:
                await asyncio.sleep(0.25)
                self.ctx.health.set_counters(dict(self.transport.counters))

        sup = asyncio.ensure_future(counters())
        try:
            await self.transport.run()
        finally:
            sup.cancel()

    async def _writes(self, writes: List[tuple]) -> None:
        try:
            await self.transport.write_registers(writes)
        except (OSError, RuntimeError) as e:
            raise CommandError(f"{self.ctx.name}: register write failed: {e}") from None

    async def calibrate(self) -> Dict[str, Any]:
        await self._writes(wit_i2c.calibration_writes(True))
        await asyncio.sleep(self.cfg.calibration_time)
        await self._writes(wit_i2c.calibration_writes(False))
        return {"calibrated": True, "seconds": self.cfg.calibration_time}

    async def zero_yaw(self) -> Dict[str, Any]:
        t = time.monotonic()
        await self._writes(wit_i2c.zero_yaw_writes())
        s = await self.wait_sample(t, lambda s: s.device_rpy is not None and abs(s.device_rpy[2]) < math.radians(2.0))
        return {"written": "CALSW=4", "verified": s is not None}

    async def mount(self, mounting: str) -> Dict[str, Any]:
        try:
            writes = wit_i2c.mount_writes(mounting)
        except ValueError as e:
            raise CommandError(str(e)) from None
        await self._writes(writes)
        return {"mounting": mounting}

    async def set_baud(self, baud: int) -> Dict[str, Any]:
        raise CommandError(f"{self.ctx.name}: an I²C device has no baud rate")


# -- control commands ---------------------------------------------------------------------------

_HANDLES: "weakref.WeakKeyDictionary[Any, Dict[str, Any]]" = weakref.WeakKeyDictionary()


def _register(ctx: DeviceContext, handle: Any) -> None:
    app = ctx.app
    table = _HANDLES.setdefault(app, {})
    table[ctx.name] = handle
    if "imu.calibrate" in app.control.handlers:
        return

    def pick(args: Dict[str, Any]) -> Any:
        name = args.get("device") or ""
        if not table:
            raise CommandError("no IMU device is running")
        if name:
            if name not in table:
                raise CommandError(f"no IMU device {name!r} (have: {', '.join(sorted(table))})")
            return table[name]
        from runtime.tasks import imu as imu_task

        st = imu_task.get(app)
        if st is not None and st.primary in table:
            return table[st.primary]
        return table[sorted(table)[0]]

    def check_still(handle: Any, args: Dict[str, Any]) -> None:
        if args.get("force"):
            return
        from runtime.tasks import imu as imu_task

        st = imu_task.get(app)
        if st is None:
            raise CommandError("cannot tell whether the IMU is still (the imu task is not running); use force")
        still = st.still(handle.ctx.name)
        if still is None:
            raise CommandError(f"{handle.ctx.name}: no recent samples, stillness unknown; use force to send anyway")
        if not still:
            raise CommandError(f"{handle.ctx.name}: refused while the device is moving; keep it still and retry")

    async def calibrate(args: Dict[str, Any]) -> Dict[str, Any]:
        h = pick(args)
        check_still(h, args)
        res = await h.calibrate()
        from runtime.tasks import imu as imu_task

        st = imu_task.get(app)
        if st is not None:
            st.reset_bias(h.ctx.name)  # the device's offsets changed: learn the gyro bias again
        res["device"] = h.ctx.name
        return res

    async def zero_yaw(args: Dict[str, Any]) -> Dict[str, Any]:
        h = pick(args)
        check_still(h, args)
        res = await h.zero_yaw()
        from runtime.tasks import imu as imu_task

        st = imu_task.get(app)
        if st is not None:
            st.zero_yaw(h.ctx.name)
        res["device"] = h.ctx.name
        return res

    async def mount(args: Dict[str, Any]) -> Dict[str, Any]:
        h = pick(args)
        m = args.get("mounting")
        if m not in ("horizontal", "vertical"):
            raise CommandError('imu.mount needs "mounting": "horizontal" or "vertical"')
        check_still(h, args)
        res = await h.mount(m)
        res["device"] = h.ctx.name
        return res

    async def baud(args: Dict[str, Any]) -> Dict[str, Any]:
        h = pick(args)
        b = args.get("baud")
        if b not in (9600, 115200):
            raise CommandError('imu.baud needs "baud": 9600 or 115200')
        check_still(h, args)
        res = await h.set_baud(int(b))
        res["device"] = h.ctx.name
        return res

    app.control.register("imu.calibrate", calibrate)
    app.control.register("imu.zero-yaw", zero_yaw)
    app.control.register("imu.mount", mount)
    app.control.register("imu.baud", baud)


def _unregister(ctx: DeviceContext) -> None:
    table = _HANDLES.get(ctx.app)
    if table is not None:
        table.pop(ctx.name, None)


# -- run functions ------------------------------------------------------------------------------


async def run_wt61c(ctx: DeviceContext) -> None:
    dev = SerialImu(ctx, ctx.config)
    _register(ctx, dev)
    try:
        await dev.run()
    finally:
        _unregister(ctx)


async def run_wit_i2c(ctx: DeviceContext) -> None:
    dev = I2cImu(ctx, ctx.config)
    _register(ctx, dev)
    try:
        await dev.run()
    finally:
        _unregister(ctx)


def make_emulator(ctx: DeviceContext, cfg: Wt61cEmulatorConfig, path: str) -> Any:
    from runtime.emulators.pty import PtyPort
    from runtime.emulators.wt61c import Corruption, ScriptedMotion, SensorModel, Wt61cEmulator

    motion: Any
    motion_time = None
    gyro_scale = 1.0
    if cfg.motion == "scenario":
        from runtime.sim.scenario import scenario_for

        sc = scenario_for(ctx.app)
        motion = sc
        motion_time = lambda t: (t - sc.t0) * sc.speed  # noqa: E731
        gyro_scale = sc.speed  # rad per host second, so host-time integration matches the scenario
    else:
        motion = ScriptedMotion()
    r = _mount_matrix(cfg.mounting_rpy)
    return Wt61cEmulator(
        PtyPort(path),
        motion,
        baud=cfg.device_baud,
        sensor=SensorModel(gyro_bias=tuple(cfg.gyro_bias)),  # type: ignore[arg-type]
        corruption=Corruption(bit_flip=cfg.bit_flip, drop=cfg.drop, junk=cfg.junk, filler=cfg.filler),
        mounting=r,
        motion_time=motion_time,
        gyro_scale=gyro_scale,
        noise=cfg.noise,
        seed=cfg.seed,
    )


async def run_emulator(ctx: DeviceContext) -> None:
    cfg: Wt61cEmulatorConfig = ctx.config
    tmpdir = None
    if cfg.port:
        path = cfg.port
    else:
        tmpdir = tempfile.mkdtemp(prefix="scout-wt61c-")
        path = os.path.join(tmpdir, "tty")
    emu = make_emulator(ctx, cfg, path)
    emu.port.open()
    dev = SerialImu(ctx, cfg, port=emu.port.path)
    _register(ctx, dev)

    async def faults() -> None:
        jobs = []
        if cfg.unplug_every > 0:
            jobs.append((cfg.unplug_every, cfg.unplug_duration, emu.unplug, emu.replug))
        if cfg.pause_every > 0:
            jobs.append((cfg.pause_every, cfg.pause_duration, lambda: emu.pause(cfg.pause_duration), None))

        async def cycle(every: float, dur: float, start: Any, end: Any) -> None:
            while True:
                await asyncio.sleep(every)
                start()
                await asyncio.sleep(dur)
                if end is not None:
                    end()

        await asyncio.gather(*(cycle(*j) for j in jobs))

    ctx.app.status_providers[f"emulator.{ctx.name}"] = emu.stats
    tasks = [asyncio.ensure_future(emu.run()), asyncio.ensure_future(dev.run()), asyncio.ensure_future(faults())]
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_EXCEPTION)
        for t in done:
            if t.exception() is not None:
                raise t.exception()  # type: ignore[misc]
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        emu.port.close()
        _unregister(ctx)
        if tmpdir is not None:
            shutil.rmtree(tmpdir, ignore_errors=True)


# -- scout decode wt61c ---------------------------------------------------------------------------


def add_decode_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--baud", type=positive_int, default=115200, help="line rate of the capture (for stamping; default 115200)")
    p.add_argument(
        "--rate",
        type=nonneg_float,
        default=0.0,
        help="stamp the n-th sample n/RATE s (captures without host times); default: from byte offsets at --baud",
    )
    p.add_argument("--summary-only", action="store_true", help="print only the summary (stderr)")


def decode(args: argparse.Namespace) -> int:
    """``scout decode wt61c FILE``: one JSON object per ImuSample on stdout, a summary on stderr.

    A raw capture has no host times, so ``recv`` is the time the last byte of its read would have
    arrived on a continuously busy line at ``--baud`` (byte offset × 10/baud), and ``stamp`` follows
    from it as in the driver; ``--rate`` replaces stamps by n/rate.
    """
    from runtime.wire import to_builtins

    try:
        with open(args.input, "rb") as f:
            data = f.read()
    except OSError as e:
        print(f"scout decode wt61c: cannot read {args.input}: {e.strerror or e}", file=sys.stderr)
        return 1
    if args.baud <= 0:
        print("scout decode wt61c: --baud must be > 0", file=sys.stderr)
        return 2
    dec = codec.Wt61cDecoder("wt61c", "imu_link", args.baud)
    bt = codec.byte_time(args.baud)
    out = sys.stdout
    n = 0
    chunk = 4096
    dumps = json.dumps
    for i in range(0, len(data), chunk):
        part = data[i : i + chunk]
        dec.feed(part, (i + len(part)) * bt)
        for s in dec.take():
            if args.rate > 0:
                s = msgspec.structs.replace(s, stamp=n / args.rate)
            n += 1
            if not args.summary_only:
                out.write(dumps(to_builtins(s)))
                out.write("\n")
    c = dec.counters()
    summary = {
        "file": args.input,
        "bytes": len(data),
        "samples": n,
        "frames_ok": c["frames_ok"],
        "checksum_failures": c["checksum_failures"],
        "junk_bytes": c["junk_bytes"],
        "zero_filler_bytes": c["zero_bytes"],
        "bad_type": c["bad_type"],
        "incomplete_triples": c["incomplete_triples"],
        "other_frames": c["other_frames"],
        "trailing_partial_bytes": dec.parser.pending,
    }
    print(
        "wt61c: {samples} samples from {frames_ok} frames ok; {checksum_failures} checksum failures; "
        "{junk_bytes} junk bytes ({zero_filler_bytes} zero filler); {incomplete_triples} incomplete triples; "
        "{other_frames} other frames; {trailing_partial_bytes} trailing partial bytes".format(**summary),
        file=sys.stderr,
    )
    print(json.dumps(summary), file=sys.stderr)
    return 0


def bench_decode() -> Dict[str, Any]:
    """Codec throughput on one core: 20 000 readings with some 0x00 filler, fed in 64-byte reads."""
    import random

    rng = random.Random(1)
    parts = []
    for k in range(20000):
        a = (rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(-20, 20))
        g = (rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-5, 5))
        r = (rng.uniform(-3, 3), rng.uniform(-1.5, 1.5), rng.uniform(-3, 3))
        parts.append(codec.encode_triple(a, g, r, 37.0))
        if k % 10 == 0:
            parts.append(bytes(5))
    data = b"".join(parts)
    chunks = [data[i : i + 64] for i in range(0, len(data), 64)]
    times = []
    frames = 0
    for _ in range(5):
        dec = codec.Wt61cDecoder("bench", "imu_link", 115200)
        t0 = time.perf_counter()
        for i, c in enumerate(chunks):
            dec.feed(c, i * 1e-3)
            dec.take()
        times.append(time.perf_counter() - t0)
        frames = dec.parser.frames_ok
        assert dec.triples == 20000
    med = statistics.median(times)
    fps = frames / med
    line = 3 * codec.RATE_FOR_BAUD[115200]
    return {
        "frames_per_s": round(fps),
        "samples_per_s": round(fps / 3),
        "line_rate_frames_per_s": line,
        "x_line_rate": round(fps / line, 1),
        "runs": len(times),
        "median_s": round(med, 4),
    }


# -- record/replay ----------------------------------------------------------------------------------


def feeder(ctx: DeviceContext) -> Any:
    """The record/replay entry point (docs/architecture.md): serial bytes -> ImuSample, exactly the
    steps :meth:`SerialImu._on_data` takes live (raw tap, codec at the configured baud, publish)."""
    cfg = ctx.config
    pub = _Publisher(ctx, cfg)
    dec = codec.Wt61cDecoder(ctx.name, cfg.frame, cfg.baud)

    def feed(data: bytes, recv: float, source: str = "") -> None:
        ctx.raw(data, recv, source)
        if dec.feed(data, recv):
            for s in dec.take():
                pub.publish(s)

    feed.decoder = dec  # type: ignore[attr-defined]
    return feed


# -- registry entries ---------------------------------------------------------------------------

TYPES = {
    "wt61c": types.SimpleNamespace(
        TYPE="wt61c",
        Config=Wt61cConfig,
        run=run_wt61c,
        decode=decode,
        add_decode_args=add_decode_args,
        DECODE_HELP="WT61C/JY61 raw serial bytes -> ImuSample JSON lines",
        bench_decode=bench_decode,
        feeder=feeder,
    ),
    "wit-i2c": types.SimpleNamespace(TYPE="wit-i2c", Config=WitI2cConfig, run=run_wit_i2c),
    "wt61c-emulator": types.SimpleNamespace(
        TYPE="wt61c-emulator", Config=Wt61cEmulatorConfig, run=run_emulator, feeder=feeder
    ),
}
