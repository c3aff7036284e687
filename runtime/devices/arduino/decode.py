"""``scout decode arduino`` and the reply parser's ``scout bench decode`` figures.
"""

from __future__ import annotations

import json
import math
import sys
import time
from typing import Any, Dict

from drivers import arduino as codec
from runtime.commands.common import positive_int


# -- scout decode arduino -----------------------------------------------------------------------------


def add_decode_args(p: Any) -> None:
    p.add_argument(
        "--direction",
        choices=("device", "host"),
        default="device",
        help="device: replies from the Arduino (default); host: commands written to it",
    )
    p.add_argument("--max-line", type=positive_int, default=codec.DEFAULT_MAX_LINE, help="reply line cap (bytes)")


def decode(args: Any) -> int:
    """``scout decode arduino FILE``: one JSON object per reply event (or per host command)."""


    try:
        with open(args.input, "rb") as f:
            data = f.read()
    except OSError as e:
        print(f"scout decode arduino: {e}", file=sys.stderr)
        return 1
    if getattr(args, "direction", "device") == "host":
        good = bad = 0
        for raw in data.split(b"\n"):
            line = raw.strip(b" \t\r")
            if not line:
                continue
            cmd = codec.parse_command_line(line)
            if cmd is None:
                bad += 1
                print(json.dumps({"malformed": line.decode("ascii", "backslashreplace")}))
            else:
                good += 1
                print(json.dumps({"op": cmd.op, "value": cmd.value}))
        print(f"commands: {good} well-formed, {bad} malformed", file=sys.stderr)
        return 0
    events, counters = codec.decode_stream(data, 0.0, args.max_line)
    for ev in events:
        obj: Dict[str, Any] = {"event": type(ev).__name__, "text": ev.text}
        for k in ("op", "value", "mode", "ignored"):
            if hasattr(ev, k):
                obj[k] = getattr(ev, k)
        print(json.dumps(obj))
    print(
        "lines: {rx_lines}, unknown: {rx_unknown}, junk: {rx_junk}, overlong (dropped): {rx_overlong}, "
        "bytes: {rx_bytes}".format(**counters),
        file=sys.stderr,
    )
    return 0


def bench_decode() -> Dict[str, Any]:
    """Reply-parser throughput (lines/s on one core) for ``scout bench decode``."""
    lines = (b"Heartbeat OK\r\n" * 6 + b"Forward, Speed: 150\r\nMotor Stopped\r\n") * 512
    p = codec.ReplyParser()
    n_lines = lines.count(b"\n")
    reps = 5
    best = math.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        for i in range(0, len(lines), 64):
            p.feed(lines[i : i + 64], 0.0)
        best = min(best, time.perf_counter() - t0)
    rate = n_lines / best
    # At 115200 baud 8N1 the line carries 11520 bytes/s; a ~15-byte reply line -> ~770 lines/s.
    return {"lines_per_s": round(rate), "multiple_of_line_rate": round(rate / (11520 / 15.0), 1)}
