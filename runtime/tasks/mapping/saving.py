"""Saving and discarding a mapping session's folder (the map worker's file jobs and session.json).

Times: session.json's ``monotonic_at_start`` and ``duration_s`` come from the App's clock (the one
clock of the tasks, so a replay records the recording's times); the wall-clock dates (``started``,
``last_save.at``, the folder name) are for people only; a save's own duration is measured with
``time.perf_counter`` (it is the cost of the write, not a time of the data).
"""

from __future__ import annotations

import asyncio
import datetime as _dt
import logging
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Dict, Optional

import msgspec
import numpy as np

from algos.grid import OccupancyGrid
from drivers.formats import atomic
from drivers.formats.foxglove_schemas import SessionExtras
from drivers.formats.tum import encode_tum
from runtime import mapsave
from runtime.control import CommandError
from runtime.tasks.mapping.slam import ODOMETRY_TUM, SlamSnapshot

if TYPE_CHECKING:  # pragma: no cover
    from runtime.tasks.mapping.session import MappingSession

log = logging.getLogger("scout.mapping")


def now_iso() -> str:
    """The wall-clock date and time, for people (session.json, status): never used to measure."""
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")


def save_job(
    folder: Path,
    grid: OccupancyGrid,
    traj: np.ndarray,
    meta: Dict[str, Any],
    occ: float,
    free: float,
    png: bool,
    level: int,
    mcap_max_bytes: int = 0,
    mcap_extras: Optional[SessionExtras] = None,
    odometry: Optional[np.ndarray] = None,
) -> mapsave.SaveResult:
    """The worker's part of a save (the whole folder, atomically); ``odometry`` (the odometry's
    trajectory when ``traj`` is the SLAM back end's) joins the commit as odometry.tum."""
    extra = {ODOMETRY_TUM: encode_tum(odometry)} if odometry is not None else None
    return mapsave.save_session(folder, grid, traj, meta, occupied_thresh=occ, free_thresh=free, png=png, png_level=level,
                                mcap_max_bytes=mcap_max_bytes, mcap_extras=mcap_extras, extra_files=extra)


async def slam_snapshot(m: "MappingSession", traj: np.ndarray) -> Optional[SlamSnapshot]:
    """The back end's optimised trajectory and rebuilt grid for a save (on its worker, after every
    scan it was given); None without a back end, or when it failed (said in status and the log:
    the save then writes the odometry's trajectory and the live map)."""
    if m.slam is None:
        return None
    cfg = m.cfg
    try:
        return await asyncio.wrap_future(m.slam.call(lambda b: b.snapshot(traj, cfg)))
    except Exception as e:  # noqa: BLE001 - a failed solve must not lose the session's save
        m.counters["slam_failures"] += 1
        m.last_error = f"slam: {type(e).__name__}: {e}"
        log.error("the SLAM back end could not give the optimised trajectory (%s: %s); saving the odometry's",
                  type(e).__name__, e)
        return None


def remove_session(maps_dir: Path, folder: Path) -> bool:
    """Delete a discarded session folder and repoint ``latest`` at the newest remaining one."""
    removed = False
    if folder.is_dir() and folder.parent.resolve() == maps_dir.resolve():
        shutil.rmtree(folder, ignore_errors=True)
        removed = not folder.exists()
    link = maps_dir / atomic.LATEST
    try:
        target = link.resolve() if link.is_symlink() else None
        if target is None or not target.exists():
            rest = atomic.session_folders(maps_dir)
            atomic.point_latest(maps_dir, rest[-1] if rest else None)
    except (OSError, atomic.MapSaveError) as e:
        log.warning("could not repoint %s: %s", link, e)
    return removed


def session_meta(m: "MappingSession", why: str) -> Dict[str, Any]:
    """session.json's content (besides what :func:`runtime.mapsave.save_session` adds)."""
    app = m.app
    return {
        "session": m.session_name,
        "saved_because": why,
        "started": m.started_wall.isoformat(timespec="seconds") if m.started_wall else None,
        "duration_s": round(m.end_time() - m.started_mono, 3) if m.started_mono else None,
        "monotonic_at_start": m.started_mono,
        "versions": mapsave.versions(),
        "counters": dict(m.counters),
        "grid": {
            "resolution": m.cfg.resolution,
            "tiles": len(m.grid.tiles),
            "memory_bytes": m.grid.memory_bytes(),
            "gated_by_rotation": m.builder.gate.skipped,
        },
        "timings": {"tasks": app.supervisor.snapshot(), "loop_stall_ms": app.stall.lags.summary(1e3)},
        "config": msgspec.to_builtins(app.cfg, enc_hook=str),
        "config_path": app.cfg.source,
    }


async def save(m: "MappingSession", why: str) -> Dict[str, Any]:
    """Save the session folder on the worker; returns a summary or raises CommandError."""
    async with m.save_lock:
        folder = m.folder
        if folder is None:
            raise CommandError("no mapping session to save")
        m.saving += 1
        m.event("saving", str(folder))
        meta = session_meta(m, why)
        traj = m.trajectory.array()
        s = m.cfg
        t0 = time.perf_counter()
        grid, odometry = m.grid, None
        try:
            snap = await slam_snapshot(m, traj)
            if snap is not None:
                odometry, traj = traj, snap.trajectory
                grid = snap.grid if snap.grid is not None else grid
                meta["slam"] = dict(snap.status, map_rebuilt=snap.grid is not None, worker=m.slam.status()["worker"],
                                    snapshot_s=round(time.perf_counter() - t0, 4))
            res = await m.in_worker(
                save_job, folder, grid, traj, meta, s.occupied_thresh, s.free_thresh, s.save_png, s.png_compression,
                s.mcap_max_bytes if s.mcap else 0, m.mcap_extras() if s.mcap else None, odometry,
            )
        except atomic.MapSaveError as e:
            m.counters["save_failures"] += 1
            m.last_error = f"save failed: {e.reason}"
            m.last_save = {"ok": False, "why": why, "error": e.reason, "path": e.path, "at": now_iso()}
            log.error("saving session %s failed: %s (%s); the previous files are kept", m.session_name, e.reason, e.path)
            m.saving -= 1
            m.event("save_failed", str(folder), e.reason)
            raise CommandError(f"save failed: {e.reason} ({e.path})") from None
        except BaseException:
            m.saving -= 1
            raise
        m.saving -= 1
        dt = time.perf_counter() - t0
        m.counters["saves"] += 1
        m.last_save = {
            "ok": True,
            "why": why,
            "path": str(folder),
            "at": now_iso(),
            "duration_s": round(dt, 3),
            "width": res.width,
            "height": res.height,
            "timings_s": {k: round(v, 4) for k, v in res.timings.items()},
        }
        if m.last_error.startswith("save failed"):
            m.last_error = ""
        log.info("saved session %s (%s, %d x %d cells, %.2f s) to %s", m.session_name, why, res.width, res.height, dt, folder)
        m.event("saved", str(folder))
        out = m.status()
        out.update({"path": str(folder), "files": sorted(res.files), "save_s": round(dt, 3)})
        return out
