"""WitMotion WT61C / JY61 serial protocol: a sans-IO codec (bytes -> ImuSample) and command encoders.

Wire facts (../shared/protocols.md §3, from WitMotion's own samples DigiWhale/IMU-JY61: Uart61Demo.cpp,
amagai-ak/wt61c-dump: wt61c-dump.c, WITMOTION/WitStandardProtocol_JY901: wit_c_sdk.c):

* 11-byte frames ``55 TT xL xH yL yH zL zH tL tH SUM``; ``SUM = (sum of bytes 0..9) & 0xFF`` (header
  and type included); four signed int16 LE values.
* Types sent back to back at the output rate: 0x51 acceleration (raw/32768 × 16 g), 0x52 angular rate
  (raw/32768 × 2000 °/s), 0x53 angle (raw/32768 × 180 °: roll X, pitch Y, yaw Z). The 4th value is the
  temperature, raw/340 + 36.53 °C, in all three on WT61C/JY61. Other valid types (0x50-0x5A, 0x5F: time,
  magnetometer, pressure, quaternion, register read-back on JY901-class devices) are recognised (so
  their bytes are not junk) and skipped.
* Host -> device commands on WT61C/JY61 are 3 bytes ``FF AA cc`` with no checksum and no reply; the
  "standard protocol" devices (JY901, WT901, JY61P) take ``FF AA reg dataL dataH`` register writes.

Why the codec looks like this:

* **Sans-IO.** :meth:`Wt61cDecoder.feed` takes bytes and the host receive time of the chunk (no clock
  here), :meth:`Wt61cDecoder.take` hands out the finished samples. The serial transport, the
  ``scout decode`` command, replays and tests all drive the same object.
* **Resync by one byte** on a checksum mismatch (what WitMotion's demos do; dropping all 11 bytes would
  lose the real frame that starts inside a corrupted one). Junk, 0x00 filler and truncated frames are
  skipped and counted, so ``frames_ok × 11 + junk_bytes + pending == bytes fed`` always holds.
* **Linear time.** The receive buffer keeps at most the last 10 bytes of an incomplete frame between
  calls; each byte is examined as a frame start at most once; a chunk of n bytes costs O(n).
* **One ImuSample per acc+gyro+angle triple**, in that order: the three frames of one sensor reading.
  A triple broken by a lost or corrupted frame is dropped and counted once (``incomplete_triples``)
  rather than glued to parts of the next reading; so is an angle frame with no reading before it
  (a capture that starts mid-reading).
* **Timestamps.** The sample was taken before its first byte left the device, so ``stamp`` is the host
  receive time of the triple's last byte minus the time the triple (3 frames × 11 bytes × 10 bits) takes
  on the wire at the configured baud. When one read returns many bytes (the loop was busy), the bytes
  after the triple in that chunk arrived after it: each such byte moves the triple's last-byte time back
  by one byte time. That is exact for a saturated line and a lower bound on the age otherwise; stamps
  never go backwards. ``recv`` is the chunk's receive time.
* **REP-145 SI output.** m/s² (specific force: +9.81 on the up axis at rest, as the sensor reports it),
  rad/s, rad. The device's own angles are kept in ``device_rpy`` for reference; they are not trusted
  for yaw downstream.
"""

from __future__ import annotations

import math
import struct
from typing import Dict, List, Optional, Sequence, Tuple

from runtime.messages import ImuSample

FRAME_LEN = 11
HEADER = 0x55
TYPE_TIME = 0x50
TYPE_ACC = 0x51
TYPE_GYRO = 0x52
TYPE_ANGLE = 0x53
TYPE_MAG = 0x54
TYPE_QUATERNION = 0x59
TYPE_READBACK = 0x5F
#: Frame types a WitMotion device may send (protocols.md §5: 0x50-0x5A or 0x5F).
VALID_TYPES = frozenset(list(range(0x50, 0x5B)) + [0x5F])

STANDARD_GRAVITY = 9.80665  # m/s², the "g" of the ±16 g scale
ACC_RANGE_G = 16.0
GYRO_RANGE_DPS = 2000.0
ANGLE_RANGE_DEG = 180.0
ACC_SCALE = ACC_RANGE_G * STANDARD_GRAVITY / 32768.0  # m/s² per LSB
GYRO_SCALE = math.radians(GYRO_RANGE_DPS) / 32768.0  # rad/s per LSB
ANGLE_SCALE = math.pi / 32768.0  # rad per LSB
BITS_PER_BYTE = 10  # 8N1: start + 8 data + stop


