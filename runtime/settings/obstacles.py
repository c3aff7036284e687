"""``[obstacles]``: obstacle classification around the rover's footprint (issue 6).

The classifier itself is :mod:`algos.obstacles`; these are its knobs plus the task's wiring (which
scan sources count, how old a source may be, and the optional Mid-360 cloud-to-scan path).
"""

from __future__ import annotations

import math
from typing import Annotated, List

from runtime.settings.base import Section, doc


class ObstacleSettings(Section, frozen=True, kw_only=True):
    """``[obstacles]``: obstacle classification around the rover's footprint."""

    enabled: Annotated[
        bool, doc("run the classifier (it is built only when a motor link device is configured)")
    ] = True
    footprint_length: Annotated[float, doc("rover footprint length along x", "m", gt=0, le=10)] = 0.6
    footprint_width: Annotated[float, doc("rover footprint width along y", "m", gt=0, le=10)] = 0.45
    footprint_center_x: Annotated[
        float, doc("x of the footprint centre in base_link (base_link at the rear axle: > 0)", "m", ge=-5, le=5)
    ] = 0.0
    sensor_x: Annotated[
        float, doc("LiDAR x in base_link, used only for scans not already in base_link", "m", ge=-5, le=5)
    ] = 0.0
    sensor_y: Annotated[float, doc("LiDAR y in base_link (scans not in base_link only)", "m", ge=-5, le=5)] = 0.0
    sensor_yaw: Annotated[
        float, doc("LiDAR yaw in base_link (scans not in base_link only)", "rad", ge=-math.pi, le=math.pi)
    ] = 0.0
    critical_radius: Annotated[float, doc("CRITICAL within this distance beyond the footprint", "m", gt=0)] = 0.7
    moderate_radius: Annotated[float, doc("MODERATE within this distance beyond the footprint", "m", gt=0)] = 1.5
    friendly_radius: Annotated[float, doc("FRIENDLY within this distance; CLEAR beyond", "m", gt=0)] = 2.0
    min_range: Annotated[float, doc("ignore returns nearer than this (besides the sensor's range_min)", "m", ge=0)] = 0.0
    max_range: Annotated[float, doc("ignore returns farther than this", "m", gt=0)] = 30.0
    smooth_window: Annotated[int, doc("running-median window over neighbouring beams (odd; 1 = off)", "beams", ge=1, le=15)] = 3
    cluster_alpha: Annotated[float, doc("clustering gap at range 0 (d = alpha (1 + r / r_max))", "m", gt=0, le=5)] = 0.15
    cluster_r_max: Annotated[float, doc("range at which the clustering gap has doubled", "m", gt=0)] = 10.0
    min_points: Annotated[int, doc("smaller clusters are noise and never classified", "points", ge=1, le=1000)] = 3
    max_missing_beams: Annotated[
        int, doc("empty beams allowed inside one cluster (more splits it)", "beams", ge=0, le=100)
    ] = 2
    sector_half_angle: Annotated[
        float,
        doc("half width of the sector that counts, around the travel direction, from the footprint centre (pi/2 = half-plane)", "rad", gt=0, le=math.pi),
    ] = math.pi / 2
    clear_scans: Annotated[int, doc("consecutive calmer scans before the level is lowered (hysteresis)", "scans", ge=1, le=100)] = 3
    source_timeout: Annotated[
        float, doc("a scan source silent for longer no longer counts in the fused level", "s", gt=0, le=10)
    ] = 0.5
    sources: Annotated[List[str], doc("devices whose scans count (empty = every device publishing on scan)")] = []
    max_clusters: Annotated[int, doc("clusters carried in each ObstacleState (nearest first)", ge=0, le=1024)] = 32
    cloud_to_scan: Annotated[
        bool, doc("flatten the cloud topic (Mid-360) into LaserScans on the scan topic (pointcloud_to_laserscan)")
    ] = False
    cloud_min_height: Annotated[float, doc("lowest point kept from the cloud, base_link z", "m")] = 0.05
    cloud_max_height: Annotated[float, doc("highest point kept from the cloud, base_link z", "m")] = 1.0
    cloud_angle_min: Annotated[
        float, doc("first bearing of the flattened scan (its beams start here)", "rad", ge=-math.pi, le=math.pi)
    ] = -math.pi
    cloud_angle_max: Annotated[float, doc("last bearing of the flattened scan", "rad", ge=-math.pi, le=math.pi)] = math.pi
    cloud_angle_increment: Annotated[float, doc("beam spacing of the flattened scan", "rad", gt=0, le=0.2)] = math.radians(0.5)
    cloud_range_min: Annotated[float, doc("nearest planar range kept from the cloud", "m", ge=0)] = 0.1
    cloud_range_max: Annotated[float, doc("farthest planar range kept from the cloud", "m", gt=0)] = 40.0
    cloud_origin_x: Annotated[float, doc("x of the flattened scan's origin (the 3D LiDAR) in base_link", "m")] = 0.0
    cloud_origin_y: Annotated[float, doc("y of the flattened scan's origin in base_link", "m")] = 0.0

    def check(self) -> List[str]:
        out = []
        if not self.critical_radius <= self.moderate_radius <= self.friendly_radius:
            out.append("critical_radius: radii must satisfy critical <= moderate <= friendly")
        if self.smooth_window % 2 == 0:
            out.append("smooth_window: must be odd")
        if self.max_range <= self.min_range:
            out.append("max_range: must be > min_range")
        if self.cloud_max_height < self.cloud_min_height:
            out.append("cloud_max_height: must be >= cloud_min_height")
        if self.cloud_angle_max <= self.cloud_angle_min:
            out.append("cloud_angle_max: must be > cloud_angle_min")
        if self.cloud_range_max <= self.cloud_range_min:
            out.append("cloud_range_max: must be > cloud_range_min")
        return out
