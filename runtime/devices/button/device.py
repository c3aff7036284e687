"""The mapping button: ``button-evdev``, ``button-sysfs``, ``button-pcf8574`` (and always the socket).

A short press toggles mapping (``map.toggle``); a long press (``long_press``, default 3 s) saves a
snapshot (``map.save``) or discards the session (``map.discard``), by ``long_action``. The button
calls the same handlers as the control socket, in-process (docs/architecture.md). Without a button
device the control socket (``scout map ...``) is the way in.

Sources of the button's level:

* ``button-evdev``: a Linux input device ``/dev/input/eventN``, e.g. made by the ``gpio-key``
  device-tree overlay (``dtoverlay=gpio-key,gpio=17,keycode=256,label=scout`` on a Raspberry Pi;
  keycode 256 = BTN_0 reaches no desktop or logind action, unlike the overlay's default 116 =
  KEY_POWER which logind turns into a shutdown). Records are ``struct input_event`` from
  linux/include/uapi/linux/input.h: ``struct timeval`` (two ``long``) then ``__u16 type``,
  ``__u16 code``, ``__s32 value`` = 24 bytes on 64-bit userspace, 16 on 32-bit (where the kernel
  keeps 32-bit seconds even with a 64-bit time_t libc). ``EV_KEY`` = 1, value 1 press, 0 release,
  2 autorepeat (ignored). Read on the loop through ``add_reader``; ``grab`` takes the device for
  this process (``EVIOCGRAB``) so the key reaches nothing else.
* ``button-sysfs``: a GPIO value file (``/sys/class/gpio/gpioN/value``, legacy images) polled every
  ``poll_interval``; the pin is exported and set to input if needed.
* ``button-pcf8574``: a pin of a PCF8574-style I²C expander read with smbus2. The chip's pins are
  quasi-bidirectional: a pin reads as an input only while it is written 1, so every write keeps the
  input bit (and unused bits) at 1; a button pulls its pin to ground (``active_low``).

Config examples::

    [devices.button]            # gpio-keys overlay: dtoverlay=gpio-key,gpio=17,keycode=256,label=scout
    type = "button-evdev"
    path = "/dev/input/by-path/platform-button@11-event"
    key_code = 256
    led_gpio = 27               # optional status LED on GPIO 27 (sysfs)

    [devices.button]            # legacy sysfs line, button to ground with the pull-up enabled
    type = "button-sysfs"
    gpio = 17

    [devices.button]            # PCF8574 at 0x20 on /dev/i2c-1: button on P0, LED (sinking) on P1
    type = "button-pcf8574"
    bus = 1
    address = 0x20
    bit = 0
    led_bit = 1
    long_action = "discard"

``event_size = 0`` uses this process's own ``struct input_event`` size (what the kernel writes to it);
the size cannot be told from the bytes alone, so a 16/24 mismatch (a 32-bit userspace reading a dump
from a 64-bit one, say) is set explicitly.

Debounce and press timing are done by :class:`PressClassifier`, which is sans-IO (levels and times in,
press events out) like :class:`InputEventDecoder`, so both are tested without hardware. Feedback: an
optional LED (a sysfs GPIO, or a pin of the same expander) and/or buzzer show the mapping state and
its results (:class:`Feedback`); every press and its outcome is also a log line and the device's
status ``detail``.
"""

from __future__ import annotations

import asyncio
import errno
import fcntl
import logging
import os
from typing import Any, Callable, List, Optional

from drivers.button import EVIOCGRAB
from runtime.devices.base import DeviceContext
from runtime.devices.contract import DeviceType, Feed

from . import gpio
from .button import _button_of, _supervise, feeder
from .config import EvdevButtonConfig, Pcf8574ButtonConfig, SysfsButtonConfig
from .gpio import SysfsGpio, _Expander

log = logging.getLogger("scout.button")

async def _run_evdev(ctx: DeviceContext, path: str = "") -> None:
    """Read the input device ``path`` (default: the configured one; the twin passes its FIFO)."""
    button = _button_of(ctx)
    cfg: EvdevButtonConfig = ctx.config  # type: ignore[assignment]
    path = path or cfg.path
    feed = feeder(ctx)
    loop = asyncio.get_running_loop()

    async def source(lost: asyncio.Event) -> None:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
        size = feed.decoder.size  # type: ignore[attr-defined]
        failure: List[OSError] = []

        def readable() -> None:
            while True:
                try:
                    data = os.read(fd, size * 64)
                except BlockingIOError:
                    return
                except OSError as e:  # ENODEV when the device goes away
                    failure.append(e)
                    lost.set()
                    return
                if not data:  # a FIFO whose writer closed: not a device any more
                    failure.append(OSError(errno.ENODEV, "input closed"))
                    lost.set()
                    return
                feed(data, button.clock(), "")

        try:
            if cfg.grab:
                try:
                    fcntl.ioctl(fd, EVIOCGRAB, 1)
                except OSError as e:
                    log.debug("button %s: EVIOCGRAB on %s failed: %s", ctx.name, path, e)
            loop.add_reader(fd, readable)
            ctx.health.connected(f"{path} key {cfg.key_code}, {size}-byte events")
            ticker = asyncio.ensure_future(button.tick_until_stopped(None, lost))
            try:
                await lost.wait()
            finally:
                ticker.cancel()
            if failure:
                raise failure[0]
        finally:
            try:
                loop.remove_reader(fd)
            except Exception:  # pragma: no cover
                pass
            os.close(fd)

    await _supervise(button, source)


