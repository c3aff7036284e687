"""Config structs of the button devices and their twins.
"""

from __future__ import annotations

from typing import Annotated, List, Literal

import msgspec

from runtime.settings.base import DeviceConfig, doc


# ---------------------------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------------------------


class ButtonConfig(DeviceConfig, frozen=True, kw_only=True):
    """What every button type shares: timing, actions, feedback outputs."""

    long_press: Annotated[float, doc("hold at least this long for the long-press action", "s", gt=0.2, le=30)] = 3.0
    debounce: Annotated[float, doc("a level must be stable this long to count", "s", ge=0, le=0.5)] = 0.03
    long_action: Annotated[
        Literal["save", "discard"], doc("long press: save a snapshot (map.save) or discard the session (map.discard)")
    ] = "save"
    poll_interval: Annotated[float, doc("level polling period (sysfs, expander)", "s", gt=0.001, le=0.5)] = 0.01
    gpio_root: Annotated[str, doc("sysfs GPIO folder (for the button, LED and buzzer lines)", min_length=1)] = (
        "/sys/class/gpio"
    )
    led_gpio: Annotated[int, doc("sysfs GPIO number of a status LED; -1 = none", ge=-1)] = -1
    led_active_low: Annotated[bool, doc("the LED lights when its line is low")] = False
    buzzer_gpio: Annotated[int, doc("sysfs GPIO number of a buzzer; -1 = none", ge=-1)] = -1
    buzzer_active_low: Annotated[bool, doc("the buzzer sounds when its line is low")] = False
    backoff_initial: Annotated[float, doc("first delay before reopening a lost input", "s", gt=0)] = 0.5
    backoff_max: Annotated[float, doc("longest delay between reopen attempts", "s", gt=0)] = 10.0
    stale_after: Annotated[float, doc("no successful read for this long shows the button stale", "s", gt=0)] = 5.0

    def check(self) -> List[str]:
        out = []
        if self.long_press <= self.debounce:
            out.append("long_press: must be longer than debounce")
        if self.backoff_max < self.backoff_initial:
            out.append("backoff_max: must be >= backoff_initial")
        return out


class EvdevButtonConfig(ButtonConfig, frozen=True, kw_only=True, tag="button-evdev"):
    """``type = "button-evdev"``: a key of a Linux input device (gpio-keys overlay)."""

    path: Annotated[str, doc("input device (a udev symlink such as /dev/input/by-path/... is best)", min_length=1)] = (
        "/dev/input/event0"
    )
    key_code: Annotated[int, doc("key code of the button (the overlay's keycode; 256 = BTN_0)", ge=0, le=0x2FF)] = 256
    event_size: Annotated[
        int, doc("bytes per input_event record: 24 (64-bit), 16 (32-bit), 0 = this process's native size")
    ] = 0
    grab: Annotated[bool, doc("take the device exclusively (EVIOCGRAB) so the key reaches nothing else")] = True

    def check(self) -> List[str]:
        out = super().check()
        if self.event_size not in (0, 16, 24):
            out.append("event_size: must be 0 (native), 16 or 24")
        return out


class SysfsButtonConfig(ButtonConfig, frozen=True, kw_only=True, tag="button-sysfs"):
    """``type = "button-sysfs"``: a GPIO line through the legacy sysfs interface, polled."""

    gpio: Annotated[int, doc("GPIO number (exported and set to input if needed); -1 = use value_path", ge=-1)] = -1
    value_path: Annotated[str, doc("explicit value file instead of gpio_root/gpioN/value")] = ""
    active_low: Annotated[bool, doc("pressed reads 0 (button to ground with a pull-up)")] = True

    def check(self) -> List[str]:
        out = super().check()
        if self.gpio < 0 and not self.value_path:
            out.append("gpio: set a GPIO number or value_path")
        return out


class Pcf8574ButtonConfig(ButtonConfig, frozen=True, kw_only=True, tag="button-pcf8574"):
    """``type = "button-pcf8574"``: a button on a PCF8574-style I²C expander, polled with smbus2."""

    bus: Annotated[int, doc("I²C bus number (/dev/i2c-N)", ge=0)] = 1
    address: Annotated[int, doc("7-bit I²C address (PCF8574: 0x20-0x27, PCF8574A: 0x38-0x3F)", ge=0x03, le=0x77)] = 0x20
    bit: Annotated[int, doc("expander pin of the button", ge=0, le=7)] = 0
    active_low: Annotated[bool, doc("pressed pulls the pin low")] = True
    led_bit: Annotated[int, doc("expander pin of a status LED; -1 = none", ge=-1, le=7)] = -1
    buzzer_bit: Annotated[int, doc("expander pin of a buzzer; -1 = none", ge=-1, le=7)] = -1
    outputs_active_low: Annotated[
        bool, doc("expander LED/buzzer pins are on when low (the chip sinks current far better than it sources)")
    ] = True

    def check(self) -> List[str]:
        out = super().check()
        used = [b for b in (self.led_bit, self.buzzer_bit) if b >= 0]
        if self.bit in used or len(set(used)) != len(used):
            out.append("bit: button, led_bit and buzzer_bit must be different pins")
        return out


class ButtonScript(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """How a button twin presses itself (sub-table ``[devices.<name>.script]``)."""

    every: Annotated[float, doc("press every this many seconds (0 = never; press through the twin's API)", "s", ge=0)] = 0.0
    duration: Annotated[float, doc("how long each scripted press is held", "s", gt=0)] = 0.2


class EvdevButtonEmulatorConfig(EvdevButtonConfig, frozen=True, kw_only=True, tag="button-evdev-emulator"):
    """``type = "button-evdev-emulator"``: the evdev runner on a FIFO fed input_event records (``path`` unused)."""

    script: Annotated[ButtonScript, doc("sub-table: every, duration")] = ButtonScript()


class SysfsButtonEmulatorConfig(SysfsButtonConfig, frozen=True, kw_only=True, tag="button-sysfs-emulator"):
    """``type = "button-sysfs-emulator"``: the sysfs runner polling a value file in a private folder."""

    gpio: Annotated[int, doc("unused by the twin (it polls its own value file)", ge=-1)] = 0
    script: Annotated[ButtonScript, doc("sub-table: every, duration")] = ButtonScript()


class Pcf8574ButtonEmulatorConfig(Pcf8574ButtonConfig, frozen=True, kw_only=True, tag="button-pcf8574-emulator"):
    """``type = "button-pcf8574-emulator"``: the expander runner on a fake smbus2 bus."""

    script: Annotated[ButtonScript, doc("sub-table: every, duration")] = ButtonScript()
