"""The device contract (runtime/devices/contract.py) over every registered device type, the codec
protocol (drivers/codec.py) over every codec, and every emulator twin running in an App until its
device reports connected."""

from __future__ import annotations

import argparse
import asyncio
from pathlib import Path
from typing import Any, Callable, Dict

import pytest

from drivers import arduino, lakibeam, livox, livox_control, wit_i2c, wt61c
from drivers.button import InputEventDecoder
from drivers.codec import Codec, FlushingCodec
from runtime import config, registry
from runtime.app import App
from runtime.bench._common import private_loopback
from runtime.devices.button.twin import twin_for
from runtime.devices.contract import DeviceType, validate
from runtime.settings.base import DeviceConfig
from tests.conftest import run_async
from tests.test_imu_i2c import until

TYPES = registry.device_types()
TWINS = [t for t in TYPES if registry.device(t).twin_of is not None]


@pytest.mark.parametrize("name", TYPES)
def test_contract_fields_present_and_typed(name: str) -> None:
    dt = registry.device(name)
    assert isinstance(dt, DeviceType)
    assert dt.name == name
    assert issubclass(dt.config, DeviceConfig) and dt.config is not DeviceConfig
    assert dt.config.__struct_config__.tag == name  # the config tag is the type
    assert isinstance(dt.order, int) and isinstance(dt.chain, bool)
    assert dt.twin is None or dt.twin in TYPES
    assert dt.twin_of is None or registry.device(dt.twin_of).twin == name
    assert validate(dt) == []
    # every real device type has an emulator twin, every twin names its real type
    assert (dt.twin is None) != (dt.twin_of is None)


@pytest.mark.parametrize("name", [t for t in TYPES if registry.device(t).decodes])
def test_decode_available_where_declared(name: str, tmp_path: Path) -> None:
    dt = registry.device(name)
    assert dt.decode_help
    p = argparse.ArgumentParser()
    p.add_argument("input")
    dt.add_decode_args(p)
    empty = tmp_path / "empty.bin"
    empty.write_bytes(b"")
    assert isinstance(dt.decode(p.parse_args([str(empty)])), int)


def test_decode_command_lists_exactly_the_declared_types() -> None:
    from runtime.commands import decode as decode_cmd

    p = argparse.ArgumentParser()
    decode_cmd.register(p)
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    assert sorted(sub.choices) == sorted(t for t in TYPES if registry.device(t).decodes)


def test_a_bad_subclass_is_reported() -> None:
    class Broken(DeviceType):
        name = "nope"
        config = registry.device("wt61c").config  # tag "wt61c" != "nope"
        decode_help = "declared but not implemented"

        async def run(self, ctx: Any) -> None:
            return None

    problems = validate(Broken())
    assert any("tag" in p for p in problems) and any("decode()" in p for p in problems)


CODECS: Dict[str, Callable[[], Any]] = {
    "wt61c": lambda: wt61c.Wt61cDecoder(),
    "lakibeam": lambda: lakibeam.ScanAssembler(lakibeam.AssemblerParams()),
    "livox": lambda: livox.LivoxDecoder(),
    "livox_control": lambda: livox_control.ControlClient(),
    "arduino": lambda: arduino.ReplyParser(),
    "wit_i2c": lambda: wit_i2c.WitI2cDecoder(),
    "button": lambda: InputEventDecoder(24),
}
FLUSHING = {"lakibeam", "livox", "arduino"}


@pytest.mark.parametrize("name", sorted(CODECS))
def test_every_codec_has_the_one_shape(name: str) -> None:
    c = CODECS[name]()
    assert isinstance(c, Codec)
    assert isinstance(c, FlushingCodec) == (name in FLUSHING)
    out = c.feed(b"\x00" * 7, 1.0)
    assert isinstance(out, list)
    counters = c.counters()
    assert counters and all(isinstance(k, str) and isinstance(v, int) for k, v in counters.items())
    if name in FLUSHING:
        assert isinstance(c.flush(2.0), list)


# -- every twin in an App ---------------------------------------------------------------------------