def temperature_c(raw: int) -> float:
    """WT61C/JY61 temperature (MPU6050 formula, wt61c-dump.c): raw/340 + 36.53 °C."""
    return raw / 340.0 + 36.53


def byte_time(baud: int) -> float:
    """Seconds one byte occupies the line at ``baud`` (8N1)."""
    return BITS_PER_BYTE / float(baud)


def checksum(frame_head: bytes) -> int:
    """The frame checksum over bytes 0..9."""
    return sum(frame_head[:10]) & 0xFF


# -- frame level --------------------------------------------------------------------------------

#: A decoded frame: (type, x, y, z, t raw int16 values, stream offset just past its last byte).
Frame = Tuple[int, int, int, int, int, int]

_unpack4 = struct.Struct("<4h").unpack_from


class FrameParser:
    """Bytes -> checksum-valid 11-byte frames, resynchronising one byte at a time.

    Counters (all cumulative): ``frames_ok``, ``checksum_failures`` (0x55 + valid type, wrong sum),
    ``bad_type`` (0x55 followed by a byte that is no frame type), ``junk_bytes`` (every byte that is
    not part of a valid frame: filler, noise, the broken starts of corrupted or truncated frames) and
    ``zero_bytes`` (the 0x00 filler among them).
    """

    __slots__ = ("_buf", "_base", "frames_ok", "checksum_failures", "bad_type", "junk_bytes", "zero_bytes", "by_type")

    def __init__(self) -> None:
        self._buf = bytearray()
        self._base = 0  # stream offset of _buf[0]
        self.frames_ok = 0
        self.checksum_failures = 0
        self.bad_type = 0
        self.junk_bytes = 0
        self.zero_bytes = 0
        self.by_type: Dict[int, int] = {}

    @property
    def offset(self) -> int:
        """Total bytes fed so far (stream offset just past the last byte received)."""
        return self._base + len(self._buf)

    @property
    def pending(self) -> int:
        """Bytes held back as the possible start of a frame whose rest has not arrived yet."""
        return len(self._buf)

    def feed(self, data: bytes) -> List[Frame]:
        """Append ``data`` and return every complete valid frame now in the stream, in order."""
        buf = self._buf
        buf += data
        n = len(buf)
        frames: List[Frame] = []
        append = frames.append
        find = buf.find
        valid = VALID_TYPES
        i = 0
        junk = 0
        zeros = 0
        while True:
            j = find(HEADER, i)
            if j < 0:
                junk += n - i
                zeros += buf.count(0, i, n)
                i = n
                break
            if j > i:
                junk += j - i
                zeros += buf.count(0, i, j)
                i = j
            if j + FRAME_LEN > n:
                # A frame may start here but is not complete. Reject it early when its type byte
                # is already visible and wrong, so junk never waits in the buffer.
                if j + 1 < n and buf[j + 1] not in valid:
                    self.bad_type += 1
                    junk += 1
                    i = j + 1
                    continue
                break
            t = buf[j + 1]
            if t not in valid:
                self.bad_type += 1
                junk += 1
                i = j + 1
                continue
            if (sum(buf[j : j + 10]) & 0xFF) != buf[j + 10]:
                self.checksum_failures += 1
                junk += 1
                i = j + 1
                continue
            x, y, z, w = _unpack4(buf, j + 2)
            i = j + FRAME_LEN
            append((t, x, y, z, w, self._base + i))
        if i:
            del buf[:i]
            self._base += i
        self.junk_bytes += junk
        self.zero_bytes += zeros
        if frames:
            self.frames_ok += len(frames)
            bt = self.by_type
            for f in frames:
                bt[f[0]] = bt.get(f[0], 0) + 1
        return frames

    def reset(self) -> None:
        """Forget a partial frame (after a reconnect the old bytes cannot continue)."""
        if self._buf:
            self.junk_bytes += len(self._buf)
            self.zero_bytes += self._buf.count(0)
        self._base += len(self._buf)
        self._buf.clear()


# -- sample level -------------------------------------------------------------------------------


