"""``scout replay INPUT [--config PATH] [--out DIR] [--realtime]``: the 2D pipeline offline over a log.

The pipeline is the one the odometry task runs live (:class:`runtime.pipeline2d.Pipeline2D`); only
the source of scans differs. Input formats are pluggable: each is an :class:`InputFormat` with a
``sniff(path)`` test and an ``open(path, cfg)`` that yields :class:`~drivers.formats.carmen_replay.ReplayItem` -like
items (``scan``, ``odom_pose``). CARMEN logs (``.clf``/``.log``, plain or compressed) are built in.
Scout recordings and pcaps do not go through an InputFormat: they replay through the live App
(:mod:`runtime.replay_live`, the recorded devices' own codecs), chosen by content or ``--format``.

Without ``--config`` the built-in defaults are used (not the service's /etc/scout/scout.toml): those
defaults are the tuned ones, so ``scout replay LOG --out DIR`` reproduces the published numbers.

Each run writes a folder ``DIR/<input name>-<local time>/`` with ``trajectory.tum`` (one pose per
laser record, stamped with its ipc_timestamp, 6 decimals, in file order: a log whose stamps step back
gives a TUM file that is not time-sorted, on purpose, since sorting would put a pose next to
neighbours it was not estimated from; ``scout eval`` associates by nearest stamp and does not need
the order) and ``session.json`` (input, config
snapshot, versions, counters, per-stage timings, speed). Both are written atomically.
"""

from __future__ import annotations

# Scout modules are imported inside the functions that use them, on purpose: `scout` imports every
# command and bench module to build its parser, and `scout status` must not pay for numpy, scipy and
# the App (docs/architecture.md, "Where a line belongs").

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
from drivers.formats import atomic as atomic_mod
from runtime import bagsource
from runtime import config as config_mod
from runtime.commands.common import Progress
from runtime.extras import MissingExtra
from runtime.replay_inputs import FORMATS, LIVE_FORMATS, BagSource, detect
from runtime.settings.sections import ScoutConfig

NAME = "replay"
HELP = "replay a recording (Scout .scoutrec, pcap, CARMEN log) through the pipeline; write trajectory.tum, map, session.json"
DESCRIPTION = (
    "Replay a recording through the same deskew + scan-matching pipeline the service runs, as fast as "
    "the CPU allows (or paced by the log's clock with --realtime). INPUT: a Scout recording (scout "
    "record; replayed through the recorded devices' own codecs with the recorded config unless --config "
    "is given), a pcap/pcapng of sensor UDP traffic (needs --config for the devices), or a CARMEN log "
    "(.clf/.log, plain, .bz2 or .gz; FLASER, ROBOTLASER1, ODOM, PARAM; without --config the built-in "
    "defaults are used), or a ROS bag (LaserScan + Odometry through the same pipeline; PointCloud2, Livox "
    "CustomMsg and Imu onto the cloud/imu.livox topics; extra scout[ros]). Writes DIR/<name>-<time>/ with trajectory.tum, session.json (and the map "
    "files when mapping is enabled) and prints that folder."
)