def _twin_table(name: str, tmp: Path) -> Dict[str, Any]:
    if name == "lakibeam-emulator":
        return {"port": 0, "device_ip": private_loopback(1), "emulator": {"source_port": 0, "pose": "static"}}
    if name == "livox-emulator":
        return {"device_ip": private_loopback(2), "port": 0, "imu_port": 0, "cmd_port": 0, "push_port": 0}
    if name == "arduino-emulator":
        return {"port": str(tmp / "tty"), "boot_delay": 0.05}
    if name in ("wt61c-emulator", "wit-i2c-emulator"):
        return {"motion": "scripted"}
    return {}


@pytest.mark.parametrize("name", TWINS)
def test_every_twin_connects_in_an_app(name: str, run_dir: Path) -> None:
    cfg = config.parse(
        {
            "control": {"socket": str(run_dir / "ctl.sock")},
            "sim": {"motion": "rover"},
            "logging": {"level": "warning"},
            "devices": {"dev": {"type": name, **_twin_table(name, run_dir)}},
        }
    )

    async def main() -> None:
        app = App(cfg)
        task = asyncio.ensure_future(app.run())
        try:
            assert await until(lambda: "dev" in app.devices and app.devices["dev"].health.state == "connected", 20.0), (
                app.devices["dev"].health.state, app.devices["dev"].health.detail)
        finally:
            app.request_stop("test")
            await asyncio.wait_for(task, 30.0)

    run_async(main())


@pytest.mark.parametrize("name", [t for t in TWINS if t.startswith("button-")])
def test_button_twins_are_pressed_through_the_real_runner(name: str, run_dir: Path) -> None:
    cfg = config.parse(
        {
            "control": {"socket": str(run_dir / "ctl.sock")},
            "logging": {"level": "warning"},
            "devices": {"b": {"type": name, "debounce": 0.01}},
        }
    )

    async def main() -> None:
        app = App(cfg)
        task = asyncio.ensure_future(app.run())
        try:
            ctx_ready = lambda: "b" in app.devices and twin_for(app.devices["b"]) is not None  # noqa: E731
            assert await until(lambda: ctx_ready() and app.devices["b"].health.state == "connected", 10.0)
            twin = twin_for(app.devices["b"])
            assert twin is not None
            twin.press()
            h = app.devices["b"].health
            assert await until(lambda: h.counters.get("presses", 0) == 1, 5.0), h.counters
            twin.release()
            assert await until(lambda: h.counters.get("short_presses", 0) == 1, 5.0), h.counters
            # the short press called map.toggle in-process; let it finish before the App stops
            assert await until(lambda: h.counters.get("actions_ok", 0) + h.counters.get("actions_failed", 0) == 1, 10.0)
        finally:
            app.request_stop("test")
            await asyncio.wait_for(task, 30.0)

    run_async(main())


def test_wit_i2c_twin_publishes_the_scripted_motion_and_zeroes_yaw(run_dir: Path) -> None:
    cfg = config.parse(
        {
            "control": {"socket": str(run_dir / "ctl.sock")},
            "logging": {"level": "warning"},
            "devices": {"imu": {"type": "wit-i2c-emulator", "motion": "scripted", "rate": 100.0}},
        }
    )

    async def main() -> None:
        app = App(cfg)
        sub = app.bus.subscribe("imu", "test", depth=1000, policy="all")
        task = asyncio.ensure_future(app.run())
        try:
            got: list = []
            assert await until(lambda: len(got.extend(sub.drain()) or got) >= 20, 5.0)
            # at rest at the start of the script: gravity on +z, no rotation
            s = got[-1]
            assert abs(s.accel[2] - 9.80665) < 0.05 and max(abs(g) for g in s.gyro) < 0.01
            res = await app.control.call("imu.zero-yaw", {"force": True})
            assert res["verified"] is True and res["device"] == "imu"
        finally:
            sub.close()
            app.request_stop("test")
            await asyncio.wait_for(task, 30.0)

    run_async(main())


def test_every_task_module_builds() -> None:
    """runtime/tasks holds tasks only: each module offers build(app) (the App calls every one)."""
    from runtime import registry

    mods = registry.task_modules()
    assert mods and all(callable(m.build) for m in mods)