class Wt61cDecoder:
    """Bytes + receive times -> :class:`ImuSample` (one per acc+gyro+angle triple).

    ``baud`` is the configured line rate (used only for stamping). ``frame_id`` is written into every
    sample (the sensor's own axes: mounting is applied by the device wiring or the imu task).
    """

    def __init__(self, device: str = "wt61c", frame_id: str = "imu_link", baud: int = 115200) -> None:
        if baud <= 0:
            raise ValueError("baud must be > 0")
        self.device = device
        self.frame_id = frame_id
        self.parser = FrameParser()
        self._acc: Optional[Frame] = None
        self._gyro: Optional[Frame] = None
        self._partial = False  # a frame of the current reading has been seen
        self._last_stamp = -math.inf
        self.triples = 0
        self.incomplete_triples = 0
        self.other_frames = 0
        self.set_baud(baud)

    def set_baud(self, baud: int) -> None:
        """The line rate changed (after a baud command and reopen)."""
        if baud <= 0:
            raise ValueError("baud must be > 0")
        self.baud = baud
        self._byte_time = byte_time(baud)
        self._triple_time = 3 * FRAME_LEN * self._byte_time

    def feed(self, data: bytes, recv: float) -> List[ImuSample]:
        """Process a chunk received at host time ``recv`` (s); the samples it completed, oldest first
        (the :class:`drivers.codec.Codec` shape)."""
        frames = self.parser.feed(data)
        if not frames:
            return []
        end = self.parser.offset
        bt = self._byte_time
        out: List[ImuSample] = []
        for f in frames:
            typ = f[0]
            if typ == TYPE_ACC:
                if self._partial:  # the previous reading never completed
                    self.incomplete_triples += 1
                self._acc = f
                self._gyro = None
                self._partial = True
            elif typ == TYPE_GYRO:
                if self._acc is not None and self._gyro is None:
                    self._gyro = f
                else:  # out of place: this reading is broken; counted once, at its end
                    self._acc = None
                    self._gyro = None
                    self._partial = True
            elif typ == TYPE_ANGLE:
                acc, gyro = self._acc, self._gyro
                self._acc = None
                self._gyro = None
                self._partial = False
                if acc is None or gyro is None:
                    self.incomplete_triples += 1
                    continue
                stamp = recv - (end - f[5]) * bt - self._triple_time
                if stamp < self._last_stamp:
                    stamp = self._last_stamp
                self._last_stamp = stamp
                out.append(self._sample(acc, gyro, f, stamp, recv))
            else:
                self.other_frames += 1
        self.triples += len(out)
        return out

    def _sample(self, acc: Frame, gyro: Frame, ang: Frame, stamp: float, recv: float) -> ImuSample:
        a = ACC_SCALE
        g = GYRO_SCALE
        r = ANGLE_SCALE
        return ImuSample(
            stamp=stamp,
            recv=recv,
            device=self.device,
            frame_id=self.frame_id,
            accel=(acc[1] * a, acc[2] * a, acc[3] * a),
            gyro=(gyro[1] * g, gyro[2] * g, gyro[3] * g),
            device_rpy=(ang[1] * r, ang[2] * r, ang[3] * r),
            temperature=acc[4] / 340.0 + 36.53,
        )

    def reset(self) -> None:
        """Drop partial frames and triples (call after a reconnect: old bytes cannot continue)."""
        self.parser.reset()
        if self._partial:
            self.incomplete_triples += 1
        self._acc = None
        self._gyro = None
        self._partial = False

    def counters(self) -> Dict[str, int]:
        """Rejection and progress counters for status and ``scout decode``'s summary.

        ``junk_bytes`` are the bytes outside valid frames that are not 0x00 filler (noise, broken
        frames); ``zero_filler_bytes`` the 0x00 bytes between frames (the WitMotion demo buffer's
        filler, harmless), so a healthy stream with filler shows no junk.
        """
        p = self.parser
        return {
            "frames_ok": p.frames_ok,
            "checksum_failures": p.checksum_failures,
            "bad_type": p.bad_type,
            "junk_bytes": p.junk_bytes - p.zero_bytes,
            "zero_filler_bytes": p.zero_bytes,
            "triples": self.triples,
            "incomplete_triples": self.incomplete_triples,
            "other_frames": self.other_frames,
            "bytes": p.offset,
        }


# -- encoding (emulator, tests) -----------------------------------------------------------------


def encode_frame(ftype: int, x: int, y: int, z: int, t: int = 0) -> bytes:
    """One valid frame with raw int16 values (clamped to the int16 range)."""
    head = struct.pack("<BB4h", HEADER, ftype, _i16(x), _i16(y), _i16(z), _i16(t))
    return head + bytes([sum(head) & 0xFF])


def raw_temperature(celsius: float) -> int:
    return _i16(round((celsius - 36.53) * 340.0))


