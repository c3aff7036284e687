"""The ``imu.calibrate`` / ``imu.zero-yaw`` / ``imu.mount`` / ``imu.baud`` control commands.

They are refused while the device is moving, as the imu task's stillness detector judges it
(``force`` overrides). The task is reached through ``app.imu_estimate``
(:class:`runtime.services.ImuEstimate`), never by importing it: devices do not import tasks.
"""

from __future__ import annotations

import weakref
from typing import Any, Dict

from runtime.control import CommandError
from runtime.devices.base import DeviceContext

_HANDLES: "weakref.WeakKeyDictionary[Any, Dict[str, Any]]" = weakref.WeakKeyDictionary()


def register(ctx: DeviceContext, handle: Any) -> None:
    """Make ``handle`` (a SerialImu or I2cImu) reachable by the ``imu.*`` commands (registered once per App)."""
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
        st = app.imu_estimate
        if st is not None and st.primary in table:
            return table[st.primary]
        return table[sorted(table)[0]]

    def check_still(handle: Any, args: Dict[str, Any]) -> None:
        if args.get("force"):
            return
        st = app.imu_estimate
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
        st = app.imu_estimate
        if st is not None:
            st.reset_bias(h.ctx.name)  # the device's offsets changed: learn the gyro bias again
        res["device"] = h.ctx.name
        return res

    async def zero_yaw(args: Dict[str, Any]) -> Dict[str, Any]:
        h = pick(args)
        check_still(h, args)
        res = await h.zero_yaw()
        st = app.imu_estimate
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


def unregister(ctx: DeviceContext) -> None:
    table = _HANDLES.get(ctx.app)
    if table is not None:
        table.pop(ctx.name, None)


# -- run functions ------------------------------------------------------------------------------
