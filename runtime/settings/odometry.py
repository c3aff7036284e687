"""``[odometry]``: scan matching (PL-ICP) against a local map of keyframes.

Every knob of the matcher (``[odometry.icp]``), the keyframe map and the priors lives here, with the
defaults that ``scout replay LOG`` uses when no ``--config`` is given; they are the values tuned on the
shared CARMEN benchmark logs (see README, "2D odometry"). ``[odometry.carmen]`` holds what only a
CARMEN replay needs (FLASER angle convention, laser mounting, output frame).
"""

from __future__ import annotations

import math
from typing import Annotated, List, Literal

from runtime.settings.base import Section, doc


class IcpSettings(Section, frozen=True, kw_only=True):
    """``[odometry.icp]``: the PL-ICP matcher (names follow Censi's CSM where it has them)."""

    max_iterations: Annotated[int, doc("iteration cap of one match", ge=1, le=1000)] = 10
    max_correspondence_dist: Annotated[
        float, doc("correspondence gate: farther point pairs are not matched", "m", gt=0)
    ] = 1.0
    epsilon_xy: Annotated[float, doc("converged when a step moves less than this ...", "m", gt=0)] = 1e-6
    epsilon_theta: Annotated[float, doc("... and turns less than this", "rad", gt=0)] = 1e-6
    outliers_max_perc: Annotated[
        float, doc("keep at most this fraction of the correspondences (the best ones)", gt=0, le=1)
    ] = 0.9
    outliers_adaptive_order: Annotated[
        float, doc("adaptive trimming: quantile of the errors that sets the threshold", gt=0, le=1)
    ] = 0.7
    outliers_adaptive_mult: Annotated[
        float, doc("adaptive trimming: threshold = this x that quantile", gt=0)
    ] = 2.0
    max_correction_xy: Annotated[
        float, doc("a match moving the first guess farther than this is rejected", "m", gt=0)
    ] = 1.0
    max_correction_theta: Annotated[
        float, doc("a match turning the first guess more than this is rejected", "rad", gt=0, le=math.pi)
    ] = math.radians(45.0)
    min_correspondences: Annotated[int, doc("fewer correspondences than this fail the match", ge=3)] = 20
    min_correspondence_ratio: Annotated[
        float, doc("... or fewer than this fraction of the scan's points", ge=0, le=1)
    ] = 0.1
    degeneracy_threshold: Annotated[
        float,
        doc(
            "an information eigenvalue per correspondence below this is degenerate (corridor): "
            "the estimate keeps the prior along it; 0 = off",
            ge=0,
            le=1,
        ),
    ] = 0.0
    sigma: Annotated[float, doc("floor of the range noise used for the covariance", "m", gt=0)] = 0.01
    full_search_iterations: Annotated[
        int, doc("iterations that always query the kd-tree (then walk along scan order when steps are tiny)", ge=1)
    ] = 4
    walk_below: Annotated[
        float, doc("walk instead of a kd-tree query when the last step moved points less than this", "m", ge=0)
    ] = 0.005
    trim_freeze_iteration: Annotated[
        int, doc("from this iteration on the trimming threshold stays fixed (lets epsilon be met)", ge=1)
    ] = 3
    score_distance: Annotated[
        float, doc("a point this close to a reference line counts as explained (match score)", "m", gt=0)
    ] = 0.05
    robust_scale: Annotated[float, doc("Cauchy weight scale of the errors; 0 = plain trimming", "m", ge=0)] = 0.0
    trim_floor: Annotated[
        float,
        doc("the trimming threshold never drops below this (keeps the few points that fix a direction the "
            "first guess is wrong in)", "m", ge=0),
    ] = 0.05


class CarmenSettings(Section, frozen=True, kw_only=True):
    """``[odometry.carmen]``: reading CARMEN logs for ``scout replay``."""

    flaser_step: Annotated[
        Literal["n-1", "n"],
        doc("FLASER/RLASER beam step: 180 deg/(n-1) (CARMEN, CSM) or 180 deg/n"),
    ] = "n"
    laser_offset: Annotated[
        List[float],
        doc("laser pose on the robot [x, y, yaw] (m, m, rad); empty = from the log (laser vs robot pose)"),
    ] = []
    max_range_tolerance: Annotated[
        float, doc("a reading within this of the laser's maximum range is 'no return'", "m", ge=0)
    ] = 0.1
    trajectory_frame: Annotated[
        Literal["robot", "laser"],
        doc("which pose trajectory.tum holds (the benchmark relations refer to the robot's)"),
    ] = "robot"
    scan_time: Annotated[
        float, doc("time the laser takes for one scan, for deskew (CARMEN has no beam times); 0 = instant", "s", ge=0)
    ] = 0.0

    def check(self) -> List[str]:
        if self.laser_offset and len(self.laser_offset) != 3:
            return ["laser_offset: give [x, y, yaw] or leave empty"]
        return []


