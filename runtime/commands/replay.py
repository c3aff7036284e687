"""``scout replay INPUT [--config PATH] [--out DIR] [--realtime]``: the 2D pipeline offline over a log.

The pipeline is the one the odometry task runs live (:class:`runtime.pipeline2d.Pipeline2D`); only
the source of scans differs. Input formats are pluggable: each is an :class:`InputFormat` with a
``sniff(path)`` test and an ``open(path, cfg)`` that yields :class:`~runtime.carmen.ReplayItem` -like
items (``scan``, ``odom_pose``). CARMEN logs (``.clf``/``.log``, plain or compressed) are built in;
Scout captures and pcaps plug in with :func:`register_format` once their readers exist.

Without ``--config`` the built-in defaults are used (not the service's /etc/scout/scout.toml): those
defaults are the tuned ones, so ``scout replay LOG --out DIR`` reproduces the published numbers.

Each run writes a folder ``DIR/<input name>-<local time>/`` with ``trajectory.tum`` (one pose per
laser record, stamped with its ipc_timestamp, 6 decimals) and ``session.json`` (input, config
snapshot, versions, counters, per-stage timings, speed). Both are written atomically.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Optional

import msgspec
import numpy as np

from algos import se2
from runtime import config as config_mod
from runtime.settings.sections import ScoutConfig

NAME = "replay"
HELP = "replay a recording (Scout .scoutrec, pcap, CARMEN log) through the pipeline; write trajectory.tum, map, session.json"
DESCRIPTION = (
    "Replay a recording through the same deskew + scan-matching pipeline the service runs, as fast as "
    "the CPU allows (or paced by the log's clock with --realtime). INPUT: a CARMEN log (.clf/.log, "
    "plain, .bz2 or .gz; FLASER, ROBOTLASER1, ODOM, PARAM). Without --config the built-in defaults "
    "are used. Writes DIR/<name>-<time>/trajectory.tum and session.json and prints that folder."
)


class InputFormat:
    """A replayable input format. Subclass and :func:`register_format` to add one."""

    name = ""
    description = ""

    def sniff(self, path: Path) -> bool:  # pragma: no cover - interface
        raise NotImplementedError

    def open(self, path: Path, cfg: ScoutConfig) -> Any:  # pragma: no cover - interface
        """An iterable of items with ``.scan`` (LaserScan in base_link) and ``.odom_pose``, with
        ``info() -> dict`` for session.json and optionally ``fraction() -> float`` for progress."""
        raise NotImplementedError


class CarmenFormat(InputFormat):
    name = "carmen"
    description = "CARMEN log (.clf/.log; plain, .bz2, .gz)"

    def sniff(self, path: Path) -> bool:
        from runtime.carmen import sniff

        return sniff(path)

    def open(self, path: Path, cfg: ScoutConfig) -> Any:
        from runtime.carmen import CarmenReplay

        c = cfg.odometry.carmen
        src = CarmenReplay(
            path,
            flaser_step=c.flaser_step,
            offset=c.laser_offset or None,
            tolerance=c.max_range_tolerance,
            scan_time=c.scan_time,
        )
        return _CarmenSource(src)


class _CarmenSource:
    def __init__(self, src: Any) -> None:
        self.src = src

    def __iter__(self) -> Any:
        return iter(self.src)

    def fraction(self) -> float:
        return float(self.src.fraction())

    def info(self) -> Dict[str, Any]:
        s = self.src
        return {
            "laser_kind": s.laser_kind,
            "laser_offset": list(s.offset) if s.offset is not None else None,
            "laser_offset_source": s.offset_source,
            "flaser_step": s.parser.flaser_step,
            "other_lasers": dict(s.other_lasers),
            "parser": s.parser.stats.as_dict(),
            "first_stamp": s.first_stamp,
            "last_stamp": s.last_stamp,
        }

    @property
    def laser_offset(self) -> Any:
        return self.src.offset


FORMATS: List[InputFormat] = [CarmenFormat()]


def register_format(fmt: InputFormat) -> None:
    """Add an input format (tried after the ones already registered)."""
    if any(f.name == fmt.name for f in FORMATS):
        raise ValueError(f"input format {fmt.name!r} registered twice")
    FORMATS.append(fmt)


def detect(path: Path, name: Optional[str] = None) -> Optional[InputFormat]:
    """The format named ``name``, or the first whose ``sniff`` accepts the file."""
    if name and name != "auto":
        for f in FORMATS:
            if f.name == name:
                return f
        return None
    for f in FORMATS:
        try:
            if f.sniff(path):
                return f
        except OSError:
            continue
    return None


def register(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", metavar="INPUT", help="recording to replay: a Scout recording (scout record), a pcap of sensor UDP, or a CARMEN .clf/.log (plain, .bz2, .gz)")
    p.add_argument("--config", metavar="PATH", default=None, help="config file (default: the built-in defaults)")
    p.add_argument("--out", metavar="DIR", default="replays", help="folder for the per-run output folder (default: ./replays)")
    p.add_argument("--realtime", action="store_true", help="pace the replay by the log's timestamps")
    p.add_argument(
        "--format",
        default="auto",
        choices=["auto"] + [f.name for f in FORMATS],
        help="input format (default: detect from the content)",
    )
    p.add_argument("--progress", choices=["auto", "always", "never"], default="auto", help="progress bar (auto: on a terminal)")
    p.set_defaults(func=main)


def _load_cfg(path: Optional[str]) -> ScoutConfig:
    if not path:
        return ScoutConfig()
    try:
        return config_mod.load(path)
    except config_mod.ConfigError as e:
        print(e.report(), file=sys.stderr)
        raise SystemExit(1)


def run_folder(out: Path, name: str, when: Optional[_dt.datetime] = None) -> Path:
    """Create a new ``out/<name>-<local time>`` folder (``-2``, ``-3`` ... if taken)."""
    out.mkdir(parents=True, exist_ok=True)
    stamp = (when or _dt.datetime.now()).strftime("%Y-%m-%dT%H-%M-%S")
    for k in range(1, 1000):
        cand = out / (f"{name}-{stamp}" if k == 1 else f"{name}-{stamp}-{k}")
        try:
            cand.mkdir()
            return cand
        except FileExistsError:
            continue
    raise OSError(f"cannot create a run folder under {out}")  # pragma: no cover


def _input_name(path: Path) -> str:
    name = path.name
    for ext in (".bz2", ".gz", ".clf", ".log", ".txt"):
        if name.endswith(ext):
            name = name[: -len(ext)]
    return name or "replay"


class _Progress:
    """A one-line progress bar on stderr, redrawn at most 10 times a second."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self._last = 0.0

    def update(self, fraction: float, scans: int, log_s: float, speed: float, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last < 0.1:
            return
        self._last = now
        width = 30
        f = min(max(fraction, 0.0), 1.0)
        bar = "#" * int(f * width) + "-" * (width - int(f * width))
        sys.stderr.write(f"\r[{bar}] {f * 100:5.1f}%  {scans} scans  {log_s:8.1f} s of log  x{speed:6.1f}")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()


def replay(
    source: Iterable[Any],
    cfg: ScoutConfig,
    realtime: bool = False,
    progress: Optional[_Progress] = None,
    hooks: Optional[List[Callable[..., None]]] = None,
) -> Dict[str, Any]:
    """Run the pipeline over ``source``; returns the trajectory (``stamps``, ``poses``) and stats."""
    from runtime.pipeline2d import Pipeline2D

    pipe = Pipeline2D(cfg.odometry, cfg.deskew)
    for h in hooks or []:
        pipe.on_registered.append(h)
    stamps: List[float] = []
    poses: List[np.ndarray] = []
    parse_s = 0.0
    t_start = time.perf_counter()
    wall0: Optional[float] = None
    log0: Optional[float] = None
    it = iter(source)
    frac = getattr(source, "fraction", None)
    while True:
        t0 = time.perf_counter()
        try:
            item = next(it)
        except StopIteration:
            parse_s += time.perf_counter() - t0
            break
        parse_s += time.perf_counter() - t0
        scan = item.scan
        if realtime:
            if wall0 is None or log0 is None:
                wall0, log0 = time.monotonic(), scan.stamp
            else:
                wait = (scan.stamp - log0) - (time.monotonic() - wall0)
                if wait > 0:
                    time.sleep(wait)
        pe = pipe.process(scan, item.odom_pose)
        if pe is None:
            continue
        stamps.append(scan.stamp)
        poses.append(pe.pose)
        if progress is not None and len(stamps) % 20 == 0:
            el = time.perf_counter() - t_start
            span = stamps[-1] - stamps[0]
            progress.update(frac() if callable(frac) else 0.0, len(stamps), span, span / el if el > 0 else 0.0)
    elapsed = time.perf_counter() - t_start
    st = np.array(stamps, dtype=np.float64)
    P = np.array(poses, dtype=np.float64).reshape(-1, 3)
    duration = float(st[-1] - st[0]) if st.size > 1 else 0.0
    if progress is not None:
        progress.update(1.0, len(stamps), duration, duration / elapsed if elapsed > 0 else 0.0, force=True)
        progress.close()
    return {
        "stamps": st,
        "poses": P,
        "pipeline": pipe,
        "elapsed_s": elapsed,
        "parse_s": parse_s,
        "log_duration_s": duration,
    }


def main(args: argparse.Namespace) -> int:
    from runtime import mapfiles

    path = Path(args.input)
    if not path.is_file():
        print(f"scout replay: {path}: no such file", file=sys.stderr)
        return 1
    live = _replay_live_input(args, path)
    if live is not None:
        return live
    cfg = _load_cfg(args.config)
    fmt = detect(path, args.format)
    if fmt is None:
        known = "; ".join(f"{f.name}: {f.description}" for f in FORMATS)
        print(f"scout replay: {path}: not a recording format Scout can replay (known: {known})", file=sys.stderr)
        return 2
    try:
        source = fmt.open(path, cfg)
    except (OSError, ValueError) as e:
        print(f"scout replay: {path}: {e}", file=sys.stderr)
        return 1
    show = args.progress == "always" or (args.progress == "auto" and sys.stderr.isatty())
    mapper = None
    if cfg.mapping.enabled:
        from runtime.tasks.mapping.builder import OfflineMapper

        mapper = OfflineMapper(cfg.mapping)
    map_time = [0.0]

    def map_hook(reg: Any) -> None:
        t = time.perf_counter()
        mapper.add(reg)  # type: ignore[union-attr]
        map_time[0] += time.perf_counter() - t

    try:
        res = replay(source, cfg, realtime=args.realtime, progress=_Progress(show),
                     hooks=[map_hook] if mapper is not None else None)
    except (OSError, EOFError) as e:  # unreadable / truncated compressed stream
        print(f"scout replay: {path}: read error: {e}", file=sys.stderr)
        return 1
    st, P = res["stamps"], res["poses"]
    if st.size == 0:
        print(f"scout replay: {path}: no laser records found", file=sys.stderr)
        return 1
    info = source.info() if hasattr(source, "info") else {}
    frame = cfg.odometry.carmen.trajectory_frame
    out_poses = P
    off = getattr(source, "laser_offset", None)
    if frame == "laser" and off is not None:
        out_poses = se2.compose(P, np.broadcast_to(np.asarray(off, dtype=np.float64), P.shape))
    t_write = time.perf_counter()
    try:
        folder = run_folder(Path(args.out), _input_name(path))
        traj = np.column_stack([st, out_poses])
        if mapper is None:
            mapfiles.atomic_write(folder / "trajectory.tum", mapfiles.encode_tum(traj))
    except (OSError, mapfiles.MapSaveError) as e:
        print(f"scout replay: cannot write the output: {e}", file=sys.stderr)
        return 1
    pipe = res["pipeline"]
    elapsed = res["elapsed_s"]
    duration = res["log_duration_s"]
    session = {
        "input": str(path.resolve()),
        "format": fmt.name,
        "input_info": info,
        "trajectory_frame": frame,
        "poses": int(st.size),
        "log_duration_s": round(duration, 3),
        "elapsed_s": round(elapsed, 3),
        "speed_x": round(duration / elapsed, 2) if elapsed > 0 else None,
        "realtime": bool(args.realtime),
        "timings": {
            "parse_s": round(res["parse_s"], 4),
            "stages_ms": pipe.timing_summary(),
            "write_s": None,
        },
        "pipeline": pipe.status(),
        "config": msgspec.to_builtins(cfg),
        "versions": mapfiles.versions(),
        "created": _dt.datetime.now().isoformat(timespec="seconds"),
    }
    session["timings"]["write_s"] = round(time.perf_counter() - t_write, 4)
    try:
        if mapper is not None:
            # One atomic commit of the whole folder: map.pgm/.yaml/.png, trajectory.tum, session.json.
            t_map = time.perf_counter()
            session["timings"]["map_integrate_s"] = round(map_time[0], 4)
            saved = mapfiles.save_session(
                folder, mapper.grid, traj, _finite(session),
                occupied_thresh=cfg.mapping.occupied_thresh, free_thresh=cfg.mapping.free_thresh,
                png=cfg.mapping.save_png, png_level=cfg.mapping.png_compression,
            )
            session["timings"]["map_save_s"] = round(time.perf_counter() - t_map, 4)
            del saved
        else:
            mapfiles.atomic_write(folder / "session.json", (json.dumps(_finite(session), indent=2) + "\n").encode())
    except (OSError, mapfiles.MapSaveError) as e:
        print(f"scout replay: cannot write the session files: {e}", file=sys.stderr)
        return 1
    od = pipe.odometry.counters
    print(
        f"scout replay: {st.size} poses over {duration:.1f} s of log in {elapsed:.2f} s "
        f"(x{duration / elapsed if elapsed > 0 else float('inf'):.1f}); matched {od.get('matched', 0)}, "
        f"failed {od.get('failed', 0)}, keyframes {od.get('keyframes', 0)}; skipped lines "
        f"{info.get('parser', {}).get('skipped_total', 0)}",
        file=sys.stderr,
    )
    print(folder)
    return 0


def _replay_live_input(args: argparse.Namespace, path: Path) -> Optional[int]:
    """Scout recordings and pcaps replay through the live App (runtime.replay_live); None otherwise."""
    from runtime.pcap import is_capture
    from runtime.recording import RecordingError, is_recording

    if not (is_recording(path) or is_capture(path)):
        return None
    from runtime.replay_live import replay_file

    cfg = config_mod.load(args.config) if args.config else None
    try:
        summary = replay_file(path, cfg, Path(args.out), realtime=args.realtime,
                              loop_kind=os.environ.get("SCOUT_LOOP", "auto"))
    except (config_mod.ConfigError, RecordingError, ValueError, OSError) as e:
        msg = e.report() if isinstance(e, config_mod.ConfigError) else str(e)
        print(f"scout replay: {path}: {msg}", file=sys.stderr)
        return 1
    m = summary.get("map") or {}
    rec = summary.get("recording") or {}
    if rec and not rec.get("complete", True):
        print(f"scout replay: recording ends early ({rec.get('problem')}); replayed up to there", file=sys.stderr)
    print(
        f"scout replay: {summary['records']} records replayed; skipped {summary['skipped'] or 'none'}; "
        f"{summary.get('counters') or ''}",
        file=sys.stderr,
    )
    for p in summary.get("problems", []):
        print(f"scout replay: {p}", file=sys.stderr)
    if not m.get("path"):
        print("scout replay: no session was saved", file=sys.stderr)
        return 1
    print(m["path"])
    return 0 if not summary.get("problems") else 1


def _finite(x: Any) -> Any:
    """JSON without NaN/inf (strict parsers reject them): non-finite floats become null."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return _finite(x.item())
    return x
