"""``scout imu calibrate|zero-yaw|status|mount|baud``: IMU commands to the running service.

They travel over the control socket to the IMU device (``imu.calibrate``, ``imu.zero-yaw``,
``imu.mount``, ``imu.baud``) or the imu task (``imu.status``). The service refuses device commands
while the IMU is moving; ``--force`` sends them anyway.
"""

from __future__ import annotations

import argparse
from typing import Any, Dict

from runtime.commands.common import add_config_arg, call, print_json

NAME = "imu"
HELP = "IMU commands: calibrate, zero-yaw, status, mount, baud (to the running service)"
DESCRIPTION = (
    "Send an IMU command to the running service over its control socket. calibrate: accelerometer "
    "calibration on the device (keep it level and still) and a fresh gyro-bias estimate; zero-yaw: set "
    "the device's and the estimator's yaw to zero; status: bias, stillness, attitude, sample age; mount: "
    "horizontal/vertical installation; baud: switch the device's line rate (the driver reopens the port). "
    "Device commands are refused while the IMU is moving unless --force is given."
)


def register(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="imu_cmd", metavar="ACTION")
    for name, help_ in (
        ("calibrate", "accelerometer calibration + new gyro bias estimate (device still and level)"),
        ("zero-yaw", "set yaw to zero (device and estimator)"),
        ("status", "bias, stillness, attitude, rate and sample age"),
        ("mount", "tell the device how it is installed"),
        ("baud", "switch the device's baud rate, then reopen the port at it"),
    ):
        sp = sub.add_parser(name, help=help_, description=help_)
        add_config_arg(sp)
        if name != "status":
            sp.add_argument("--device", default="", help="IMU device name (default: the primary one)")
            sp.add_argument("--force", action="store_true", help="send even if the IMU is moving or its state is unknown")
        if name == "mount":
            sp.add_argument("mounting", choices=["horizontal", "vertical"], help="how the IMU is installed")
        if name == "baud":
            sp.add_argument("baud", type=int, choices=[9600, 115200], help="new line rate (the WT61C knows these two)")
        sp.set_defaults(func=main, imu_action=name)
    p.set_defaults(func=_usage)


def _usage(args: argparse.Namespace) -> int:
    import sys

    print("scout imu: name an ACTION (calibrate, zero-yaw, status, mount, baud)", file=sys.stderr)
    return 2


def main(args: argparse.Namespace) -> int:
    action = args.imu_action
    if action == "status":
        print_json(call(args, "imu.status"))
        return 0
    cmd_args: Dict[str, Any] = {}
    if args.device:
        cmd_args["device"] = args.device
    if args.force:
        cmd_args["force"] = True
    if action == "mount":
        cmd_args["mounting"] = args.mounting
    if action == "baud":
        cmd_args["baud"] = args.baud
    print_json(call(args, f"imu.{action}", cmd_args))
    return 0
