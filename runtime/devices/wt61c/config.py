"""Config structs of the IMU devices: ``wt61c`` (serial), ``wit-i2c`` (JY901-style registers over smbus2) and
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

from typing import Annotated, List, Literal, Tuple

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


class WitI2cEmulatorConfig(WitI2cConfig, frozen=True, kw_only=True, tag="wit-i2c-emulator"):
    """``type = "wit-i2c-emulator"``: the ``wit-i2c`` driver against a fake bus fed by simulated motion."""

    motion: Annotated[
        Literal["scenario", "scripted"],
        doc("motion source: the shared [sim] scenario, or the built-in 30 s script (rest, turns, roll)"),
    ] = "scenario"
    update_rate: Annotated[float, doc("how often the emulated device updates its registers", "Hz", gt=0, le=1000)] = 200.0
    noise: Annotated[bool, doc("add white sensor noise (without it a device at rest repeats its block)")] = True
    seed: Annotated[int, doc("random seed of the noise")] = 0
    calibration_time: Annotated[float, doc("how long the device calibrates after imu.calibrate", "s", gt=0, le=30)] = 0.2