# -- sysfs ---------------------------------------------------------------------------------------


async def _run_sysfs(ctx: DeviceContext, value_path: str = "") -> None:
    """Poll the GPIO line (or ``value_path``: the configured one, or the twin's value file)."""
    button = _button_of(ctx)
    cfg: SysfsButtonConfig = ctx.config  # type: ignore[assignment]
    value_path = value_path or cfg.value_path
    feed = feeder(ctx)

    async def source(lost: asyncio.Event) -> None:
        if value_path:
            fd = os.open(value_path, os.O_RDONLY | os.O_CLOEXEC)
            where = value_path
        else:
            g = SysfsGpio(cfg.gpio_root, cfg.gpio, "in")
            g.open()
            assert g.fd is not None
            fd, where = g.fd, os.path.join(g.path, "value")
        last: List[bytes] = [b""]
        failure: List[OSError] = []

        def poll() -> None:
            try:
                data = os.pread(fd, 8, 0)
            except OSError as e:
                failure.append(e)
                lost.set()
                return
            now = button.clock()
            ctx.health.seen(now)
            if data != last[0]:  # record changes only: the level is all that matters
                last[0] = data
                feed(data, now, "")
            else:
                button.handle(button.classifier.poll(now), now)

        try:
            ctx.health.connected(f"{where} polled every {cfg.poll_interval * 1e3:.0f} ms")
            await button.tick_until_stopped(poll, lost)
            if failure:
                raise failure[0]
        finally:
            os.close(fd)

    await _supervise(button, source)


async def _run_pcf8574(ctx: DeviceContext, open_bus: Optional[Callable[[int], Any]] = None) -> None:
    """Poll the expander through ``open_bus(bus_number)`` (default smbus2; the twin passes its fake)."""
    button = _button_of(ctx)
    cfg: Pcf8574ButtonConfig = ctx.config  # type: ignore[assignment]
    feed = feeder(ctx)

    async def source(lost: asyncio.Event) -> None:
        bus = (open_bus or gpio.open_smbus)(cfg.bus)
        exp = _Expander(bus, cfg)
        last: List[int] = [-1]
        failure: List[OSError] = []

        def outputs(led: bool, buzz: bool) -> None:
            try:
                exp.set_outputs(led, buzz)
            except OSError as e:
                failure.append(e)
                lost.set()

        def poll() -> None:
            try:
                v = int(bus.read_byte(cfg.address)) & 0xFF
            except OSError as e:
                failure.append(e)
                lost.set()
                return
            now = button.clock()
            ctx.health.seen(now)
            if v != last[0]:
                last[0] = v
                feed(bytes([v]), now, "")
            else:
                button.handle(button.classifier.poll(now), now)

        try:
            exp.set_outputs(False, False)  # all pins high: the button pin becomes an input
            button.expander = exp
            button.expander_outputs = outputs  # type: ignore[method-assign]
            ctx.health.connected(f"i2c-{cfg.bus} 0x{cfg.address:02x} pin {cfg.bit}")
            button.write_outputs(button.clock(), force=True)
            await button.tick_until_stopped(poll, lost)
            if failure:
                raise failure[0]
        finally:
            button.expander = None
            try:
                bus.close()
            except Exception:  # noqa: BLE001
                pass

    await _supervise(button, source)


async def _shutdown(ctx: DeviceContext) -> None:
    """Outputs off at service stop (the LED must not claim mapping when nothing runs)."""
    b = getattr(ctx, "button", None)
    if b is not None:
        b.outputs_off()
        if b.expander is not None:
            try:
                b.expander.set_outputs(False, False)
            except OSError:
                pass


class _ButtonType(DeviceType):
    """What the three button types share: outputs off at stop, the replay feeder."""

    async def shutdown(self, ctx: DeviceContext) -> None:
        await _shutdown(ctx)

    def feeder(self, ctx: DeviceContext) -> Optional[Feed]:
        return feeder(ctx)


class EvdevButton(_ButtonType):
    """``type = "button-evdev"``: a key of a Linux input device."""

    name = "button-evdev"
    config = EvdevButtonConfig
    twin = "button-evdev-emulator"

    async def run(self, ctx: DeviceContext) -> None:
        await _run_evdev(ctx)


class SysfsButton(_ButtonType):
    """``type = "button-sysfs"``: a GPIO line through the legacy sysfs interface."""

    name = "button-sysfs"
    config = SysfsButtonConfig
    twin = "button-sysfs-emulator"

    async def run(self, ctx: DeviceContext) -> None:
        await _run_sysfs(ctx)


class Pcf8574Button(_ButtonType):
    """``type = "button-pcf8574"``: a pin of a PCF8574-style I²C expander."""

    name = "button-pcf8574"
    config = Pcf8574ButtonConfig
    twin = "button-pcf8574-emulator"

    async def run(self, ctx: DeviceContext) -> None:
        await _run_pcf8574(ctx)
