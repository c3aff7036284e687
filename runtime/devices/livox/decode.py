"""``scout decode livox`` and the codec's ``scout bench decode`` figures.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Dict, List

import numpy as np

from drivers import livox as codec, livox_control as lc
from drivers.formats import pcap
from runtime.messages import PointCloud
from runtime.commands.common import positive_float


# -- scout decode livox -------------------------------------------------------------------------------


def add_decode_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--frames", action="store_true", help="one object per assembled frame instead of per packet")
    p.add_argument("--device-ip", default="", help="only packets from this source (pcap); default: every source")
    p.add_argument("--frame-period", type=positive_float, default=0.1, help="frame period for --frames (s, default 0.1)")
    p.add_argument("--no-points", action="store_true", help="counts and times only, no point arrays")


def _points_json(xyz: np.ndarray, refl: np.ndarray, tag: np.ndarray) -> List[List[float]]:
    xyz = np.round(xyz.astype(np.float64), 4)
    return [[float(a), float(b), float(c), int(r), int(t)] for (a, b, c), r, t in zip(xyz.tolist(), refl.tolist(), tag.tolist())]


def _iter_input(path: str, stats: Dict[str, Any]) -> Any:
    """(recv seconds, source "ip:port", payload) from a pcap/pcapng or a raw payload file."""
    if pcap.is_capture(path):
        pst = pcap.PcapStats()
        stats["pcap"] = pst
        for d in pcap.read_udp(path, pst):
            yield d.ts, f"{d.src_ip}:{d.src_port}", d.payload
        return
    with open(path, "rb") as f:
        blob = f.read()
    stats["raw_skipped_bytes"] = 0
    for _off, payload, skipped in codec.split_raw(blob):
        stats["raw_skipped_bytes"] += skipped
        if payload is None:
            continue
        ts = codec.HEADER.unpack_from(payload)[-1]
        yield ts * 1e-9, "", payload


def _frame_obj(src: str, m: PointCloud, no_points: bool) -> Dict[str, Any]:
    """One assembled frame (``--frames``) as a JSON object."""
    o: Dict[str, Any] = {
        "type": "frame",
        "source": src,
        "stamp": round(m.stamp, 9),
        "points": int(m.xyz.shape[0]),
        "span_s": round(float(m.time_offsets[-1]) if m.xyz.shape[0] else 0.0, 6),
    }
    if not no_points:
        o["xyz_refl_tag"] = _points_json(m.xyz, m.reflectivity, m.tag)
        o["time_offsets"] = [round(float(t), 7) for t in m.time_offsets.tolist()]
    return o


def _control_obj(src: str, recv: float, f: lc.ControlFrame) -> Dict[str, Any]:
    """One control frame as a JSON object."""
    return {
        "type": "control",
        "source": src,
        "recv": recv,
        "cmd_id": f.cmd_id,
        "cmd": lc.CMD_NAMES.get(f.cmd_id, "unknown"),
        "ack": f.is_ack,
        "seq": f.seq,
        "data": f.data.hex(),
    }


def _packet_obj(src: str, recv: float, p: Any, no_points: bool) -> Dict[str, Any]:
    """One decoded data packet (:class:`~drivers.livox.PointPacket` or ImuPacket) as a JSON object."""
    h = p.header
    o: Dict[str, Any] = {
        "type": "imu" if isinstance(p, codec.ImuPacket) else "points",
        "source": src,
        "recv": recv,
        "data_type": h.data_type,
        "udp_cnt": h.udp_cnt,
        "timestamp_ns": h.timestamp,
        "time_type": h.time_type,
        "dot_num": h.dot_num,
    }
    if isinstance(p, codec.ImuPacket):
        o["gyro"] = [round(v, 7) for v in p.gyro]
        o["accel"] = [round(v, 6) for v in p.accel]
    else:
        o["time_interval_us"] = h.time_interval / 10.0
        o["points_valid"] = int(p.xyz.shape[0])
        o["points_zero"] = p.zero
        if not no_points:
            o["xyz_refl_tag"] = _points_json(p.xyz, p.reflectivity, p.tag)
    return o


def _summary(
    n_out: int, controls: int, rejected: Dict[str, int], decoders: Dict[str, codec.LivoxDecoder], stats: Dict[str, Any]
) -> Dict[str, Any]:
    """The stderr summary: objects written, control frames, rejections, per-stream counters, input stats."""
    summary: Dict[str, Any] = {"output_objects": n_out, "control_frames": controls, "rejected": rejected}
    for ip, dec in decoders.items():
        summary.setdefault("streams", {})[ip or "raw"] = {k: v for k, v in dec.counters().items() if v}
    if "pcap" in stats:
        summary["pcap"] = stats["pcap"].as_dict()
    if "raw_skipped_bytes" in stats:
        summary["raw_skipped_bytes"] = stats["raw_skipped_bytes"]
    return summary


def decode(args: argparse.Namespace) -> int:
    """``scout decode livox FILE``: JSON per packet (or per frame); a rejection summary on stderr."""
    stats: Dict[str, Any] = {}
    decoders: Dict[str, codec.LivoxDecoder] = {}
    rejected: Dict[str, int] = {}
    controls = 0
    n_out = 0
    want = args.device_ip
    out = sys.stdout

    def emit(obj: Dict[str, Any]) -> None:
        nonlocal n_out
        out.write(json.dumps(obj, allow_nan=False) + "\n")
        n_out += 1

    try:
        for recv, src, payload in _iter_input(args.input, stats):
            ip = src.rsplit(":", 1)[0] if src else ""
            if want and ip != want:
                rejected["other_source"] = rejected.get("other_source", 0) + 1
                continue
            if payload[:1] == b"\xaa":
                try:
                    f = lc.parse_frame(payload)
                except lc.ControlError as e:
                    rejected[f"control_{e.reason}"] = rejected.get(f"control_{e.reason}", 0) + 1
                    continue
                controls += 1
                if not args.frames:
                    emit(_control_obj(src, recv, f))
                continue
            if args.frames:
                dec = decoders.get(ip)
                if dec is None:
                    dec = decoders[ip] = codec.LivoxDecoder(ip or "livox", frame_period=args.frame_period)
                for m in dec.feed(payload, recv):
                    if isinstance(m, PointCloud):
                        emit(_frame_obj(src, m, args.no_points))
                continue
            try:
                p = codec.decode_packet(payload)
            except codec.PacketError as e:
                rejected[e.reason] = rejected.get(e.reason, 0) + 1
                continue
            emit(_packet_obj(src, recv, p, args.no_points))
        for ip, dec in decoders.items():
            for m in dec.flush():
                if isinstance(m, PointCloud):
                    emit(_frame_obj(ip, m, args.no_points))
    except OSError as e:
        print(f"scout decode livox: {e}", file=sys.stderr)
        return 1
    except pcap.PcapError as e:  # a damaged capture: a clean message, not a traceback
        print(f"scout decode livox: {args.input}: {e}", file=sys.stderr)
        return 1
    print("livox: " + json.dumps(_summary(n_out, controls, rejected, decoders, stats)), file=sys.stderr)
    return 0


# -- benchmark ----------------------------------------------------------------------------------------


def bench_decode() -> Dict[str, Any]:
    """Decode throughput on one core (codec only, synthetic line-rate traffic), per data type."""
    out: Dict[str, Any] = {}
    for dt in (1, 2, 3):
        r = codec.bench(packets=10_000, data_type=dt, repeats=5)
        out[f"type{dt}"] = {
            "packets_per_s": r["point_packets_per_s"],
            "points_per_s": r["points_per_s"],
            "line_rate_multiple": r["line_rate_multiple"],
        }
    out["line_rate_points_per_s"] = codec.LINE_RATE_POINTS
    out["line_rate_multiple"] = min(v["line_rate_multiple"] for k, v in out.items() if k.startswith("type"))
    out["target"] = ">= 10x"
    return out
