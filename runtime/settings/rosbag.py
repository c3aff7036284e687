"""``[rosbag]``: reading ROS bags (ROS 1 ``.bag``, ROS 2 ``.db3``/``.mcap``) for ``scout replay``."""

from __future__ import annotations

from typing import Annotated, List

from runtime.settings.base import Section, doc


class RosbagSettings(Section, frozen=True, kw_only=True):
    """``[rosbag]``: which topics of a bag to replay and where the sensors sit when the bag has no
    ``/tf_static`` (needs the extra: ``pip install 'scout[ros]'``)."""

    topics: Annotated[
        List[str], doc("topics to replay; empty = the first topic of each kind (scan, cloud, imu, odometry) by type")
    ] = []
    base_frame: Annotated[str, doc("the robot's frame in the bag's /tf_static tree", min_length=1)] = "base_link"
    laser_mount: Annotated[
        List[float], doc("2D laser pose on base_link [x, y, yaw] (m, m, rad) when /tf_static has none; empty = at the origin")
    ] = []
    cloud_mount: Annotated[
        List[float],
        doc("3D LiDAR pose on base_link [x, y, z, roll, pitch, yaw] (m, rad) when /tf_static has none; empty = identity"),
    ] = []
    imu_mount: Annotated[
        List[float], doc("IMU orientation on base_link [roll, pitch, yaw] (rad) when /tf_static has none; empty = identity")
    ] = []
    odometry_prior: Annotated[bool, doc("use nav_msgs/Odometry in the bag as the scan matcher's motion prior")] = True

    def check(self) -> List[str]:
        out = []
        for key, n in (("laser_mount", 3), ("cloud_mount", 6), ("imu_mount", 3)):
            v = getattr(self, key)
            if v and len(v) != n:
                out.append(f"{key}: give {n} numbers or leave empty")
        return out
