"""``scout status``: ask the running service for its status snapshot.

By default a short block a person can read (devices with their state and rate, tasks, loop stall,
memory, the mapping session); ``--json`` prints the whole snapshot (some 500 lines: every counter of
every device, task and bus mailbox), ``--summary`` the one line systemd shows.
"""

from __future__ import annotations

import argparse
from typing import Any, Dict, List

from runtime.commands.common import add_config_arg, call, print_json

NAME = "status"
HELP = "show the running service's status (devices, tasks, loop stall, memory, mapping); --json for everything"


def register(p: argparse.ArgumentParser) -> None:
    add_config_arg(p)
    p.add_argument("--json", action="store_true", help="print the whole status snapshot as JSON")
    p.add_argument("--summary", action="store_true", help="print only the one-line summary (as systemd shows it)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    st = call(args, "status")
    if args.json:
        print_json(st)
    elif args.summary:
        print(st.get("summary", ""))
    else:
        print(format_status(st))
    return 0


def _num(v: Any, fmt: str = "{:.1f}") -> str:
    return "-" if not isinstance(v, (int, float)) else fmt.format(v)


def format_status(st: Dict[str, Any]) -> str:
    """The human block: one idea per line, the full detail left to ``--json``."""
    health = "healthy" if st.get("healthy", True) else "UNHEALTHY: " + "; ".join(st.get("unhealthy") or [])
    lines = [
        f"scout {st.get('version', '?')}: profile {st.get('profile', '?')}, {st.get('state', '?')} for "
        f"{_num(st.get('uptime_s'), '{:.0f}')} s (pid {st.get('pid', '?')}, {st.get('loop', '?')} loop), {health}"
    ]
    devices = st.get("devices") or {}
    lines.append("devices:" if devices else "devices: none")
    for name, d in devices.items():
        lines.append(f"  {name:<12} {d.get('device_type', ''):<20} {d.get('state', '?'):<12} "
                     f"{_num(d.get('rate_hz')):>7} Hz  {d.get('detail', '')}".rstrip())
    tasks = st.get("tasks") or {}
    running = sum(1 for t in tasks.values() if t.get("state") == "running")
    restarts = sum(int(t.get("restarts") or 0) for t in tasks.values())
    lines.append(f"tasks: {running} of {len(tasks)} running, {restarts} restart(s)")
    for name, t in tasks.items():
        if t.get("state") != "running" or t.get("restarts"):
            err = f": {t['last_error']}" if t.get("last_error") else ""
            lines.append(f"  {name}: {t.get('state', '?')}, {t.get('restarts', 0)} restart(s){err}")
    stall = st.get("loop_stall_ms") or {}
    lines.append(f"loop stall: p50 {_num(stall.get('p50'))} ms, p99 {_num(stall.get('p99'))} ms, "
                 f"max {_num(stall.get('max'))} ms")
    lines.append(f"memory: rss {_num(st.get('rss_mb'))} MB (peak {_num(st.get('peak_rss_mb'))} MB)")
    lines.append(_mapping_line(st.get("mapping")))
    lines.append("(scout status --json prints everything)")
    return "\n".join(lines)


def _mapping_line(m: Any) -> str:
    if not isinstance(m, dict):
        return "mapping: not running (disabled in the config)"
    parts: List[str] = [f"mapping: {m.get('state', '?')}"]
    if m.get("session"):
        size = m.get("map_size_m") or [0.0, 0.0]
        parts.append(f"session {m['session']}, {m.get('scans_integrated', 0)} scans, "
                     f"{_num(size[0])} m x {_num(size[1])} m, {m.get('folder', '')}")
    last = m.get("last_save") or {}
    if last:
        parts.append(f"last save {last.get('at')}" + ("" if last.get("ok", True) else f" FAILED: {last.get('error')}"))
    if m.get("maps_dir_problem"):
        parts.append(f"maps_dir problem: {m['maps_dir_problem']}")
    return "; ".join(parts)