def register(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", metavar="INPUT", help="recording to replay: a Scout recording (scout record), a pcap of sensor UDP, a CARMEN .clf/.log (plain, .bz2, .gz), or a ROS bag (.bag, .db3, .mcap, a ROS 2 bag folder; needs scout[ros])")
    p.add_argument("--config", metavar="PATH", default=None, help="config file (default: the built-in defaults)")
    p.add_argument("--out", metavar="DIR", default="replays", help="folder for the per-run output folder (default: ./replays)")
    p.add_argument("--realtime", action="store_true", help="pace the replay by the log's timestamps")
    p.add_argument(
        "--format",
        default="auto",
        choices=["auto", *LIVE_FORMATS, *(f.name for f in FORMATS)],
        help="input format (default: detect from the content): scoutrec = a Scout recording, pcap = a "
        "pcap/pcapng capture, " + ", ".join(f"{f.name} = {f.description}" for f in FORMATS),
    )
    p.add_argument("--topics", default=None, metavar="T1,T2",
                   help="ROS bag topics to replay (comma-separated; default: [rosbag] topics, else chosen by type)")
    p.add_argument("--progress", choices=["auto", "always", "never"], default="auto",
                   help="progress: auto = a bar on a terminal, else a line on stderr every few seconds")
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
    for ext in (".bz2", ".gz", ".clf", ".log", ".txt", ".bag", ".db3", ".mcap"):
        if name.endswith(ext):
            name = name[: -len(ext)]
    return name or "replay"


def replay(
    source: Iterable[Any],
    cfg: ScoutConfig,
    realtime: bool = False,
    progress: Optional[Progress] = None,
    hooks: Optional[List[Callable[..., None]]] = None,
    pipeline: Optional[Any] = None,
) -> Dict[str, Any]:
    """Run the pipeline over ``source``; returns the trajectory (``stamps``, ``poses``) and stats.
    ``pipeline``: the :class:`runtime.pipeline2d.Pipeline2D` to run (default a new one from ``cfg``),
    for a hook that talks back to its odometry."""
    from runtime.pipeline2d import Pipeline2D

    pipe = pipeline if pipeline is not None else Pipeline2D(cfg.odometry, cfg.deskew)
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
        if progress is not None and len(stamps) % 5 == 0:
            progress.update(frac() if callable(frac) else None, len(stamps), _detail(stamps, t_start))
    elapsed = time.perf_counter() - t_start
    st = np.array(stamps, dtype=np.float64)
    P = np.array(poses, dtype=np.float64).reshape(-1, 3)
    duration = float(st[-1] - st[0]) if st.size > 1 else 0.0
    if progress is not None:
        progress.update(1.0, len(stamps), _detail(stamps, t_start), force=True, done=True)
        progress.close()
    return {
        "stamps": st,
        "poses": P,
        "pipeline": pipe,
        "elapsed_s": elapsed,
        "parse_s": parse_s,
        "log_duration_s": duration,
    }


def _detail(stamps: List[float], t_start: float) -> str:
    el = time.perf_counter() - t_start
    span = stamps[-1] - stamps[0] if stamps else 0.0
    return f"{len(stamps)} scans, {span:.1f} s of log, x{span / el if el > 0 else 0.0:.1f}"


def main(args: argparse.Namespace) -> int:
    """Pick the path by the input (a PCD folder, a recording or pcap, a 2D log or bag), run it, write
    the run folder; the exit status says whether it worked."""
    path = Path(args.input)
    if path.is_dir() and bagsource.sniff(path) != "dir":  # a ROS 2 bag folder has metadata.yaml
        return _replay_scan_folder(args, path)
    if not (path.is_file() or bagsource.sniff(path) == "dir"):
        print(f"scout replay: {path}: no such file", file=sys.stderr)
        return 1
    live = _replay_live_input(args, path) if path.is_file() else None
    if live is not None:
        return live
    cfg = _load_cfg(args.config)
    if getattr(args, "topics", None):
        cfg = msgspec.structs.replace(cfg, rosbag=msgspec.structs.replace(
            cfg.rosbag, topics=[t.strip() for t in args.topics.split(",") if t.strip()]))
    opened = _open_source(args, path, cfg)
    if isinstance(opened, int):
        return opened
    fmt, source = opened
    if isinstance(source, BagSource) and source.bag.mode != "2d":
        return _replay_bag_live(args, path, source.bag, cfg)
    return _replay_2d(args, path, cfg, fmt, source)


def _open_source(args: argparse.Namespace, path: Path, cfg: ScoutConfig) -> Any:
    """``(format, source)`` for a 2D input, or the exit status with the reason said on stderr."""
    fmt = detect(path, args.format)
    if fmt is None:
        known = "; ".join(f"{f.name}: {f.description}" for f in FORMATS)
        print(f"scout replay: {path}: not a recording format Scout can replay (known: {known})", file=sys.stderr)
        return 2
    try:
        return fmt, fmt.open(path, cfg)
    except MissingExtra as e:
        print(f"scout replay: {e}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as e:
        print(f"scout replay: {path}: {e}", file=sys.stderr)
        return 1
    except Exception as e:  # noqa: BLE001 - rosbags' reader errors (not a bag, bad index) have no common base
        print(f"scout replay: {path}: cannot read: {type(e).__name__}: {e}", file=sys.stderr)
        return 1


def _replay_2d(args: argparse.Namespace, path: Path, cfg: ScoutConfig, fmt: Any, source: Any) -> int:
    """Scans (+ prior) through the 2D pipeline, the mapper and the back end when configured."""
    from runtime.pipeline2d import Pipeline2D

    pipe = Pipeline2D(cfg.odometry, cfg.deskew)  # (built here: the back end's hook feeds its odometry)
    mapper = None
    if cfg.mapping.enabled:
        from runtime.tasks.mapping.builder import OfflineMapper

        mapper = OfflineMapper(cfg.mapping)
    backend = None
    if cfg.slam.enabled:
        from runtime.tasks.mapping.slam import SlamBackend

        # Offline no solve stalls anything, and a time bound would make the result depend on the
        # machine's load: replays solve without [slam] optimize_max_seconds (the live worker's bound).
        backend = SlamBackend(msgspec.structs.replace(cfg.slam, optimize_max_seconds=0.0), cfg.odometry)
    map_time = [0.0]

    def map_hook(reg: Any) -> None:
        t = time.perf_counter()
        # once the graph has a loop, _finish_slam rebuilds the grid from its nodes: no need to grow it
        mapper.add(reg, integrate_grid=backend is None or not backend.closer.graph.loop_count())  # type: ignore[union-attr]
        map_time[0] += time.perf_counter() - t

    hooks: List[Callable[..., None]] = [map_hook] if mapper is not None else []
    if backend is not None:
        def slam_hook(reg: Any) -> None:
            # [slam] feed_odometry: the graph's map->odom to the odometry after each solve, as live
            # (there through the loop, before the odometry's next scan; here before the next scan too)
            if backend.add(reg):
                backend.feed(pipe.odometry)

        hooks.append(slam_hook)
    try:
        res = replay(source, cfg, realtime=args.realtime, progress=Progress.for_stream(args.progress, "scout replay"),
                     hooks=hooks, pipeline=pipe)
    except (OSError, EOFError) as e:  # unreadable / truncated compressed stream
        print(f"scout replay: {path}: read error: {e}", file=sys.stderr)
        return 1
    if res["stamps"].size == 0:
        print(f"scout replay: {path}: no laser records found", file=sys.stderr)
        return 1
    res["map_integrate_s"] = map_time[0]
    return _write_run(args, path, cfg, fmt, source, res, mapper, backend)


def _write_run(args: argparse.Namespace, path: Path, cfg: ScoutConfig, fmt: Any, source: Any,
               res: Dict[str, Any], mapper: Any, backend: Any) -> int:
    """The run folder: trajectory.tum (+ odometry.tum with the back end), the map files and
    session.json in one atomic commit; then the summary lines and the folder on stdout."""
    from drivers.formats import atomic, tum
    from runtime import mapsave
    from runtime.tasks.mapping.slam import ODOMETRY_TUM

    st, P = res["stamps"], res["poses"]
    info = source.info() if hasattr(source, "info") else {}
    frame = cfg.odometry.carmen.trajectory_frame
    off = getattr(source, "laser_offset", None)
    slam_info = _finish_slam(backend, mapper, cfg) if backend is not None else None
    odo_traj = np.column_stack([st, _in_frame(P, frame, off)])
    traj = odo_traj if backend is None else np.column_stack([st, _in_frame(backend.trajectory(), frame, off)])
    t_write = time.perf_counter()
    try:
        folder = run_folder(Path(args.out), _input_name(path))
        if backend is not None:
            atomic.atomic_write(folder / ODOMETRY_TUM, tum.encode_tum(odo_traj))
        if mapper is None:
            atomic.atomic_write(folder / "trajectory.tum", tum.encode_tum(traj))
    except (OSError, atomic.MapSaveError) as e:
        print(f"scout replay: cannot write the output: {e}", file=sys.stderr)
        return 1
    session = _session_doc(args, path, cfg, fmt, info, res, slam_info)
    session["timings"]["write_s"] = round(time.perf_counter() - t_write, 4)
    try:
        if mapper is not None:
            # One atomic commit of the whole folder: map.pgm/.yaml/.png, trajectory.tum, session.json.
            t_map = time.perf_counter()
            session["timings"]["map_integrate_s"] = round(res["map_integrate_s"], 4)
            mapsave.save_session(
                folder, mapper.grid, traj, _finite(session),
                occupied_thresh=cfg.mapping.occupied_thresh, free_thresh=cfg.mapping.free_thresh,
                png=cfg.mapping.save_png, png_level=cfg.mapping.png_compression,
                mcap_max_bytes=cfg.mapping.mcap_max_bytes if cfg.mapping.mcap else 0, mcap_extras=mapper.extras(),
            )
            session["timings"]["map_save_s"] = round(time.perf_counter() - t_map, 4)
        else:
            atomic.atomic_write(folder / "session.json", (json.dumps(_finite(session), indent=2) + "\n").encode())
    except (OSError, atomic.MapSaveError) as e:
        print(f"scout replay: cannot write the session files: {e}", file=sys.stderr)
        return 1
    _print_summary(res, info, slam_info)
    print(folder)
    return 0


def _session_doc(args: argparse.Namespace, path: Path, cfg: ScoutConfig, fmt: Any, info: Dict[str, Any],
                 res: Dict[str, Any], slam_info: Optional[Dict[str, Any]]) -> Dict[str, Any]:
    """session.json of a 2D replay (the map saver adds the map's own section)."""
    from runtime import mapsave

    pipe, elapsed, duration = res["pipeline"], res["elapsed_s"], res["log_duration_s"]
    return {
        "input": str(path.resolve()),
        "format": fmt.name,
        "input_info": info,
        "trajectory_frame": cfg.odometry.carmen.trajectory_frame,
        "poses": int(res["stamps"].size),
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
        "slam": slam_info,
        "config": msgspec.to_builtins(cfg),
        "versions": mapsave.versions(),
        "created": _dt.datetime.now().isoformat(timespec="seconds"),
    }


def _print_summary(res: Dict[str, Any], info: Dict[str, Any], slam_info: Optional[Dict[str, Any]]) -> None:
    st, elapsed, duration = res["stamps"], res["elapsed_s"], res["log_duration_s"]
    od = res["pipeline"].odometry.counters
    print(
        f"scout replay: {st.size} poses over {duration:.1f} s of log in {elapsed:.2f} s "
        f"(x{duration / elapsed if elapsed > 0 else float('inf'):.1f}); matched {od.get('matched', 0)}, "
        f"failed {od.get('failed', 0)}, keyframes {od.get('keyframes', 0)}; skipped lines "
        f"{info.get('parser', {}).get('skipped_total', 0)}",
        file=sys.stderr,
    )
    if slam_info is not None:
        c = slam_info["counters"]
        print(f"scout replay: slam: {c['nodes']} nodes, loops tried {c['loops_tried']}, accepted "
              f"{c['loops_accepted']}, rejected {c['loops_rejected']}; solves {c['optimizations']} "
              f"(max {slam_info['solve_s_max']:.3f} s)", file=sys.stderr)


def _in_frame(P: np.ndarray, frame: str, off: Any) -> np.ndarray:
    """Poses of base_link, or of the laser when ``[odometry.carmen] trajectory_frame = "laser"``."""
    if frame == "laser" and off is not None:
        return se2.compose(P, np.broadcast_to(np.asarray(off, dtype=np.float64), P.shape))
    return P


def _finish_slam(backend: Any, mapper: Any, cfg: ScoutConfig) -> Dict[str, Any]:
    """The back end's final solve and, with mapping on, the grid rebuilt from the corrected nodes
    (the map follows the graph); returns its status for session.json."""
    t0 = time.perf_counter()
    backend.finish()
    out = dict(backend.status())
    out["final_solve_s"] = round(time.perf_counter() - t0, 4)
    if mapper is not None and backend.closer.graph.loop_count():
        t1 = time.perf_counter()
        mapper.grid = backend.rebuild_grid(cfg.mapping)
        out["map_rebuild_s"] = round(time.perf_counter() - t1, 4)
        out["map_rebuilt_from"] = len(backend.kept)
    return out


def _replay_scan_folder(args: argparse.Namespace, path: Path) -> int:
    """A folder of PCD scans with ``times.txt``: the 3D odometry (:mod:`runtime.pipeline3d`); writes
    cloud.pcd, trajectory.tum (3D), map.pgm/map.yaml/map.png and session.json in one commit."""
    from runtime import mapsave, pipeline3d

    cfg = _load_cfg(args.config)
    try:
        scans, _ = pipeline3d.scan_folder(path)
    except (OSError, ValueError) as e:
        print(f"scout replay: {e}", file=sys.stderr)
        return 1
    progress = Progress.for_stream(args.progress, "scout replay")
    t0 = time.perf_counter()
    try:
        pipe, _ = pipeline3d.run_folder(
            path, cfg.lio, cfg.mapping, on_frame=lambda i, f: progress.update((i + 1) / len(scans), i + 1, f"{i + 1} scans"))
    except (OSError, ValueError) as e:
        print(f"scout replay: {path}: {e}", file=sys.stderr)
        return 1
    progress.close()
    wall = time.perf_counter() - t0
    folder = run_folder(Path(args.out), path.name or "scans")
    meta = {"input": str(path), "kind": "pcd-folder", "config": msgspec.to_builtins(cfg), "versions": mapsave.versions(),
            "counters": dict(pipe.run.counters), "wall_s": round(wall, 3)}
    try:
        pipe.save(folder, meta, cfg.mapping.occupied_thresh, cfg.mapping.free_thresh)
    except atomic_mod.MapSaveError as e:
        print(f"scout replay: cannot save the session: {e}", file=sys.stderr)
        return 1
    c = pipe.run.counters
    print(f"scout replay: {c['frames']} scans, {c['keyframes']} keyframes, {len(pipe.run.cloud)} cloud points, "
          f"{pipe.cpu_median_ms():.1f} ms CPU per scan (median)", file=sys.stderr)
    print(folder)
    return 0


def _replay_live_input(args: argparse.Namespace, path: Path) -> Optional[int]:
    """Scout recordings and pcaps replay through the live App (runtime.replay_live); None otherwise."""
    from drivers.formats.pcap import is_capture
    from drivers.formats.recording import RecordingError, is_recording

    kind = "scoutrec" if is_recording(path) else "pcap" if is_capture(path) else None
    if args.format not in ("auto", *LIVE_FORMATS):
        return None  # an InputFormat was named: main() reads it (or says it cannot)
    if kind is None:
        if args.format == "auto":
            return None
        print(f"scout replay: {path}: not a {args.format} file", file=sys.stderr)
        return 2
    from runtime.replay_live import replay_file

    cfg = config_mod.load(args.config) if args.config else None
    progress = Progress.for_stream(args.progress, "scout replay")
    try:
        summary = replay_file(path, cfg, Path(args.out), realtime=args.realtime,
                              loop_kind=os.environ.get("SCOUT_LOOP", "auto"),
                              progress=lambda n: progress.update(None, n, f"{n} records replayed"))
    except (config_mod.ConfigError, RecordingError, ValueError, OSError) as e:
        msg = e.report() if isinstance(e, config_mod.ConfigError) else str(e)
        print(f"scout replay: {path}: {msg}", file=sys.stderr)
        return 1
    progress.close()
    m = summary.get("map") or {}
    rec = summary.get("recording") or {}
    if rec and not rec.get("complete", True):
        print(f"scout replay: recording ends early ({rec.get('problem')}); replayed up to there", file=sys.stderr)
    print("scout replay: " + summary_line(summary), file=sys.stderr)
    for p in summary.get("problems", []):
        print(f"scout replay: {p}", file=sys.stderr)
    saved = [p for p in (m.get("path"), (summary.get("lio") or {}).get("session")) if p]  # 2D, then the 3D task's
    if not saved:
        print("scout replay: no session was saved", file=sys.stderr)
        return 1
    print("\n".join(saved))
    return 0 if not summary.get("problems") else 1


def _replay_bag_live(args: argparse.Namespace, path: Path, bag: Any, cfg: ScoutConfig) -> int:
    """A bag of point clouds and IMU samples (no scan topic) through the live App, like a Scout
    recording: :class:`runtime.bagsource.BagInput` publishes them on ``cloud`` / ``imu.livox``, the
    topics of the Livox device, for the tasks that consume them (cloud-to-scan; 3D odometry)."""
    import tempfile

    from runtime import loop as loopmod
    from runtime.replay_live import prepare_config, replay_through_app

    if not bag.mode:
        print(f"scout replay: {path}: no topic Scout can replay (topics: {', '.join(sorted(bag.by_topic))})", file=sys.stderr)
        return 1
    progress = Progress.for_stream(args.progress, "scout replay")
    with tempfile.TemporaryDirectory(prefix="scout-replay-") as tmp:
        run_cfg = prepare_config(cfg, Path(args.out), Path(tmp))
        Path(args.out).mkdir(parents=True, exist_ok=True)
        summary = loopmod.run(replay_through_app(
            run_cfg, bag.records(), args.realtime, lambda n: progress.update(bag.fraction(), n, f"{n} messages"),
            extra_feeders={bagsource.DEVICE: lambda app: bag.feeder(app.bus.publish)}),
            os.environ.get("SCOUT_LOOP", "auto"))
    progress.close()
    info = bag.info()
    c = info["counters"]
    print(f"scout replay: {summary.get('records', 0)} messages replayed; {c['clouds']} clouds ({c['points']} points), "
          f"{c['imu']} IMU samples, decode errors {c['decode_errors']}", file=sys.stderr)
    for p in summary.get("problems", []):
        print(f"scout replay: {p}", file=sys.stderr)
    m = summary.get("map") or {}
    folder = Path(m["path"]) if m.get("path") else run_folder(Path(args.out), _input_name(path))
    doc = {"input": str(path.resolve()), "format": "rosbag", "input_info": info, "records": summary.get("records", 0)}
    from drivers.formats import atomic

    atomic.atomic_write(folder / "rosbag.json", (json.dumps(_finite(doc), indent=2) + "\n").encode())
    print(folder)
    return 0 if not summary.get("problems") else 1


def summary_line(summary: Dict[str, Any]) -> str:
    """``N records replayed`` and then only the fields that have something to say (records of
    devices not in the config skipped, the pcap reader's counters)."""
    parts = [f"{summary.get('records', 0)} records replayed"]
    if summary.get("skipped"):
        parts.append("skipped (no such device in the config): " + ", ".join(f"{k} {v}" for k, v in summary["skipped"].items()))
    if summary.get("counters"):
        parts.append(", ".join(f"{k} {v}" for k, v in summary["counters"].items()))
    return "; ".join(parts)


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