class OdometrySettings(Section, frozen=True, kw_only=True):
    """``[odometry]``: scan matching (PL-ICP) against a local map of keyframes."""

    enabled: Annotated[bool, doc("run this task when its inputs exist")] = True
    scan_topic: Annotated[str, doc("scans to match (LaserScan in base_link)", min_length=1)] = "scan"
    scan_device: Annotated[str, doc("match only this device's scans; empty = the first device heard")] = ""
    max_scan_gap: Annotated[
        float, doc("a longer gap between scans resets the constant-velocity model", "s", gt=0)
    ] = 1.0
    imu_topic: Annotated[str, doc("bias-corrected IMU samples (deskew, rotation prior); empty = none")] = (
        "imu.corrected"
    )
    prior: Annotated[
        Literal["auto", "odometry", "imu", "constant_velocity"],
        doc(
            "first guess of each match: auto = wheel odometry when the input has it, else the IMU's "
            "rotation, else constant velocity"
        ),
    ] = "auto"
    min_range: Annotated[float, doc("returns nearer than this are ignored (robot body)", "m", ge=0)] = 0.05
    max_range: Annotated[float, doc("returns farther than this are ignored (noisy, sparse)", "m", gt=0)] = 40.0
    keyframe_distance: Annotated[float, doc("a scan becomes a keyframe after this much travel ...", "m", gt=0)] = 0.1
    keyframe_angle: Annotated[float, doc("... or this much rotation since the last keyframe ...", "rad", gt=0)] = (
        math.radians(5.0)
    )
    keyframe_scans: Annotated[int, doc("... or after this many scans", ge=1)] = 10
    submap_keyframes: Annotated[int, doc("keyframes in the local map scans are matched against", ge=1, le=10000)] = 25
    normal_window: Annotated[
        int, doc("neighbours (each side) of the line fitted at a keyframe point; 0 = two-point segments", ge=0, le=20)
    ] = 2
    max_flatness: Annotated[
        float, doc("a local fit whose spread ratio (across/along) exceeds this has no line (corner)", gt=0, le=1)
    ] = 0.3
    max_segment_length: Annotated[float, doc("consecutive points farther apart are not one surface ...", "m", gt=0)] = 0.5
    segment_range_factor: Annotated[float, doc("... plus this x their range (beams spread)", ge=0)] = 0.03
    match_stride: Annotated[int, doc("match every k-th point of a scan (1 = all)", ge=1)] = 1
    max_match_points: Annotated[
        int, doc("match at most this many points of a scan (evenly thinned; 0 = all)", ge=0)
    ] = 400
    max_keyframe_points: Annotated[
        int, doc("keep at most this many fitted points per keyframe (evenly thinned; 0 = all)", ge=0)
    ] = 200
    executor: Annotated[
        bool, doc("live task: match in a worker thread so the event loop never waits for it")
    ] = True
    keyframe_stride: Annotated[
        int, doc("keep every k-th fitted point of a keyframe in the map (1 = all; needs normal_window > 0)", ge=1)
    ] = 1
    hypothesis_distance: Annotated[
        float, doc("first guesses farther apart than this are both tried ...", "m", gt=0)
    ] = 0.15
    hypothesis_angle: Annotated[float, doc("... or turned more than this", "rad", gt=0)] = math.radians(5.0)
    hypothesis_retry_score: Annotated[
        float, doc("a match explaining fewer of its points than this is retried from other guesses; 0 = never", ge=0, le=1)
    ] = 0.5
    hypothesis_margin: Annotated[
        float, doc("another guess wins only with a score higher by this much", ge=0, le=1)
    ] = 0.1
    min_score: Annotated[
        float, doc("a match explaining fewer of its points than this is rejected (prior kept)", ge=0, le=1)
    ] = 0.3
    failed_keyframe_after: Annotated[
        int, doc("after this many failed matches in a row a keyframe is added from the prior anyway", ge=1)
    ] = 5
    revisit_keyframes: Annotated[
        int,
        doc("also match against up to this many archived keyframes near the pose (places seen before; 0 = off)", ge=0),
    ] = 10
    revisit_radius: Annotated[float, doc("archived keyframes within this distance are used", "m", gt=0)] = 8.0
    revisit_spacing: Annotated[float, doc("archive at most one keyframe per this distance ...", "m", gt=0)] = 0.5
    revisit_angle: Annotated[float, doc("... and heading difference", "rad", gt=0)] = math.radians(30.0)
    revisit_max_archive: Annotated[int, doc("archived keyframes kept (oldest dropped)", ge=1)] = 2000
    revisit_min_score: Annotated[
        float,
        doc("a scan matched against archived keyframes alone explaining this fraction of its points moves "
            "the pose and the recent map onto the old map", ge=0, le=1),
    ] = 0.45
    revisit_every: Annotated[int, doc("try that match at most every this many keyframes (the places barely change in between)", ge=1)] = 3
    revisit_min_age: Annotated[
        int, doc("archived keyframes younger than this many scans are not places seen before", ge=0)
    ] = 100
    rebuild_every: Annotated[
        int, doc("rebuild the local map's kd-tree only every this many keyframes (1 = each; saves time)", ge=1)
    ] = 1
    revisit_degeneracy: Annotated[
        float, doc("degeneracy threshold of that match (a degenerate one moves nothing)", ge=0, le=1)
    ] = 0.03
    revisit_gain_check: Annotated[
        bool,
        doc("a revisit match moving the pose further than revisit_free_correction must also explain the scan "
            "better than the current pose does, by revisit_min_gain (off by default: on the CARMEN logs it "
            "refuses corrections that help; the rover profile turns it on against obstacles in corridors)"),
    ] = False
    revisit_free_correction: Annotated[
        float, doc("with revisit_gain_check: corrections up to this need no gain", "m", ge=0),
    ] = 0.1
    revisit_free_angle: Annotated[float, doc("... or turning it more than this", "rad", ge=0)] = math.radians(3.0)
    revisit_min_gain: Annotated[
        float,
        doc("how much more of the scan such a larger revisit correction must explain (fraction of its points; "
            "an obstacle the old map never saw pulls a corridor match along with nothing gained)", ge=0, le=1),
    ] = 0.05
    odom_sigma_xy: Annotated[
        float, doc("wheel odometry prior: translation sigma per scan (0 = no prior term)", "m", ge=0)
    ] = 0.02
    odom_sigma_xy_rel: Annotated[float, doc("... plus this x the distance travelled", ge=0)] = 0.1
    odom_sigma_yaw: Annotated[float, doc("wheel odometry prior: yaw sigma per scan (0 = no prior term)", "rad", ge=0)] = 0.01
    odom_sigma_yaw_rel: Annotated[float, doc("... plus this x the turn", ge=0)] = 0.1
    cv_sigma_xy: Annotated[float, doc("constant-velocity/IMU prior: translation sigma (0 = no prior term)", "m", ge=0)] = 0.0
    cv_sigma_yaw: Annotated[float, doc("constant-velocity/IMU prior: yaw sigma (0 = no prior term)", "rad", ge=0)] = 0.0
    min_twist_dt: Annotated[
        float,
        doc("the constant-velocity twist is re-estimated only over scan intervals at least this long (scans "
            "queued during a stall come out a few ms apart: motion / 3 ms is no velocity)", "s", ge=0),
    ] = 0.01
    max_speed: Annotated[float, doc("cap of that twist's speed (0 = no cap)", "m/s", ge=0)] = 10.0
    max_turn_rate: Annotated[float, doc("cap of that twist's turn rate (0 = no cap)", "rad/s", ge=0)] = 10.0
    # the laser-only front end (algos/frontend.py): off by default, on in config/carmen-laser.toml
    frontend_enabled: Annotated[
        bool,
        doc("when an ICP match is doubtful, search a window around the prior correlatively and refine "
            "that by ICP, keeping the better (the laser-only case: fast turns the prior misses)"),
    ] = False
    frontend_doubt_score: Annotated[
        float, doc("doubtful: the match explains fewer of its points than this ...", ge=0, le=1)
    ] = 0.6
    frontend_doubt_correction_xy: Annotated[
        float, doc("... or moved its first guess farther than this ...", "m", gt=0)
    ] = 0.1
    frontend_doubt_correction_yaw: Annotated[
        float, doc("... or turned it more than this ...", "rad", gt=0)
    ] = math.radians(5.0)
    frontend_doubt_turn_rate: Annotated[
        float, doc("... or the guess or the result turns faster than this (0 = not a reason) ...", "rad/s", ge=0)
    ] = 0.5
    frontend_doubt_degenerate: Annotated[bool, doc("... or the match is degenerate")] = True
    frontend_margin: Annotated[
        float, doc("the refined correlative match wins only with a score higher by this much", ge=0, le=1)
    ] = 0.02
    frontend_margin_per_m: Annotated[
        float,
        doc("... plus this much per metre it lies farther from the prior than the plain match (in a corridor "
            "every position along it scores alike; 0 = no such term)", "1/m", ge=0),
    ] = 0.0
    frontend_jump_score: Annotated[
        float,
        doc("a refined correlative match farther from the prior than the doubt thresholds must explain at "
            "least this much of its points, or the plain match is kept (0 = no such test)", ge=0, le=1),
    ] = 0.0
    frontend_min_search_score: Annotated[
        float, doc("the correlative search's best must score at least this to be refined", ge=0, le=1)
    ] = 0.3
    frontend_search_range: Annotated[
        float, doc("only scan points nearer than this enter the search (0 = all; far ones slow it)", "m", ge=0)
    ] = 8.0
    frontend_search_resolution: Annotated[
        float, doc("correlative search: grid cell (ICP refines the result: coarse is enough)", "m", gt=0)
    ] = 0.1
    frontend_search_window_xy: Annotated[
        float, doc("correlative search: +- this around the prior", "m", gt=0)
    ] = 0.3
    frontend_search_window_yaw: Annotated[
        float, doc("correlative search: +- this turn around the prior", "rad", gt=0, le=math.pi)
    ] = math.radians(25.0)
    frontend_search_levels: Annotated[
        int, doc("correlative search: coarse level (blocks of 2^k cells)", ge=0, le=6)
    ] = 1
    frontend_search_max_points: Annotated[
        int, doc("correlative search: at most this many scan points", ge=10)
    ] = 200
    frontend_gap: Annotated[
        float,
        doc("after a longer gap between scans the match is always doubted and searched from the previous "
            "pose in the wider window below (0 = no special case)", "s", ge=0),
    ] = 1.0
    frontend_gap_window_xy: Annotated[float, doc("correlative search after a gap: +- this", "m", gt=0)] = 1.0
    frontend_gap_window_yaw: Annotated[
        float, doc("correlative search after a gap: +- this turn", "rad", gt=0, le=math.pi)
    ] = math.pi
    frontend_gap_still: Annotated[
        bool,
        doc("after such a gap the constant-velocity guess (the pose a rejected match keeps) is no motion, as "
            "the live odometry task's twist reset after max_scan_gap"),
    ] = False
    frontend_coast_turn_decay: Annotated[
        float,
        doc("while matches are rejected (the pose coasts on the constant-velocity model) its turn rate is "
            "multiplied by this per scan (1 = held: a turn held through a long run of failures spins the "
            "estimate)", ge=0, le=1),
    ] = 1.0
    frontend_corroborated_score: Annotated[
        float,
        doc("a match explaining fewer than min_score of its points but at least this is accepted when the "
            "correlative search's best pose lies within frontend_corroborate_xy / _yaw of it (0 = off)",
            ge=0, le=1),
    ] = 0.0
    frontend_corroborate_xy: Annotated[
        float, doc("... within this distance ...", "m", ge=0)
    ] = 0.1
    frontend_corroborate_yaw: Annotated[
        float, doc("... and this turn", "rad", ge=0, le=math.pi)
    ] = math.radians(2.0)
    frontend_recover_window_xy: Annotated[
        float,
        doc("after a rejected match (the pose coasted on the prior) the next match is always searched in "
            "+- this around its guess, and the twist is re-measured from the last accepted match (0 = off)",
            "m", ge=0),
    ] = 0.0
    frontend_recover_window_yaw: Annotated[
        float, doc("... and +- this turn per rejected match in the run, up to a half turn (0 = off)", "rad", ge=0, le=math.pi)
    ] = 0.0
    publish_topic: Annotated[
        str, doc("topic of the RegisteredScan messages (deskewed scan + pose, one per scan)", min_length=1)
    ] = "scan.registered"
    icp: IcpSettings = IcpSettings()
    carmen: CarmenSettings = CarmenSettings()

    def check(self) -> List[str]:
        out: List[str] = []
        if self.max_range <= self.min_range:
            out.append("max_range: must be greater than min_range")
        out += [f"carmen.{p}" for p in self.carmen.check()]
        return out
