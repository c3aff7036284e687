"""``scout export SESSION --mcap``: write ``session.mcap`` for a session folder saved before sessions
had one (or with ``[mapping] mcap = false``), from its map.pgm, map.yaml and trajectory.tum.

The file is the one a save writes (:func:`drivers.formats.foxglove_schemas.session_mcap`): the map as
``foxglove.Grid``, the path as ``foxglove.PosesInFrame``, frames as ``foxglove.FrameTransform``. It
is written atomically; an existing session.mcap is replaced only with ``--force``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from drivers.formats import atomic
from drivers.formats.foxglove_schemas import SESSION_MCAP, session_mcap
from runtime.commands.common import int_range
from runtime.commands.eval import load_tum
from runtime.settings.mapping import MappingSettings
from runtime.sim.mapcheck import read_map_yaml, read_pgm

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


def read_tum(path: Path) -> np.ndarray:
    """trajectory.tum -> (N, 4) [stamp, x, y, yaw] (empty when the file is missing or empty)."""
    if not path.is_file() or path.stat().st_size == 0:
        return np.zeros((0, 4))
    st, poses = load_tum(str(path))
    return np.column_stack([st, poses]).reshape(-1, 4)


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
