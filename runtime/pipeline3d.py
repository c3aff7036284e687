"""The offline 3D pipeline: a folder of PCD scans (+ ``times.txt``) through ``algos.odometry3d``, and
the session files it leaves (``cloud.pcd``, ``trajectory.tum`` in 3D, ``map.pgm``/``map.yaml`` from a
height band, ``map.png``, ``session.json``), written as one atomic commit by
:func:`runtime.mapsave.save_session`.

Used by ``scout replay DIR`` (a folder of scans), ``scout bench lio3d`` and the tests. The parameters
come from ``[lio]`` (:class:`runtime.settings.lio.LioSettings`) and, for the grid, ``[mapping]``
(the same occupancy rules and Nav2 writer as the 2D maps).

The grid: for every keyframe, the map points it added whose world ``z`` is in ``[grid_z_min,
grid_z_max]`` become a planar scan from the sensor's ``(x, y)`` (range and bearing in the world
frame), integrated into an :class:`algos.grid.OccupancyGrid` so that the ray from the sensor to each
clears free space and its end is a hit, exactly as a 2D LiDAR's beams.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from algos.grid import OccupancyGrid
from algos.odometry3d import Frame3D, ImuMotion, Odometry3D, Odometry3DParams
from algos.relocalise3d import search_translation
from algos.voxelmap import VoxelCloud
from drivers.formats.atomic import TRAJECTORY
from drivers.formats.foxglove_schemas import SessionExtras
from drivers.formats.pcd import encode_pcd, load_xyz
from drivers.formats.poses3d import encode_tum3d, read_times
from runtime.mapsave import SaveResult, save_session
from runtime.settings.convert import to_params
from runtime.settings.lio import LioSettings
from runtime.tasks.mapping.builder import grid_params

CLOUD_PCD = "cloud.pcd"

#: A relocalisation's start is taken only when it scores this much better than the held pose (a
#: corridor or a flat wall scores alike along itself: the held pose, from the IMU, wins a near tie).
RECOVER_MARGIN = 1.1


def odometry_params(lio: LioSettings, **overrides: Any) -> Odometry3DParams:
    """``Odometry3DParams`` from ``[lio]`` (the one place the defaults live)."""
    return to_params(lio, Odometry3DParams, **overrides)


def scan_folder(folder: Union[str, Path]) -> Tuple[List[Path], np.ndarray]:
    """The ``*.pcd`` files of ``folder`` in name order (or of ``folder/scans``) and the times of
    ``times.txt`` beside them (one a line, same count). ValueError says what is wrong."""
    d = Path(folder)
    scans = sorted(d.glob("*.pcd")) or sorted((d / "scans").glob("*.pcd"))
    if not scans:
        raise ValueError(f"{d}: no .pcd files (nor in {d / 'scans'})")
    tf = d / "times.txt"
    if not tf.is_file():
        raise ValueError(f"{d}: no times.txt (one time per scan, scans in name order)")
    times = read_times(tf)
    if times.shape[0] != len(scans):
        raise ValueError(f"{d}: {len(scans)} scans but {times.shape[0]} times in times.txt")
    return scans, times


def band_scan(points_world: np.ndarray, sensor: np.ndarray, z_min: float, z_max: float) -> Tuple[np.ndarray, np.ndarray]:
    """``(ranges, bearings)`` in the world frame from ``sensor`` (x, y) to the points whose z is in the band."""
    p = points_world[(points_world[:, 2] >= z_min) & (points_world[:, 2] <= z_max)]
    dx, dy = p[:, 0] - sensor[0], p[:, 1] - sensor[1]
    return np.hypot(dx, dy), np.arctan2(dy, dx)


@dataclass
class Run3D:
    """What a run produced: odometry, the saved-cloud accumulator, the grid, per-frame CPU time (s)."""

    odometry: Odometry3D
    cloud: VoxelCloud
    grid: OccupancyGrid
    cpu_s: List[float] = field(default_factory=list)
    counters: Dict[str, int] = field(default_factory=dict)


class Pipeline3D:
    """One frame at a time: odometry, then (on keyframes) the cloud and the grid."""

    def __init__(self, lio: LioSettings, mapping: Any, initial: Optional[np.ndarray] = None) -> None:
        self.lio = lio
        self.mapping = mapping
        self.run = Run3D(Odometry3D(odometry_params(lio), initial), VoxelCloud(lio.cloud_voxel, lio.cloud_max_points),
                         OccupancyGrid(grid_params(mapping)))
        self.run.counters.update(frames=0, keyframes=0, empty=0, recover_tries=0, recovered=0, map_resets=0)
        #: rejected frames in a row, and the stamp of the last registered one (a stream's recovery)
        self.lost_run = 0
        self.registered_at: Optional[float] = None
        #: stamps at which a new local map was started (session.json: where the saved cloud jumps)
        self.map_resets_at: List[float] = []
        self._start_tried = False

    def feed(self, points: np.ndarray, stamp: float, intensity: Optional[np.ndarray] = None,
             imu_rotation: Optional[np.ndarray] = None, time_scaled: bool = False,
             imu_motion: Optional[ImuMotion] = None) -> Frame3D:
        """Process one frame (sensor-frame points); CPU time of the odometry step is recorded.
        ``time_scaled``, ``imu_motion``: a continuous stream's frame and the IMU's motion since the
        last (:meth:`algos.odometry3d.Odometry3D.prediction`); a stream's lost odometry recovers
        (:meth:`_recovery_start`)."""
        c0 = time.process_time()
        odo = self.run.odometry
        c = self.lio
        lost = time_scaled and 0 < c.recover_after <= self.lost_run and not odo.map.empty
        # while lost, the frame's points are prepared once, for the search and the registration
        prepared = odo.preprocess(points) if lost else None
        start = self._recovery_start(prepared[1], stamp, imu_rotation, imu_motion) if prepared is not None else None
        rejected_before = odo.rejected
        f = odo.process(points, stamp, imu_rotation, time_scaled, imu_motion, start, prepared)
        if odo.rejected > rejected_before:
            self.lost_run += 1
        else:
            if self.lost_run >= self.lio.recover_after > 0:
                self.run.counters["recovered"] += 1
            self.lost_run, self.registered_at, self._start_tried = 0, float(stamp), False
        self.run.cpu_s.append(time.process_time() - c0)
        self.run.counters["frames"] += 1
        if f.keyframe and f.frame_world.shape[0]:
            self.run.counters["keyframes"] += 1
            if not self.map_resets_at:  # (see _recovery_start)
                inten = None if intensity is None else np.asarray(intensity)[f.frame_index]
                self.run.cloud.add(f.frame_world, inten)
                r, a = band_scan(f.frame_world, f.pose[:3, 3], self.lio.grid_z_min, self.lio.grid_z_max)
                if r.size:
                    self.run.grid.integrate((float(f.pose[0, 3]), float(f.pose[1, 3]), 0.0), r, a, stamp=stamp)
        elif not f.frame_world.shape[0] and f.keyframe:
            self.run.counters["empty"] += 1
        return f

    def _recovery_start(self, source: np.ndarray, stamp: float, imu_rotation: Optional[np.ndarray],
                        imu_motion: Optional[ImuMotion]) -> Optional[np.ndarray]:
        """While lost (``recover_after`` frames rejected in a row; ``source``: the frame's registration
        points, :meth:`algos.odometry3d.Odometry3D.preprocess`): a start for the registration found by
        :func:`algos.relocalise3d.search_translation` around the held pose, within ``recover_speed`` x
        the time since the last registered frame (at most ``recover_radius``), or None (the prediction
        stands). Lost longer than ``reinit_after`` with nothing found: the local map starts anew at
        the held pose (the frame seeds it), so the odometry (``odom.lio``, the trajectory) tracks
        again, in a frame off by what it lost. The saved cloud and grid take no frame after that:
        they would show every wall twice, offset by that error (a Nav2 map with ghost walls), and
        grow with every reset (``session.json``'s ``map_resets_at`` says from when they stopped)."""
        c, odo = self.lio, self.run.odometry
        self.run.counters["recover_tries"] += 1
        held = odo.prediction(imu_rotation, stamp, imu_motion)
        lost_for = float(stamp) - self.registered_at if self.registered_at is not None else math.inf
        radius = min(c.recover_radius, c.recover_speed * lost_for + c.recover_step)
        if source.shape[0] < odo.p.min_inliers:
            return None  # too few points to find the map with, or to seed a new one
        reinit = 0 < c.reinit_after < lost_for
        if not (reinit and self._start_tried):
            found = search_translation(source, odo.map.tree(), held, radius, c.recover_step, c.recover_step)
            if found.score >= odo.p.min_inliers and found.score >= RECOVER_MARGIN * found.held_score:
                self._start_tried = True  # past reinit_after, one found start is tried before a reset
                return found.pose
        if reinit:
            self._start_tried = False
            odo.reset_map()
            self.map_resets_at.append(float(stamp))
            self.run.counters["map_resets"] += 1
        return None

    def save(self, folder: Union[str, Path], meta: Optional[Mapping[str, Any]] = None,
             occupied_thresh: float = 0.65, free_thresh: float = 0.196) -> SaveResult:
        """Write the session folder (one atomic commit)."""
        st, P = self.run.odometry.trajectory()
        planar = np.column_stack([st, P[:, 0, 3], P[:, 1, 3], np.arctan2(P[:, 1, 0], P[:, 0, 0])]) if st.size \
            else np.zeros((0, 4))
        c = self.run.cloud
        extra = {CLOUD_PCD: encode_pcd(c.points, c.intensity), TRAJECTORY: encode_tum3d(st, P)}
        info = dict(meta or {})
        info["lio"] = {"frames": self.run.counters["frames"], "keyframes": self.run.counters["keyframes"],
                       "rejected": self.run.odometry.rejected, "map_trimmed": self.run.odometry.map.trimmed,
                       **{k: self.run.counters[k] for k in ("recover_tries", "recovered", "map_resets")},
                       "map_resets_at": list(self.map_resets_at),
                       "cloud_points": len(c), "cloud_voxel_m": c.voxel, "cpu_ms_median": self.cpu_median_ms()}
        m = self.mapping  # session.mcap as in 2D ([mapping] mcap), with the voxel map as /cloud
        return save_session(folder, self.run.grid, planar, info, occupied_thresh=occupied_thresh,
                            free_thresh=free_thresh, extra_files=extra, mcap_max_bytes=m.mcap_max_bytes if m.mcap else 0,
                            mcap_extras=SessionExtras(cloud=(c.points, c.intensity)))

    def cpu_median_ms(self) -> float:
        return float(np.median(self.run.cpu_s) * 1000.0) if self.run.cpu_s else math.nan


def run_folder(folder: Union[str, Path], lio: LioSettings, mapping: Any, limit: Optional[int] = None,
               on_frame: Optional[Callable[[int, Frame3D], None]] = None) -> Tuple[Pipeline3D, np.ndarray]:
    """Run every scan of a folder (or the first ``limit``); returns the pipeline and the times used."""
    scans, times = scan_folder(folder)
    if limit is not None:
        scans, times = scans[:limit], times[:limit]
    pipe = Pipeline3D(lio, mapping)
    for i, (path, t) in enumerate(zip(scans, times)):
        xyz, inten = load_xyz(path)
        f = pipe.feed(xyz, float(t), inten)
        if on_frame is not None:
            on_frame(i, f)
    return pipe, times


def load_scans(paths: Sequence[Path]) -> List[Tuple[np.ndarray, np.ndarray]]:
    """All scans in memory (the benchmark times the odometry, not the file reads)."""
    return [load_xyz(p) for p in paths]


__all__ = ["CLOUD_PCD", "Pipeline3D", "Run3D", "band_scan", "load_scans", "odometry_params",
           "run_folder", "scan_folder"]
