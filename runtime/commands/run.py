"""``scout run``: the service."""

from __future__ import annotations

# Scout modules are imported inside the functions that use them, on purpose: `scout` imports every
# command and bench module to build its parser, and `scout status` must not pay for numpy, scipy and
# the App (docs/architecture.md, "Where a line belongs").

import argparse
import os

from runtime import log as logsetup
from runtime import loop as loopmod
from runtime.commands.common import add_config_arg, load_config

NAME = "run"
HELP = "run the service (systemd Type=notify)"
DESCRIPTION = (
    "Run Scout: build the devices and tasks the config enables, supervise them, serve the control "
    "socket, and notify systemd. SIGTERM/SIGINT stop it in order (motor STOP, map save)."
)


def register(p: argparse.ArgumentParser) -> None:
    add_config_arg(p)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    logsetup.setup(cfg.logging.level, getattr(args, "verbose", 0), cfg.logging.timestamps)
    from runtime.app import App

    async def _main() -> int:
        app = App(cfg)
        return await app.run()

    # SCOUT_LOOP (asyncio|uvloop) overrides [runtime] loop: the test suite runs under both.
    kind = os.environ.get("SCOUT_LOOP") or cfg.runtime.loop
    return loopmod.run(_main(), kind)  # type: ignore[arg-type]
