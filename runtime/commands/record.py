"""``scout record``: run the service with raw-input recording to a given file."""

from __future__ import annotations

# Scout modules are imported inside the functions that use them, on purpose: `scout` imports every
# command and bench module to build its parser, and `scout status` must not pay for numpy, scipy and
# the App (docs/architecture.md, "Where a line belongs").

import argparse
import os

import msgspec

from runtime import log as logsetup
from runtime import loop as loopmod
from runtime.commands.common import add_config_arg, load_config, positive_float

NAME = "record"
HELP = "run the service and capture every driver's raw input to FILE, for exact replay"
DESCRIPTION = (
    "Like `scout run`, with [recording] enabled and its path set to FILE. The file is readable up to "
    "its last flushed chunk even after a crash; `scout replay FILE` feeds it through the same codecs."
)


def register(p: argparse.ArgumentParser) -> None:
    add_config_arg(p)
    p.add_argument("--out", metavar="FILE", required=True, help="recording file to write")
    p.add_argument("--duration", type=positive_float, default=None, metavar="S", help="stop after S seconds")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    cfg = msgspec.structs.replace(cfg, recording=msgspec.structs.replace(cfg.recording, enabled=True, path=args.out))
    logsetup.setup(cfg.logging.level, getattr(args, "verbose", 0), cfg.logging.timestamps)
    from runtime.app import App

    async def _main() -> int:
        app = App(cfg)
        if args.duration:
            import asyncio

            asyncio.get_running_loop().call_later(args.duration, app.request_stop, "duration reached")
        return await app.run()

    kind = os.environ.get("SCOUT_LOOP") or cfg.runtime.loop
    return loopmod.run(_main(), kind)  # type: ignore[arg-type]
