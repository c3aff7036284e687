"""``scout map start|stop|save|status|toggle|discard``: drive the running service's mapping session.

Every action is one request on the control socket (the same handlers the button calls), so the CLI
works wherever ``scout run`` does and says clearly when no service is running.
"""

from __future__ import annotations

import argparse
from typing import Any

from runtime.commands.common import add_config_arg, call, positive_float, print_json

NAME = "map"
HELP = "start, stop, save or inspect the mapping session of the running service"
DESCRIPTION = (
    "Talk to the running service over its control socket. start: begin a session (a new folder under "
    "[mapping] maps_dir, named by the start time); stop: end it and save map.pgm/map.yaml/map.png/"
    "trajectory.tum/session.json; save: write a snapshot and keep mapping; status: state, session, map "
    "size, last save; toggle: what the button's short press does; discard: end the session and delete "
    "its folder."
)

ACTIONS = {
    "start": ("map.start", "start a mapping session"),
    "stop": ("map.stop", "stop mapping and save the session"),
    "save": ("map.save", "save a snapshot now (mapping continues)"),
    "status": ("map.status", "show the mapping state"),
    "toggle": ("map.toggle", "start when idle, stop (and save) when mapping"),
    "discard": ("map.discard", "stop without saving and delete the session folder"),
}


def register(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION")
    for name, (_cmd, help_) in ACTIONS.items():
        sp = sub.add_parser(name, help=help_, description=help_)
        add_config_arg(sp)
        sp.add_argument("--json", action="store_true", help="print the service's reply as JSON")
        sp.add_argument(
            "--timeout", type=positive_float, default=60.0, metavar="S", help="how long to wait for the reply (saves can take a while)"
        )
        sp.set_defaults(func=main)
    p.set_defaults(func=_usage, parser=p)


def _usage(args: argparse.Namespace) -> int:
    args.parser.print_help()
    return 2


def main(args: argparse.Namespace) -> int:
    cmd = ACTIONS[args.action][0]
    res = call(args, cmd, {}, timeout=args.timeout)
    if args.json:
        print_json(res)
    else:
        print(format_result(args.action, res))
    return 0


def format_result(action: str, r: Any) -> str:
    """A few readable lines from a map.* reply."""
    if not isinstance(r, dict):
        return str(r)
    lines = []
    state = r.get("state", "?")
    if action == "discard":
        lines.append(f"discarded session {r.get('discarded', '')}" + (" (folder deleted)" if r.get("folder_removed") else ""))
        lines.append(f"state: {state}")
        return "\n".join(lines)
    head = f"state: {state}"
    if r.get("note"):
        head += f" ({r['note']})"
    lines.append(head)
    if r.get("session"):
        lines.append(f"session: {r['session']}  ({r.get('folder', '')})")
    if r.get("started"):
        lines.append(f"started: {r['started']}, {r.get('duration_s', 0):.0f} s")
    if "scans_integrated" in r:
        size = r.get("map_size_m") or [0, 0]
        lines.append(
            f"scans integrated: {r['scans_integrated']}, map {size[0]:.1f} m x {size[1]:.1f} m, "
            f"{r.get('trajectory_poses', 0)} poses"
        )
    if r.get("path") and action in ("stop", "save", "toggle"):
        lines.append(f"saved: {r['path']} ({', '.join(r.get('files', []))}) in {r.get('save_s', 0):.2f} s")
    last = r.get("last_save") or {}
    if action == "status" and last:
        if last.get("ok"):
            lines.append(f"last save: {last.get('at')} ({last.get('why')}, {last.get('duration_s')} s) {last.get('path')}")
        else:
            lines.append(f"last save FAILED: {last.get('at')}: {last.get('error')}")
    if r.get("autosave_in_s") is not None and action == "status":
        lines.append(f"next autosave in {r['autosave_in_s']:.0f} s")
    if r.get("maps_dir_problem"):
        lines.append(f"maps_dir problem: {r['maps_dir_problem']}")
    if r.get("last_error"):
        lines.append(f"last error: {r['last_error']}")
    return "\n".join(lines)


