"""``[mapping]``: occupancy grid, mapping sessions and map saving."""

from __future__ import annotations

from typing import Annotated, List, Literal

from algos.grid import DEFAULT_MAX_CELLS, MAX_WINDOW_CELLS, window_side
from runtime.settings.base import Section, doc

#: ``1 - 205/255``: how occupied Nav2's loader finds an "unknown" pixel (205). free_thresh must stay
#: at or below it or unknown space would load as free (nav2_map_server/src/map_io.cpp).
UNKNOWN_PIXEL_OCC = 1.0 - 205.0 / 255.0
#: ``1 - 254/255``: how occupied a "free" pixel (254) loads; free_thresh must be above it.
FREE_PIXEL_OCC = 1.0 - 254.0 / 255.0


class MappingSettings(Section, frozen=True, kw_only=True):
    """``[mapping]``: occupancy grid, mapping sessions and map saving."""

    enabled: Annotated[bool, doc("run the mapper and the mapping-session task")] = True
    maps_dir: Annotated[str, doc("folder that receives one sub-folder per mapping session", min_length=1)] = (
        "/var/lib/scout/maps"
    )
    # -- the grid ----------------------------------------------------------------------------------
    resolution: Annotated[float, doc("grid cell size", "m", gt=0.005, le=1.0)] = 0.05
    p_hit: Annotated[float, doc("occupancy probability a return gives its cell (OctoMap default)", gt=0.5, lt=1.0)] = 0.7
    p_miss: Annotated[float, doc("occupancy probability a pass-through gives a cell", gt=0.0, lt=0.5)] = 0.4
    p_min: Annotated[float, doc("lower clamp of a cell's probability (keeps cells able to change)", gt=0.0, lt=0.5)] = 0.12
    p_max: Annotated[float, doc("upper clamp of a cell's probability", gt=0.5, lt=1.0)] = 0.97
    max_range: Annotated[
        float, doc("returns beyond this are not walls; rays clear free space at most this far", "m", gt=0.1, le=100.0)
    ] = 30.0
    no_return_range: Annotated[
        float,
        doc(
            "beams without a return (+inf or >= the sensor's range_max) clear this far, at most range_max; "
            "NaN beams (not measured, e.g. a blind window) never clear; 0 = not at all",
            "m",
            ge=0,
        ),
    ] = 5.0
    tile_size: Annotated[int, doc("cells per side of a storage tile", "cells", ge=16, le=512)] = 64
    decay_time: Annotated[
        float, doc("time constant of every cell's fading back to unknown (rover); 0 = never", "s", ge=0)
    ] = 0.0
    max_map_cells: Annotated[
        int,
        doc(
            "largest map (bounding box of observed cells, width x height); a scan placed so far away that the "
            "map would grow beyond it is not integrated (counted as rejected_extent, logged): a save needs about "
            "6 bytes per cell of the box, so a wild pose must not cost hundreds of MB; 16 M = 200 m x 200 m at "
            "0.05 m; 0 = unbounded",
            "cells",
            ge=0,
        ),
    ] = DEFAULT_MAX_CELLS
    gate_rotation_rate: Annotated[
        float, doc("skip scans while the angular rate exceeds this (rotation spikes); 0 = off", "rad/s", ge=0)
    ] = 0.0
    # -- inputs ------------------------------------------------------------------------------------
    scan_topic: Annotated[
        str, doc("registered scans to map (RegisteredScan: deskewed scan + pose, from the odometry task)", min_length=1)
    ] = "scan.registered"
    imu_topic: Annotated[str, doc("IMU samples for the rotation gate (gyro norm); empty = odometry rate only")] = (
        "imu.corrected"
    )
    min_travel: Annotated[
        float, doc("integrate a scan only after this much travel since the last one (0 = every scan)", "m", ge=0)
    ] = 0.0
    min_turn: Annotated[float, doc("or after this much rotation (with min_travel > 0)", "rad", ge=0)] = 0.0
    # -- sessions ----------------------------------------------------------------------------------
    autostart: Annotated[bool, doc("start a mapping session when the service starts (rover)")] = False
    on_start: Annotated[
        Literal["reset", "continue"],
        doc("start: reset = new map, new folder; continue = keep this run's last map and its folder"),
    ] = "reset"
    autosave_interval: Annotated[
        float, doc("snapshot while mapping this often, so a crash loses at most this much; 0 = off", "s", ge=0)
    ] = 30.0
    occupied_thresh: Annotated[
        float, doc("map.yaml occupied_thresh: probability above which a cell is saved occupied", gt=0.0, lt=1.0)
    ] = 0.65
    free_thresh: Annotated[
        float, doc("map.yaml free_thresh: probability below which a cell is saved free", gt=0.0, lt=1.0)
    ] = 0.196
    save_png: Annotated[bool, doc("also write map.png, a preview with the trajectory drawn")] = True
    png_compression: Annotated[int, doc("zlib level of map.png (1 fastest .. 9 smallest)", ge=1, le=9)] = 1
    mcap: Annotated[
        bool, doc("also write session.mcap (map, trajectory, frames, scans, 3D cloud, obstacles, drive commands "
                  "as Foxglove JSON messages; opens in Foxglove)")
    ] = True
    mcap_max_bytes: Annotated[
        int, doc("session.mcap size bound: past it the cloud is thinned and every k-th transform/scan/obstacle/drive "
                 "message kept; no file when the map and path alone are bigger", "bytes", ge=65536)
    ] = 67108864
    queue_depth: Annotated[
        int,
        doc(
            "registered scans buffered while a save holds the map worker (then the oldest are dropped); "
            "also the most scans handed to the worker at once",
            "scans",
            ge=1,
            le=4096,
        ),
    ] = 64

    def check(self) -> List[str]:
        problems = []
        if not self.p_min < self.p_miss:
            problems.append("p_min: must be below p_miss")
        if not self.p_hit < self.p_max:
            problems.append("p_max: must be above p_hit")
        if self.no_return_range > self.max_range:
            problems.append("no_return_range: must not exceed max_range")
        if not self.free_thresh < self.occupied_thresh:
            problems.append("free_thresh: must be below occupied_thresh")
        if self.free_thresh > UNKNOWN_PIXEL_OCC:
            problems.append(
                f"free_thresh: above {UNKNOWN_PIXEL_OCC:.5f} Nav2 would load unknown pixels (205) as free"
            )
        if self.free_thresh <= FREE_PIXEL_OCC:
            problems.append(f"free_thresh: at or below {FREE_PIXEL_OCC:.5f} Nav2 would not load free pixels as free")
        if self.occupied_thresh < UNKNOWN_PIXEL_OCC:
            problems.append(
                f"occupied_thresh: below {UNKNOWN_PIXEL_OCC:.5f} Nav2 would load unknown pixels (205) as occupied"
            )
        side = window_side(self.max_range, self.resolution, self.tile_size)
        if side * side > MAX_WINDOW_CELLS:
            problems.append(
                f"max_range: too long for this resolution: the grid's active window would be {side} x {side} "
                f"cells ({side * side * 4 / 2**20:.0f} MB)"
            )
        return problems
