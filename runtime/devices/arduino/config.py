"""Config structs of the Arduino motor link (``type = "arduino"`` / ``"arduino-emulator"``).
"""

from __future__ import annotations

from typing import Annotated, List, Literal

from runtime.settings.base import DeviceConfig, doc


class ArduinoConfig(DeviceConfig, frozen=True, kw_only=True, tag="arduino"):
    """``[devices.<name>] type = "arduino"``: the motor controller on a serial port."""

    port: Annotated[str, doc("serial device path (udev symlink recommended)", min_length=1)] = "/dev/scout-arduino"
    baud: Annotated[int, doc("serial speed (the firmware uses 115200)", "baud", gt=0)] = 115200
    heartbeat_period: Annotated[
        float, doc("HEARTBEAT period while nothing changes; refused above 0.5 (watchdog is 1 s)", "s", gt=0, le=0.5)
    ] = 0.25
    boot_wait: Annotated[
        float, doc("after opening the port, how long to wait for the boot banner before probing", "s", ge=0, le=30)
    ] = 2.5
    reply_timeout: Annotated[
        float, doc("no reply for this long while we keep writing: the link is reopened", "s", gt=0, le=60)
    ] = 3.0
    backoff_initial: Annotated[float, doc("first delay before reopening a lost port", "s", gt=0)] = 0.2
    backoff_max: Annotated[float, doc("longest delay between reopen attempts", "s", gt=0)] = 5.0
    max_line: Annotated[int, doc("longest reply line accepted; longer ones are dropped", "bytes", ge=16, le=4096)] = 128
    stale_after: Annotated[
        float, doc("no reply for this long shows the device as stale", "s", gt=0)
    ] = 1.0

    def check(self) -> List[str]:
        out = []
        if self.backoff_max < self.backoff_initial:
            out.append("backoff_max: must be >= backoff_initial")
        if self.reply_timeout <= self.heartbeat_period:
            out.append("reply_timeout: must be > heartbeat_period")
        return out


class ArduinoEmulatorConfig(ArduinoConfig, frozen=True, kw_only=True, tag="arduino-emulator"):
    """``type = "arduino-emulator"``: the firmware twin on a pty plus the real link on its slave."""

    port: Annotated[str, doc("path of the pty symlink to create (empty = a private temp path)")] = ""
    boot_delay: Annotated[float, doc("emulated bootloader time after power-on", "s", ge=0, le=10)] = 0.5
    watchdog: Annotated[float, doc("emulated firmware watchdog", "s", gt=0, le=10)] = 1.0
    rc_mode: Annotated[Literal["computer", "rc"], doc("emulated RC channel-5 position at power-on")] = "computer"
