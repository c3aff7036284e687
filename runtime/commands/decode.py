"""``scout decode SENSOR INPUT``: raw bytes or a pcap through a device's codec, JSON lines out."""

from __future__ import annotations

import argparse
import sys
from typing import Dict

from runtime import registry
from runtime.devices.contract import DeviceType

NAME = "decode"
HELP = "decode a raw capture (bytes or pcap) with a device codec; JSON lines on stdout"
DESCRIPTION = (
    "Feed a raw byte file (serial devices) or a pcap/pcapng capture (UDP sensors) through the same "
    "sans-IO codec the driver uses. One JSON object per decoded message on stdout; a summary of "
    "rejected bytes/packets on stderr."
)


def _decoders() -> Dict[str, DeviceType]:
    """Device types with a decode command, by name (``scout decode <type>``)."""
    return {t: dt for t in registry.device_types() if (dt := registry.device(t)).decodes}


def register(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="sensor", metavar="SENSOR")
    for name, dt in sorted(_decoders().items()):
        sp = sub.add_parser(name, help=dt.decode_help)
        sp.add_argument("input", metavar="INPUT", help="raw byte file, or pcap/pcapng for UDP sensors")
        dt.add_decode_args(sp)
        sp.set_defaults(func=dt.decode)
    p.set_defaults(func=_no_sensor)


def _no_sensor(args: argparse.Namespace) -> int:
    names = ", ".join(sorted(_decoders())) or "none installed"
    print(f"scout decode: name a SENSOR ({names})", file=sys.stderr)
    return 2
