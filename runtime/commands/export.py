"""``scout export SESSION --mcap``: write ``session.mcap`` for a session folder saved before sessions
had one (or with ``[mapping] mcap = false``), from its map.pgm, map.yaml and trajectory.tum.

The file is the one a save writes (:func:`drivers.formats.foxglove_schemas.session_mcap`): the map as
``foxglove.Grid``, the path as ``foxglove.PosesInFrame``, frames as ``foxglove.FrameTransform``. It
is written atomically; an existing session.mcap is replaced only with ``--force``.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import Tuple

import numpy as np

from drivers.formats import atomic
from drivers.formats.foxglove_schemas import SESSION_MCAP, session_mcap
from runtime.commands.common import int_range
from runtime.settings.mapping import MappingSettings

NAME = "export"
HELP = "write other formats for a saved session folder (--mcap: session.mcap for Foxglove)"
DESCRIPTION = __doc__.split("\n\n", 1)[1].strip() if __doc__ else HELP


def register(p: argparse.ArgumentParser) -> None:
    p.add_argument("session", metavar="SESSION", help="a session folder (map.pgm, map.yaml, trajectory.tum)")
    p.add_argument("--mcap", action="store_true", help="write SESSION/session.mcap")
    p.add_argument("--force", action="store_true", help="replace an existing session.mcap")
    p.add_argument("--max-bytes", type=int_range(65536, 1 << 40), default=MappingSettings().mcap_max_bytes, metavar="N",
                   help="size bound of the file (default: [mapping] mcap_max_bytes)")
    p.set_defaults(func=main)


def read_pgm(path: Path) -> np.ndarray:
    """A binary (P5) 8-bit PGM, comments allowed in the header."""
    data = path.read_bytes()
    tokens = []
    pos = 0
    while len(tokens) < 4:
        m = re.compile(rb"\s*(#[^\n]*\n|\S+)").match(data, pos)
        if m is None:
            raise ValueError(f"{path}: not a PGM")
        pos = m.end()
        if not m.group(1).startswith(b"#"):
            tokens.append(m.group(1))
    if tokens[0] != b"P5" or int(tokens[3]) > 255:
        raise ValueError(f"{path}: only 8-bit binary PGM (P5) is supported")
    w, h = int(tokens[1]), int(tokens[2])
    pos += 1  # the single whitespace after maxval
    img = np.frombuffer(data, dtype=np.uint8, count=w * h, offset=pos)
    return img.reshape(h, w)


def read_map_yaml(path: Path) -> Tuple[float, Tuple[float, float]]:
    """(resolution, (origin x, origin y)) of a Nav2 map.yaml (the flat keys Scout writes)."""
    res = None
    origin = None
    for line in path.read_text().splitlines():
        k, _, v = line.partition(":")
        if k.strip() == "resolution":
            res = float(v)
        elif k.strip() == "origin":
            vals = [float(x) for x in v.strip().strip("[]").split(",")]
            origin = (vals[0], vals[1])
    if res is None or origin is None:
        raise ValueError(f"{path}: no resolution/origin")
    return res, origin


def read_tum(path: Path) -> np.ndarray:
    """trajectory.tum -> (N, 4) [stamp, x, y, yaw]."""
    if not path.is_file() or path.stat().st_size == 0:
        return np.zeros((0, 4))
    a = np.loadtxt(path, ndmin=2)
    qx, qy, qz, qw = a[:, 4], a[:, 5], a[:, 6], a[:, 7]
    yaw = np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
    return np.column_stack([a[:, 0], a[:, 1], a[:, 2], yaw])


def main(args: argparse.Namespace) -> int:
    d = Path(args.session)
    if not args.mcap:
        print("scout export: name a format (--mcap)", file=sys.stderr)
        return 2
    out = d / SESSION_MCAP
    if out.exists() and not args.force:
        print(f"scout export: {out} exists (--force replaces it)", file=sys.stderr)
        return 1
    try:
        pgm = read_pgm(d / "map.pgm")
        res, origin = read_map_yaml(d / "map.yaml")
        traj = read_tum(d / "trajectory.tum")
    except (OSError, ValueError) as e:
        print(f"scout export: {d}: {e}", file=sys.stderr)
        return 1
    data = session_mcap(pgm, origin, res, traj, args.max_bytes)
    if data is None:
        print(f"scout export: the map alone is over {args.max_bytes} bytes; raise --max-bytes", file=sys.stderr)
        return 1
    try:
        atomic.atomic_write(out, data)
    except (OSError, atomic.MapSaveError) as e:
        print(f"scout export: cannot write {out}: {e}", file=sys.stderr)
        return 1
    print(f"scout export: {out} ({len(data)} bytes, {traj.shape[0]} poses, map {pgm.shape[1]}x{pgm.shape[0]} "
          f"at {res:g} m)", file=sys.stderr)
    print(out)
    return 0
