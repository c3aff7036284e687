"""``scout decode lakibeam`` and the codec's ``scout bench decode`` figures.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from typing import Any, Dict, Optional

import msgspec
import numpy as np

from drivers import lakibeam as lk
from drivers.udp_link import normalize_ip
from drivers.formats import pcap
from runtime.emulators.lakibeam import LakibeamEmulator, StaticPose
from runtime.messages import LaserScan
from runtime.sim.world import World
from runtime.commands.common import finite_float, nonneg_float, port_number, positive_int

from .config import LakibeamConfig


# -- decode -------------------------------------------------------------------------------------------

#: The sender a capture is decoded for by default: the configured default, as the service filters.
DEFAULT_DEVICE_IP: str = next(f.default for f in msgspec.structs.fields(LakibeamConfig) if f.name == "device_ip")


def add_decode_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--resolution", default="auto", help="0.25, 0.1 or auto (from the first valid packet)")
    p.add_argument("--frequency", type=positive_int, default=25, help="nominal scan frequency (a starting guess; it is measured)")
    p.add_argument(
        "--device-ip",
        default=DEFAULT_DEVICE_IP,
        help=f"pcap: decode the datagrams of this sender (default {DEFAULT_DEVICE_IP}, the configured default, as "
        "the service does); 'any' merges every sender",
    )
    p.add_argument("--port", type=port_number, default=None, help="pcap: keep only datagrams to this UDP port")
    p.add_argument("--max-missing-packets", type=nonneg_float, default=2.0,
                   help="drop a turn missing more packets' worth of beams than this (as the config key; default 2)")
    p.add_argument("--yaw", type=finite_float, default=0.0, help="mounting yaw (rad)")
    p.add_argument("--upside-down", action="store_true", help="sensor mounted upside down (rolled 180 deg, applied before --yaw)")
    p.add_argument("--no-arrays", action="store_true", help="omit ranges/intensities/time_offsets (summary lines)")


def _scan_json(s: LaserScan, arrays: bool) -> Dict[str, Any]:
    out: Dict[str, Any] = {
        "stamp": round(s.stamp, 6),
        "recv": round(s.recv, 6),
        "device": s.device,
        "frame_id": s.frame_id,
        "angle_min": s.angle_min,
        "angle_increment": s.angle_increment,
        "beams": int(s.ranges.shape[0]),
        "valid": int(np.isfinite(s.ranges).sum()),
        "range_min": s.range_min,
        "range_max": s.range_max,
        "scan_time": round(s.scan_time, 7),
        "origin": list(s.origin),
    }
    if arrays:
        r = np.round(s.ranges.astype(np.float64), 4)
        out["ranges"] = [None if not math.isfinite(v) else v for v in r.tolist()]
        out["intensities"] = np.round(s.intensities.astype(np.float64), 1).tolist()
        out["time_offsets"] = np.round(s.time_offsets.astype(np.float64), 7).tolist()
    return out


def _payloads(path: str, args: argparse.Namespace, summary: Dict[str, Any]) -> Any:
    """(payload, recv) from a pcap/pcapng (capture time) or a raw payload file (time from the
    packets' own µs timestamps, unwrapped: raw files have no receive times)."""
    if pcap.is_capture(path):
        st = pcap.PcapStats()
        want_ip = None if args.device_ip in ("any", "", None) else normalize_ip(args.device_ip)
        skipped = 0
        others: Dict[str, int] = {}
        for d in pcap.read_udp(path, st):
            if args.port and d.dst_port != args.port:
                skipped += 1
                continue
            if want_ip and d.src_ip != want_ip:
                # another sender on the port (a second sensor): never merged into this one's scans
                others[d.src_ip] = others.get(d.src_ip, 0) + 1
                continue
            yield d.payload, d.ts
        summary["pcap"] = st.as_dict()
        summary["pcap"]["filtered_out"] = skipped + sum(others.values())
        summary["device_ip"] = want_ip or "any"
        summary["other_senders"] = dict(sorted(others.items()))
        return
    sp = lk.PayloadSplitter()
    t = 0.0
    last_ts: Optional[int] = None
    with open(path, "rb") as f:
        while True:
            chunk = f.read(1 << 16)
            if not chunk:
                break
            for pkt in sp.feed(chunk):
                ts = int.from_bytes(pkt[1200:1204], "little")
                if last_ts is not None:
                    dt = ((ts - last_ts + 0x80000000) & 0xFFFFFFFF) - 0x80000000
                    if dt > 0:
                        t += dt * 1e-6
                        last_ts = ts
                else:
                    last_ts = ts
                yield pkt, t
    sp.finish()
    summary["raw"] = {"packets": sp.packets, "rejected_bytes": sp.rejected_bytes}


def _guess_resolution(path: str, args: argparse.Namespace) -> float:
    for data, _ in _payloads(path, args, {}):
        try:
            pk = lk.decode_packet(data)
        except lk.PacketError:
            continue
        if not math.isnan(pk.step):
            return min(lk.RESOLUTIONS, key=lambda r: abs(r * 100 - pk.step))
    return 0.25


def decode(args: argparse.Namespace) -> int:
    path = args.input
    if not os.path.isfile(path):
        print(f"scout decode lakibeam: no such file: {path}", file=sys.stderr)
        return 2
    try:
        res = _guess_resolution(path, args) if args.resolution == "auto" else float(args.resolution)
        asm = lk.ScanAssembler(
            lk.AssemblerParams(
                resolution=res,
                frequency=float(args.frequency),
                max_missing_packets=args.max_missing_packets,
                mounting=lk.Mounting(yaw=args.yaw, upside_down=args.upside_down),
            )
        )
    except (ValueError, OSError) as e:
        print(f"scout decode lakibeam: {e}", file=sys.stderr)
        return 2
    summary: Dict[str, Any] = {}
    out = sys.stdout
    n = 0
    last = 0.0
    try:
        for data, recv in _payloads(path, args, summary):
            last = recv
            for s in asm.feed(data, recv):
                out.write(json.dumps(_scan_json(s, not args.no_arrays), allow_nan=False) + "\n")
                n += 1
        for s in asm.flush(last):
            out.write(json.dumps(_scan_json(s, not args.no_arrays), allow_nan=False) + "\n")
            n += 1
    except BrokenPipeError:  # `| head`: stop quietly
        return 0
    except pcap.PcapError as e:  # a damaged file must give a message, not a traceback
        print(f"scout decode lakibeam: {e}", file=sys.stderr)
        return 2
    st = asm.counters()
    summary.update(
        {
            "scans": n,
            "resolution_deg": res,
            "beams": asm.n,
            "packets": st["packets"],
            "accepted": st["accepted"],
            "rejected": {k: v for k, v in st.items() if v and k not in ("packets", "accepted", "scans")},
        }
    )
    print(f"lakibeam: {n} scan(s) from {st['packets']} packet(s); {_not_decoded(st, summary)}", file=sys.stderr)
    print(json.dumps(summary), file=sys.stderr)
    return 0


def _not_decoded(st: Dict[str, int], summary: Dict[str, Any]) -> str:
    """The summary line's account of every input that made no scan: rejected packets, bytes of a raw
    file that are no payload, datagrams of other senders (and how to decode those instead)."""
    parts = [lk.describe_rejections(st)] if lk.describe_rejections(st) != "none" else []
    raw_bad = summary.get("raw", {}).get("rejected_bytes", 0)
    if raw_bad:
        parts.append(f"{raw_bad} byte(s) that are no Lakibeam payload")
    text = "rejected: " + (", ".join(parts) if parts else "none")
    others = summary.get("other_senders") or {}
    if others:
        text += (
            f"; {sum(others.values())} datagram(s) from other senders ({', '.join(others)}) not decoded: "
            f"only {summary['device_ip']}'s are; pick another with --device-ip IP, or merge all with --device-ip any"
        )
    return text


# -- benchmark -------------------------------------------------------------------------------------


def bench_decode() -> Dict[str, Any]:
    """Packets/s through the full codec + assembler on one core, as a multiple of the sensor's
    fastest packet rate (30 Hz at 0.1°: 562.5 packets/s). Budget: >= 20x."""
    emu = LakibeamEmulator(
        World.default(), StaticPose(8.25, 9.3, 0.3), ("127.0.0.1", 9), frequency=30, resolution=0.1,
        keep_truth=0, timestamp_start=2**32 - 1_000_000,
    )
    emu.reset_timeline(0.0)
    pkts = [emu.packet(p * lk.POINTS_PER_PACKET) for p in range(1125)]  # 2 s of stream, across the u32 wrap
    period = emu.point_period * lk.POINTS_PER_PACKET
    runs = []
    scans = 0
    for _ in range(5):
        asm = lk.ScanAssembler(lk.AssemblerParams(resolution=0.1, frequency=30.0))
        t0 = time.perf_counter()
        k = 0
        for i, d in enumerate(pkts):
            k += len(asm.feed(d, 100.0 + (i + 1) * period))
        runs.append(time.perf_counter() - t0)
        scans = k
    med = float(np.median(runs))
    rate = len(pkts) / med
    line = lk.nominal_packet_rate(30, 0.1)
    return {
        "packets_per_s": round(rate, 1),
        "line_rate_packets_per_s": line,
        "multiple_of_line_rate": round(rate / line, 2),
        "us_per_packet": round(1e6 * med / len(pkts), 2),
        "scans": scans,
        "runs": len(runs),
        "target_multiple": 20.0,
    }
