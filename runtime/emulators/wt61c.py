"""A WT61C twin: real 11-byte frames into a pty at the output rate, from a scripted or simulated motion.

It behaves as the device does on the wire (../shared/protocols.md §3): acc, gyro and angle frames back
to back at 100 Hz (20 Hz after switching to 9600 baud); the 3-byte ``FF AA cc`` commands take effect
with no reply (yaw zero, accelerometer calibration, mounting, baud, sleep, UART/I²C mode); register
writes of the standard protocol are accepted and recorded. A sensor model adds what real MPU6050
boards have and what Scout must cope with: a constant gyro bias, white noise, an accelerometer offset
(removed by the calibration command), saturation at ±16 g / ±2000 °/s, and a drifting yaw in the
device's own angle output.

For tests and the demo it can misbehave on purpose: bit flips, dropped bytes, junk and 0x00 filler
between frames, pauses, unplug/replug of the pty (see :class:`Corruption`), and a baud mismatch: when
the host's port is set to a different rate than the device's, the host receives garbage, as on a
real UART.

Time: the emulator writes the reading of time ``t`` at host time ``t`` on a fixed grid, and after a
loop stall it catches up by writing every missed reading at once (up to one second), because a real
device keeps sending while the host is busy. That backlog is what the driver's "no lag" behaviour is
tested against.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import logging
import math
import random
import time
from dataclasses import dataclass
from typing import Any, Callable, Deque, Dict, List, Optional, Protocol, Sequence, Tuple

from drivers import wt61c as codec
from runtime.emulators.pty import PtyPort
from runtime.loop import run as run_loop

log = logging.getLogger("scout.emulator.wt61c")

Vec3 = Tuple[float, float, float]
G = codec.STANDARD_GRAVITY


class MotionSource(Protocol):
    def motion_at(self, t: float) -> Tuple[Vec3, Vec3, Vec3]:
        """(specific force in the body frame m/s², body angular rate rad/s, (roll, pitch, yaw) rad)."""


def _rpy_matrix(roll: float, pitch: float, yaw: float) -> List[List[float]]:
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    return [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]


def gravity_in_body(roll: float, pitch: float, yaw: float = 0.0) -> Vec3:
    """Specific force of a body at rest (REP-145: +g on the world-up axis), in body coordinates."""
    r = _rpy_matrix(roll, pitch, yaw)
    return (r[2][0] * G, r[2][1] * G, r[2][2] * G)


def body_rates(roll: float, pitch: float, droll: float, dpitch: float, dyaw: float) -> Vec3:
    """Body angular rate from ZYX Euler angle rates."""
    sr, cr, sp, cp = math.sin(roll), math.cos(roll), math.sin(pitch), math.cos(pitch)
    return (droll - sp * dyaw, cr * dpitch + sr * cp * dyaw, -sr * dpitch + cr * cp * dyaw)


class ScriptedMotion:
    """A built-in 30 s loop that exercises what matters for the IMU path.

    0-6 s rest (bias learning); 6-8 s a smooth +90° turn; 8-12 s rest; 12-14 s a -90° turn back;
    14-18 s rest; 18-22 s a roll oscillation of ±0.2 rad; 22-30 s rest. Turns use a raised-cosine
    rate profile so angles and rates are continuous.
    """

    period = 30.0

    @staticmethod
    def _turn(t: float, t0: float, dur: float, angle: float) -> Tuple[float, float]:
        """(angle so far, rate) of a raised-cosine turn of ``angle`` rad over [t0, t0+dur]."""
        if t <= t0:
            return 0.0, 0.0
        if t >= t0 + dur:
            return angle, 0.0
        u = (t - t0) / dur
        rate = angle / dur * (1.0 - math.cos(2.0 * math.pi * u))
        ang = angle * (u - math.sin(2.0 * math.pi * u) / (2.0 * math.pi))
        return ang, rate

    def motion_at(self, t: float) -> Tuple[Vec3, Vec3, Vec3]:
        t = t % self.period
        y1, r1 = self._turn(t, 6.0, 2.0, math.pi / 2)
        y2, r2 = self._turn(t, 12.0, 2.0, -math.pi / 2)
        yaw, dyaw = y1 + y2, r1 + r2
        roll = droll = 0.0
        if 18.0 <= t < 22.0:
            w = 2.0 * math.pi / 4.0
            roll = 0.2 * math.sin(w * (t - 18.0))
            droll = 0.2 * w * math.cos(w * (t - 18.0))
        pitch = 0.0
        f = gravity_in_body(roll, pitch, yaw)
        return f, body_rates(roll, pitch, droll, 0.0, dyaw), (roll, pitch, math.remainder(yaw, 2 * math.pi))


@dataclass
class SensorModel:
    """Imperfections of the emulated MPU6050 (SI units)."""

    gyro_bias: Vec3 = (math.radians(0.3), math.radians(-0.2), math.radians(0.5))
    gyro_noise: float = math.radians(0.05)  # rad/s, per sample
    accel_offset: Vec3 = (0.05, -0.04, 0.08)  # m/s², removed by FF AA 67
    accel_noise: float = 0.01  # m/s², per sample
    yaw_drift: float = math.radians(0.5) / 60.0  # rad/s of drift in the device's own yaw output
    temperature: float = 37.5  # °C


@dataclass
class Corruption:
    """Deliberate damage to the byte stream (probabilities per byte or per reading)."""

    bit_flip: float = 0.0  # per byte: flip one random bit
    drop: float = 0.0  # per byte: the byte is lost
    junk: float = 0.0  # per reading: 1..24 random bytes before it
    filler: int = 0  # 0x00 bytes between frames (as WitMotion's demo buffer leaves)

    @property
    def active(self) -> bool:
        return self.bit_flip > 0 or self.drop > 0 or self.junk > 0 or self.filler > 0


#: What a host UART set to the wrong baud rate makes of the device's bytes: framing garbage that
#: decodes to mostly 0x00/0x80/0xF0/0xFF patterns, never a valid header.
_GARBLE = bytes([0x00, 0x80, 0xF0, 0xFE, 0xFF, 0xE0, 0xC0, 0xF8])


class Wt61cEmulator:
    """Drives a :class:`PtyPort` like a WT61C: call :meth:`run` on a loop (cancel to stop)."""

    def __init__(
        self,
        port: PtyPort,
        motion: Optional[MotionSource] = None,
        *,
        baud: int = 115200,
        rate: Optional[float] = None,
        sensor: Optional[SensorModel] = None,
        corruption: Optional[Corruption] = None,
        mounting: Optional[Sequence[Sequence[float]]] = None,
        motion_time: Optional[Callable[[float], float]] = None,
        gyro_scale: float = 1.0,
        noise: bool = True,
        seed: int = 0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.port = port
        self.motion: MotionSource = motion or ScriptedMotion()
        self.baud = baud
        self.rate = rate if rate is not None else codec.RATE_FOR_BAUD.get(baud, 100.0)
        self.sensor = sensor or SensorModel()
        self.corruption = corruption or Corruption()
        #: Rotation imu_link -> base_link; the sensor reports body motion in its own axes: R^T v.
        self.mounting = [list(r) for r in mounting] if mounting is not None else None
        self.clock = clock
        self.t_start = clock()
        self.motion_time = motion_time or (lambda t: t - self.t_start)
        self.gyro_scale = gyro_scale
        self.noise = noise
        self.rng = random.Random(seed)
        self.accel_offset: Vec3 = self.sensor.accel_offset
        self.yaw_zero = 0.0
        self.mounting_mode = "horizontal"
        self.asleep = False
        self.serial_output = True  # False after the I²C-mode command
        self.paused_until = 0.0
        self.registers: Dict[int, int] = {}
        self.commands: List[Tuple[float, bytes]] = []
        self._cmd_buf = bytearray()
        #: Host times at which readings were put on the line (the newest few, for latency tests).
        self.sent: Deque[float] = collections.deque(maxlen=4096)
        self.counters: Dict[str, int] = {
            "readings": 0,
            "bytes": 0,
            "skipped_unplugged": 0,
            "skipped_paused": 0,
            "catchup_dropped": 0,
            "baud_mismatch_bytes": 0,
            "bit_flips": 0,
            "dropped_bytes": 0,
            "junk_bytes": 0,
            "unknown_bytes": 0,
        }
        self._task: Optional[asyncio.Task] = None
        port.on_data = self._on_host_bytes

    # -- host -> device ---------------------------------------------------------------------------
    def _on_host_bytes(self, data: bytes) -> None:
        buf = self._cmd_buf
        buf += data
        while True:
            i = buf.find(codec.CMD_PREFIX)
            if i < 0:
                keep = 1 if buf.endswith(b"\xff") else 0  # may be the start of the next command
                self.counters["unknown_bytes"] += len(buf) - keep
                del buf[: len(buf) - keep]
                return
            if i > 0:
                self.counters["unknown_bytes"] += i
                del buf[:i]
            if len(buf) < 3:
                return
            if buf[2] in codec.SHORT_COMMANDS:
                self._command(bytes(buf[:3]))
                del buf[:3]
                continue
            if len(buf) < 5:
                return
            self._command(bytes(buf[:5]))
            del buf[:5]

    def _command(self, cmd: bytes) -> None:
        now = self.clock()
        self.commands.append((now, cmd))
        if len(self.commands) > 1000:
            del self.commands[:500]
        if cmd == codec.CMD_ZERO_YAW:
            self.yaw_zero = self._device_yaw_raw(now)
        elif cmd == codec.CMD_ACC_CALIBRATION:
            self.accel_offset = (0.0, 0.0, 0.0)
        elif cmd == codec.CMD_MOUNT_HORIZONTAL:
            self.mounting_mode = "horizontal"
        elif cmd == codec.CMD_MOUNT_VERTICAL:
            self.mounting_mode = "vertical"
        elif cmd == codec.CMD_BAUD_115200:
            self.set_baud(115200)
        elif cmd == codec.CMD_BAUD_9600:
            self.set_baud(9600)
        elif cmd == codec.CMD_SLEEP_TOGGLE:
            self.asleep = not self.asleep
        elif cmd == codec.CMD_I2C_MODE:
            self.serial_output = False
        elif cmd == codec.CMD_UART_MODE:
            self.serial_output = True
        elif len(cmd) == 5:
            reg = cmd[2]
            val = cmd[3] | (cmd[4] << 8)
            self.registers[reg] = val
            if reg == codec.REG_CALSW and val == codec.CALSW_ZERO_YAW:
                self.yaw_zero = self._device_yaw_raw(now)
            elif reg == codec.REG_CALSW and val == codec.CALSW_GYRO_ACC:
                self.accel_offset = (0.0, 0.0, 0.0)

    def set_baud(self, baud: int) -> None:
        self.baud = baud
        self.rate = codec.RATE_FOR_BAUD.get(baud, self.rate)

    # -- device -> host ---------------------------------------------------------------------------
    def _device_yaw_raw(self, host_t: float) -> float:
        tm = self.motion_time(host_t)
        _, _, rpy = self.motion.motion_at(tm)
        return rpy[2] + self.sensor.yaw_drift * (host_t - self.t_start)

    def reading(self, host_t: float) -> bytes:
        """The 33 bytes the device sends for the reading taken at host time ``host_t``."""
        tm = self.motion_time(host_t)
        f, w, rpy = self.motion.motion_at(tm)
        s = self.sensor
        gs = self.gyro_scale
        w = (w[0] * gs, w[1] * gs, w[2] * gs)
        if self.mounting is not None:
            r = self.mounting  # v_imu = R^T v_base
            f = tuple(r[0][k] * f[0] + r[1][k] * f[1] + r[2][k] * f[2] for k in range(3))  # type: ignore[assignment]
            w = tuple(r[0][k] * w[0] + r[1][k] * w[1] + r[2][k] * w[2] for k in range(3))  # type: ignore[assignment]
        rng = self.rng
        if self.noise:
            gn, an = s.gyro_noise, s.accel_noise
            g = tuple(w[k] + s.gyro_bias[k] + rng.gauss(0.0, gn) for k in range(3))
            a = tuple(f[k] + self.accel_offset[k] + rng.gauss(0.0, an) for k in range(3))
        else:
            g = tuple(w[k] + s.gyro_bias[k] for k in range(3))
            a = tuple(f[k] + self.accel_offset[k] for k in range(3))
        yaw = rpy[2] + s.yaw_drift * (host_t - self.t_start) - self.yaw_zero
        return codec.encode_triple(a, g, (rpy[0], rpy[1], yaw), s.temperature)

    def _damage(self, data: bytes) -> bytes:
        c = self.corruption
        rng = self.rng
        out = bytearray()
        if c.junk > 0 and rng.random() < c.junk:
            n = rng.randint(1, 24)
            out += bytes(rng.getrandbits(8) for _ in range(n))
            self.counters["junk_bytes"] += n
        frames = [data[i : i + codec.FRAME_LEN] for i in range(0, len(data), codec.FRAME_LEN)]
        for fr in frames:
            if c.bit_flip > 0 or c.drop > 0:
                b = bytearray()
                for x in fr:
                    if c.drop > 0 and rng.random() < c.drop:
                        self.counters["dropped_bytes"] += 1
                        continue
                    if c.bit_flip > 0 and rng.random() < c.bit_flip:
                        x ^= 1 << rng.randrange(8)
                        self.counters["bit_flips"] += 1
                    b.append(x)
                out += b
            else:
                out += fr
            if c.filler:
                out += bytes(c.filler)
        return bytes(out)

    def emit(self, host_t: float) -> None:
        """Put the reading of ``host_t`` on the line (if the device is plugged, awake and not paused)."""
        if not self.port.plugged:
            self.counters["skipped_unplugged"] += 1
            return
        if host_t < self.paused_until:
            self.counters["skipped_paused"] += 1
            return
        if self.asleep or not self.serial_output:
            return
        data = self.reading(host_t)
        if self.corruption.active:
            data = self._damage(data)
        host_baud = self.port.slave_baud()
        if host_baud is not None and host_baud != self.baud:
            data = bytes(_GARBLE[b & 7] for b in data)
            self.counters["baud_mismatch_bytes"] += len(data)
        self.port.write(data)
        self.counters["readings"] += 1
        self.counters["bytes"] += len(data)
        self.sent.append(host_t)

    # -- scripted faults --------------------------------------------------------------------------
    def pause(self, seconds: float) -> None:
        """Send nothing for ``seconds`` (the port stays open: a silent device)."""
        self.paused_until = self.clock() + seconds

    def unplug(self) -> None:
        self.port.unplug()

    def replug(self) -> None:
        self.port.open()

    # -- main loop --------------------------------------------------------------------------------
    async def run(self) -> None:
        """Write readings on a fixed time grid until cancelled (catching up after loop stalls)."""
        loop = asyncio.get_running_loop()
        if not self.port.plugged:
            self.port.open()
        self.port.attach(loop)
        nxt = self.clock()
        try:
            while True:
                now = self.clock()
                period = 1.0 / self.rate
                if now - nxt > 1.0:  # more than a second behind: the line would have overrun
                    skipped = int((now - nxt) / period) - int(1.0 / period)
                    self.counters["catchup_dropped"] += max(0, skipped)
                    nxt = now - 1.0
                while nxt <= now:
                    self.emit(nxt)
                    nxt += 1.0 / self.rate
                await asyncio.sleep(max(0.0, nxt - self.clock()))
        finally:
            self.port.close()

    def stats(self) -> Dict[str, Any]:
        out: Dict[str, Any] = dict(self.counters)
        out.update(self.port.counters)
        out["baud"] = self.baud
        out["rate_hz"] = self.rate
        out["mounting_mode"] = self.mounting_mode
        out["commands"] = len(self.commands)
        out["last_command"] = self.commands[-1][1].hex(" ") if self.commands else ""
        out["accel_calibrated"] = self.accel_offset == (0.0, 0.0, 0.0)
        return out


class YawClockMotion:
    """At rest, with yaw = host time since ``t0`` (1 rad/s, wrapping): each reading's device yaw says
    when it was put on the line (to 0.1 ms), so a consumer can measure true end-to-end age."""

    def __init__(self, t0: float) -> None:
        self.t0 = t0

    def motion_at(self, t: float) -> Tuple[Vec3, Vec3, Vec3]:
        return (0.0, 0.0, G), (0.0, 0.0, 0.0), (0.0, 0.0, math.remainder(t, 2 * math.pi))


def main(argv: Optional[List[str]] = None) -> int:
    """``python -m runtime.emulators.wt61c --port PATH``: a stand-alone WT61C twin in its own process
    (benchmarks and manual tests: a device that keeps sending while Scout's loop is busy)."""
    p = argparse.ArgumentParser(prog="python -m runtime.emulators.wt61c", description=main.__doc__)
    p.add_argument("--port", required=True, help="symlink path to create for the pty slave")
    p.add_argument("--baud", type=int, default=115200, choices=[9600, 115200])
    p.add_argument("--seconds", type=float, default=0.0, help="stop after this long (0 = until killed)")
    p.add_argument("--motion", choices=["scripted", "yawclock"], default="scripted")
    p.add_argument("--t0", type=float, default=None, help="yawclock origin (host monotonic s)")
    p.add_argument("--quiet-sensor", action="store_true", help="no noise, bias, offsets or drift")
    args = p.parse_args(argv)

    async def go() -> None:
        port = PtyPort(args.port)
        sensor = SensorModel(gyro_bias=(0.0, 0.0, 0.0), gyro_noise=0.0, accel_offset=(0.0, 0.0, 0.0),
                             accel_noise=0.0, yaw_drift=0.0) if args.quiet_sensor else None
        motion: MotionSource
        if args.motion == "yawclock":
            t0 = args.t0 if args.t0 is not None else time.monotonic()
            motion = YawClockMotion(t0)
        else:
            motion = ScriptedMotion()
        emu = Wt61cEmulator(port, motion, baud=args.baud, sensor=sensor, noise=not args.quiet_sensor)
        if args.motion == "yawclock":
            emu.motion_time = lambda t: t - motion.t0  # type: ignore[attr-defined]
        port.open()
        print(port.path, flush=True)
        task = asyncio.ensure_future(emu.run())
        if args.seconds > 0:
            await asyncio.sleep(args.seconds)
            task.cancel()
        await asyncio.gather(task, return_exceptions=True)

    try:
        run_loop(go(), "auto")
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