def encode_triple(
    accel: Sequence[float], gyro: Sequence[float], rpy: Sequence[float], temperature: float = 25.0
) -> bytes:
    """The 33 bytes a WT61C sends for one reading, from SI values (m/s², rad/s, rad, °C).

    Values beyond the sensor's range saturate at ±full scale, as the MPU6050 does; angles are wrapped
    into [-pi, pi).
    """
    tr = raw_temperature(temperature)
    a = [_i16(round(v / ACC_SCALE)) for v in accel]
    g = [_i16(round(v / GYRO_SCALE)) for v in gyro]
    r = [_i16(round(_wrap_pi(v) / ANGLE_SCALE)) for v in rpy]
    return (
        encode_frame(TYPE_ACC, a[0], a[1], a[2], tr)
        + encode_frame(TYPE_GYRO, g[0], g[1], g[2], tr)
        + encode_frame(TYPE_ANGLE, r[0], r[1], r[2], tr)
    )


def _i16(v: int) -> int:
    return -32768 if v < -32768 else 32767 if v > 32767 else int(v)


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


# -- host -> device commands --------------------------------------------------------------------

CMD_PREFIX = b"\xff\xaa"
#: WT61C/JY61 3-byte commands (protocols.md §3.3; no checksum, never acknowledged).
CMD_ZERO_YAW = b"\xff\xaa\x52"
CMD_ACC_CALIBRATION = b"\xff\xaa\x67"
CMD_SLEEP_TOGGLE = b"\xff\xaa\x60"
CMD_UART_MODE = b"\xff\xaa\x61"
CMD_I2C_MODE = b"\xff\xaa\x62"
CMD_BAUD_115200 = b"\xff\xaa\x63"
CMD_BAUD_9600 = b"\xff\xaa\x64"
CMD_MOUNT_HORIZONTAL = b"\xff\xaa\x65"
CMD_MOUNT_VERTICAL = b"\xff\xaa\x66"
#: Command bytes of the 3-byte WT61C/JY61 set.
SHORT_COMMANDS = frozenset(c[2] for c in (
    CMD_ZERO_YAW, CMD_ACC_CALIBRATION, CMD_SLEEP_TOGGLE, CMD_UART_MODE, CMD_I2C_MODE,
    CMD_BAUD_115200, CMD_BAUD_9600, CMD_MOUNT_HORIZONTAL, CMD_MOUNT_VERTICAL,
))
#: Output rate that goes with each baud rate (third-party notes, protocols.md §3.1).
RATE_FOR_BAUD = {115200: 100.0, 9600: 20.0}


def baud_command(baud: int) -> bytes:
    """The command that switches a WT61C to ``baud`` (then reopen the port at that rate)."""
    if baud == 115200:
        return CMD_BAUD_115200
    if baud == 9600:
        return CMD_BAUD_9600
    raise ValueError(f"WT61C supports 9600 and 115200 baud, not {baud}")


def mount_command(mounting: str) -> bytes:
    """``horizontal`` or ``vertical`` installation (the device's own attitude reference)."""
    if mounting == "horizontal":
        return CMD_MOUNT_HORIZONTAL
    if mounting == "vertical":
        return CMD_MOUNT_VERTICAL
    raise ValueError(f"mounting must be 'horizontal' or 'vertical', not {mounting!r}")


# JY901-style "standard protocol" (WitStandardProtocol_JY901: REG.h, wit_c_sdk.c).
REG_SAVE = 0x00
REG_CALSW = 0x01
REG_RRATE = 0x03
REG_BAUD = 0x04
REG_READ = 0x27
REG_KEY = 0x69
KEY_UNLOCK = 0xB588
CALSW_NORMAL = 0
CALSW_GYRO_ACC = 1
CALSW_ZERO_YAW = 4


def register_write(reg: int, value: int) -> bytes:
    """``FF AA reg dataL dataH``: a 16-bit register write on standard-protocol devices."""
    if not 0 <= reg <= 0xFF:
        raise ValueError("register out of range")
    v = value & 0xFFFF
    return bytes([0xFF, 0xAA, reg, v & 0xFF, v >> 8])


def unlock_command() -> bytes:
    """KEY = 0xB588, required before any register write (bytes FF AA 69 88 B5)."""
    return register_write(REG_KEY, KEY_UNLOCK)


def save_command() -> bytes:
    """SAVE = 0 (bytes FF AA 00 00 00): keep the written configuration across power cycles."""
    return register_write(REG_SAVE, 0)


def register_read(reg: int) -> bytes:
    """``FF AA 27 regL regH``: ask for a 0x5F frame holding four registers from ``reg``."""
    return register_write(REG_READ, reg)
