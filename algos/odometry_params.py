"""The 2D odometry's parameters (:class:`OdometryParams`), apart from :mod:`algos.odometry` so that
module stays under the project's 600 lines; the defaults, units and ranges live in the ``[odometry]``
settings (runtime/settings/odometry.py), which build these objects.

Pure (algos/): no I/O, nothing from runtime/ or drivers/.
"""

from __future__ import annotations

from dataclasses import dataclass

from algos.frontend import FrontEndParams
from algos.icp import IcpParams


@dataclass(frozen=True)
class OdometryParams:
    """Keyframe map and matcher settings. No defaults here: they live, with units and ranges, in the
    ``[odometry]`` settings (runtime/settings/odometry.py), which build these objects."""

    icp: IcpParams
    keyframe_distance: float
    keyframe_angle: float
    keyframe_scans: int
    submap_keyframes: int
    #: ±neighbours of the line fitted at each keyframe point (0: Censi's two-point segments).
    normal_window: int
    max_flatness: float
    max_segment_length: float
    segment_range_factor: float
    #: Keep every k-th point of the scan being matched (1: all).
    match_stride: int
    #: Keep every k-th fitted point of a keyframe in the map (1: all; needs normal_window > 0).
    keyframe_stride: int
    #: Caps (0 = none): a scan with more valid points is matched with every k-th point so that at
    #: most ``max_match_points`` remain; a keyframe keeps at most ``max_keyframe_points`` fitted
    #: points (the stride grows to fit). A 1440-beam scan carries no more information for a 2D
    #: pose than a few hundred well-spread points, and costs four times as much per iteration.
    max_match_points: int
    max_keyframe_points: int
    #: Two first guesses further apart than this are matched separately and the better kept.
    hypothesis_distance: float
    hypothesis_angle: float
    #: A match that explains less than this fraction of its points is retried from the other
    #: guesses and from "no motion" (0 disables every retry).
    hypothesis_retry_score: float
    #: Another guess's match replaces the preferred one only when its score is this much higher.
    hypothesis_margin: float
    #: A match whose score (fraction of points within score_distance of a line) is below this is
    #: rejected: the pose comes from the prior and the scan does not become a keyframe.
    min_score: float
    #: After this many failed matches in a row a keyframe is added from the prior's pose anyway.
    failed_keyframe_after: int
    #: Revisits (0 keyframes = off): keyframes leaving the recent window are archived (one per
    #: ``revisit_spacing`` and ``revisit_angle``, at most ``revisit_max_archive``), and the map
    #: also holds up to ``revisit_keyframes`` archived ones within ``revisit_radius`` of the pose.
    revisit_keyframes: int
    revisit_radius: float
    revisit_spacing: float
    revisit_angle: float
    revisit_max_archive: int
    #: Before a keyframe is added near archived ones, the scan is matched against those alone; a
    #: match explaining at least ``revisit_min_score`` of its points, not degenerate, moves the pose
    #: and the whole recent window rigidly onto the old map (drift since the last visit removed).
    #: Tried at most every ``revisit_every`` keyframes (the nearest archived set changes with nearly
    #: every keyframe, but the places it covers do not); archived keyframes younger than
    #: ``revisit_min_age`` scans are not "places seen before" (they share the recent drift).
    revisit_min_score: float
    revisit_every: int
    revisit_min_age: int
    revisit_degeneracy: float
    #: With ``revisit_gain_check``, a snap that moves the pose further than
    #: ``revisit_free_correction`` (m; or turns it more than ``revisit_free_angle``) must also
    #: explain the scan better than the pose it replaces does, against the same archived keyframes:
    #: by ``revisit_min_gain`` of its points. Real drift shows as a low score of the current pose
    #: there; an object the old map never saw (an obstacle that appeared in a corridor) can pull the
    #: match along the corridor with nothing gained. Off by default: on the CARMEN logs (log
    #: odometry as the prior) it refuses corrections that help (fr079 0.040 -> 0.151 m); the rover
    #: profile turns it on.
    revisit_gain_check: bool
    revisit_free_correction: float
    revisit_free_angle: float
    revisit_min_gain: float
    #: Rebuild the map (concatenation + kd-tree) only every k-th keyframe (1 = at each). The newest
    #: keyframes overlap the map almost entirely, so matching a scan against a map one or two
    #: keyframes old loses little, and the rebuild is a large share of a scan's cost.
    rebuild_every: int
    #: Standard deviations of the wheel-odometry prior (per scan interval): translation
    #: ``odom_sigma_xy + odom_sigma_xy_rel · distance``, yaw ``odom_sigma_yaw +
    #: odom_sigma_yaw_rel · |turn|``. Used as a prior in the matcher (0 in both = no prior term).
    odom_sigma_xy: float
    odom_sigma_xy_rel: float
    odom_sigma_yaw: float
    odom_sigma_yaw_rel: float
    #: Same for the constant-velocity / IMU guess (laser-only mode).
    cv_sigma_xy: float
    cv_sigma_yaw: float
    #: The constant-velocity model's twist is re-estimated only over scan intervals of at least this
    #: many seconds (s), and is capped at ``max_speed`` (m/s) and ``max_turn_rate`` (rad/s); 0 = no cap.
    #: Why (issue 10): after a process stall the scans queued in the socket buffer can come out with
    #: stamps a few ms apart while the sensor moved 0.1 s worth between them; motion / 3 ms is a twist
    #: of tens of m/s, the next guess lands metres away, the match fails, the failed guess re-derives
    #: the same twist, and the pose runs away at 70+ m/s (seen in a starved run). A wild pose made
    #: the map's bounding box, and so every save, hundreds of MB.
    min_twist_dt: float
    max_speed: float
    max_turn_rate: float
    #: The laser-only front end (:mod:`algos.frontend`): a correlative search when ICP is doubtful.
    frontend: FrontEndParams

    def __post_init__(self) -> None:
        if self.submap_keyframes < 1:
            raise ValueError("submap_keyframes must be >= 1")
        if self.keyframe_scans < 1:
            raise ValueError("keyframe_scans must be >= 1")
        if self.match_stride < 1:
            raise ValueError("match_stride must be >= 1")


__all__ = ["OdometryParams"]
