"""``scout decode wt61c`` and the codec's ``scout bench decode`` figures."""

from __future__ import annotations

import argparse
import json
import random
import statistics
import sys
import time
from typing import Any, Dict

import msgspec

from drivers import wt61c as codec
from runtime.wire import to_builtins
from runtime.commands.common import nonneg_float, positive_int

def add_decode_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--baud", type=positive_int, default=115200, help="line rate of the capture (for stamping; default 115200)")
    p.add_argument(
        "--rate",
        type=nonneg_float,
        default=0.0,
        help="stamp the n-th sample n/RATE s (captures without host times); default: from byte offsets at --baud",
    )
    p.add_argument("--summary-only", action="store_true", help="print only the summary (stderr)")


def decode(args: argparse.Namespace) -> int:
    """``scout decode wt61c FILE``: one JSON object per ImuSample on stdout, a summary on stderr.

    A raw capture has no host times, so ``recv`` is the time the last byte of its read would have
    arrived on a continuously busy line at ``--baud`` (byte offset × 10/baud), and ``stamp`` follows
    from it as in the driver; ``--rate`` replaces stamps by n/rate.
    """
    try:
        with open(args.input, "rb") as f:
            data = f.read()
    except OSError as e:
        print(f"scout decode wt61c: cannot read {args.input}: {e.strerror or e}", file=sys.stderr)
        return 1
    if args.baud <= 0:
        print("scout decode wt61c: --baud must be > 0", file=sys.stderr)
        return 2
    dec = codec.Wt61cDecoder("wt61c", "imu_link", args.baud)
    bt = codec.byte_time(args.baud)
    out = sys.stdout
    n = 0
    chunk = 4096
    dumps = json.dumps
    for i in range(0, len(data), chunk):
        part = data[i : i + chunk]
        for s in dec.feed(part, (i + len(part)) * bt):
            if args.rate > 0:
                s = msgspec.structs.replace(s, stamp=n / args.rate)
            n += 1
            if not args.summary_only:
                out.write(dumps(to_builtins(s)))
                out.write("\n")
    c = dec.counters()
    summary = {
        "file": args.input,
        "bytes": len(data),
        "samples": n,
        "frames_ok": c["frames_ok"],
        "checksum_failures": c["checksum_failures"],
        "junk_bytes": c["junk_bytes"],
        "zero_filler_bytes": c["zero_filler_bytes"],
        "bad_type": c["bad_type"],
        "incomplete_triples": c["incomplete_triples"],
        "other_frames": c["other_frames"],
        "trailing_partial_bytes": dec.parser.pending,
    }
    print(
        "wt61c: {samples} samples from {frames_ok} frames ok; {checksum_failures} checksum failures; "
        "{junk_bytes} junk bytes; {zero_filler_bytes} zero-filler bytes; {incomplete_triples} incomplete triples; "
        "{other_frames} other frames; {trailing_partial_bytes} trailing partial bytes".format(**summary),
        file=sys.stderr,
    )
    print(json.dumps(summary), file=sys.stderr)
    return 0


def bench_decode() -> Dict[str, Any]:
    """Codec throughput on one core: 20 000 readings with some 0x00 filler, fed in 64-byte reads."""

    rng = random.Random(1)
    parts = []
    for k in range(20000):
        a = (rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(-20, 20))
        g = (rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-5, 5))
        r = (rng.uniform(-3, 3), rng.uniform(-1.5, 1.5), rng.uniform(-3, 3))
        parts.append(codec.encode_triple(a, g, r, 37.0))
        if k % 10 == 0:
            parts.append(bytes(5))
    data = b"".join(parts)
    chunks = [data[i : i + 64] for i in range(0, len(data), 64)]
    times = []
    frames = 0
    for _ in range(5):
        dec = codec.Wt61cDecoder("bench", "imu_link", 115200)
        t0 = time.perf_counter()
        for i, c in enumerate(chunks):
            dec.feed(c, i * 1e-3)
        times.append(time.perf_counter() - t0)
        frames = dec.parser.frames_ok
        assert dec.triples == 20000
    med = statistics.median(times)
    fps = frames / med
    line = 3 * codec.RATE_FOR_BAUD[115200]
    return {
        "frames_per_s": round(fps),
        "samples_per_s": round(fps / 3),
        "line_rate_frames_per_s": line,
        "x_line_rate": round(fps / line, 1),
        "runs": len(times),
        "median_s": round(med, 4),
    }


