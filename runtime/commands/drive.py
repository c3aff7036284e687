"""``scout drive stop|resume|forward N|backward N|status``: manual override of the rover's drive.

Talks to the running service over its control socket (the decision task's ``drive.*`` commands).
``stop`` holds the rover stopped until ``resume``; ``forward N`` / ``backward N`` drive at duty N
(0..255) but stay subject to every failsafe and to the obstacle policy's speed caps.
"""

from __future__ import annotations

import argparse

from runtime.commands.common import add_config_arg, call, int_range, print_json

NAME = "drive"
HELP = "manual drive override on a running rover: stop, resume, forward N, backward N, status"
DESCRIPTION = (
    "Override the rover's drive decision over the control socket. 'stop' holds STOP until 'resume'; "
    "'forward N' / 'backward N' drive at PWM duty N (0..255), still capped by the obstacle policy "
    "and stopped by every failsafe (stale perception, CRITICAL, loop stall, failed chain task)."
)


def _sub_config(s: argparse.ArgumentParser) -> None:
    # Also accepted after the action; SUPPRESS keeps a --config given before it.
    s.add_argument("--config", metavar="PATH", default=argparse.SUPPRESS, help=argparse.SUPPRESS)


def register(p: argparse.ArgumentParser) -> None:
    add_config_arg(p)
    sub = p.add_subparsers(dest="action", metavar="ACTION")
    s = sub.add_parser("stop", help="hold the rover stopped until resume")
    _sub_config(s)
    s.set_defaults(func=main)
    s = sub.add_parser("resume", help="drive by the obstacle policy again")
    _sub_config(s)
    s.set_defaults(func=main)
    for name in ("forward", "backward"):
        s = sub.add_parser(name, help=f"drive {name} at duty N (0..255), failsafes still apply")
        s.add_argument("speed", type=int_range(0, 255), metavar="N", help="PWM duty 0..255 (capped by the obstacle policy)")
        _sub_config(s)
        s.set_defaults(func=main)
    s = sub.add_parser("status", help="mode, command, failsafe reasons")
    _sub_config(s)
    s.set_defaults(func=main)
    p.set_defaults(func=_no_action)


def _no_action(args: argparse.Namespace) -> int:
    import sys

    print("scout drive: name an ACTION (stop, resume, forward N, backward N, status)", file=sys.stderr)
    return 2


def main(args: argparse.Namespace) -> int:
    action = args.action
    if action in ("forward", "backward"):
        res = call(args, f"drive.{action}", {"speed": args.speed})
    else:
        res = call(args, f"drive.{action}")
    print_json(res)
    return 0
