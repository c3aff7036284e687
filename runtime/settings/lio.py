"""``[lio]``: 3D LiDAR(-inertial) odometry (``algos.odometry3d``), its 3D map and the 2D grid cut from it.

The defaults are the ones measured on the shared Livox Avia keyframes (``scout bench lio3d``; README
"3D odometry"): KISS-ICP's structure with its published defaults (voxel 1.0 m, ratios 0.5 and 1.5,
initial threshold 2 m, 0.1 m minimum motion), 10 points per voxel, a nearest-neighbour reach of
2 voxels (about what KISS-ICP's 27-voxel neighbourhood search reaches), point-to-plane residuals where
the map is flat (planarity 0.3), a refinement run with a small kernel (refine_kernel 0.1) and the guard
(0.8 m, 0.3 m): on those scans ATE 0.039 m at 0.91x KISS-ICP's CPU (0.15 m at 1.45x before the
refinement and the guard; without the guard 0.41 m).
"""

from __future__ import annotations

from typing import Annotated, List, Literal

from runtime.settings.base import Section, doc


class LioSettings(Section, frozen=True, kw_only=True):
    """``[lio]``: 3D odometry, the saved ``cloud.pcd`` and the grid from a height band."""

    enabled: Annotated[bool, doc("run the 3D odometry task under scout run (Mid-360 cloud + imu.livox)")] = False
    use_imu: Annotated[bool, doc("live: gyro bias + level start from the first still_samples, IMU rotation prior")] = True
    deskew: Annotated[bool, doc("live: move every point to the frame's last point time (IMU, else last motion)")] = True
    still_samples: Annotated[int, doc("IMU samples at rest at start for the gyro bias and gravity", ge=10)] = 200
    max_imu_wait: Annotated[
        float, doc("live: a frame waits this long past its receive time for the IMU sample at its last point "
                   "(a loaded loop reads the IMU socket's backlog after the points'); then the last motion "
                   "deskews it (counted: imu_timeouts)", "s", ge=0, le=1)] = 0.1
    worker: Annotated[
        Literal["thread", "process"],
        doc("live: register on a worker thread, or in a child process (no interpreter lock shared with the "
            "loop and the safety chain)")] = "thread"
    worker_nice: Annotated[
        int, doc("worker = \"process\": the child's nice increment, so the loop (and the safety chain) gets a "
                 "shared CPU first; a thread cannot be niced usefully (it holds the interpreter lock)", ge=0, le=19)] = 0
    voxel_size: Annotated[float, doc("map voxel edge (the KISS-ICP voxel size)", "m", gt=0.01, le=10)] = 1.0
    frame_voxel_ratio: Annotated[
        float, doc("frame downsampling voxel = this x voxel_size (points added to the map)", gt=0, le=4)] = 0.5
    source_voxel_ratio: Annotated[
        float, doc("registration points: frame downsampled again at this x voxel_size", gt=0, le=10)] = 1.5
    max_points_per_voxel: Annotated[int, doc("points kept per map voxel", ge=1, le=1000)] = 10
    neighbour_reach: Annotated[
        float, doc("correspondences at most this x voxel_size away (and 3 sigma)", gt=0, le=10)] = 2.0
    kernel_ratio: Annotated[
        float, doc("Geman-McClure kernel scale = this x the adaptive threshold sigma", gt=0, le=10)] = 1.0
    point_to_plane: Annotated[
        bool, doc("point-to-plane residuals where the map is flat (normals from map neighbours); else point-to-point")
    ] = True
    normal_neighbours: Annotated[int, doc("map points a normal is fitted to", ge=3, le=50)] = 8
    planarity: Annotated[
        float, doc("a fit is a plane when its smallest scatter eigenvalue < this x the middle one", gt=0, le=1)] = 0.3
    min_range: Annotated[float, doc("points nearer the sensor are dropped (carrier, rover body)", "m", ge=0)] = 0.0
    max_range: Annotated[float, doc("points farther are dropped; also the threshold's lever arm", "m", gt=0)] = 100.0
    map_distance: Annotated[float, doc("map points farther than this from the sensor are dropped", "m", gt=0)] = 100.0
    map_max_points: Annotated[
        int, doc("local map point cap, the farthest dropped first (a drifting odometry smears walls into new "
                 "voxels lap after lap; ~300 bytes of peak memory a point)", ge=1000)] = 250_000
    initial_threshold: Annotated[float, doc("adaptive threshold before any motion was seen", "m", gt=0)] = 2.0
    min_motion: Annotated[float, doc("prediction deviations below this do not update the threshold", "m", ge=0)] = 0.1
    max_iterations: Annotated[int, doc("Gauss-Newton iteration cap per frame (both runs of refine_kernel; a frame that hits it is guarded)", ge=1, le=1000)] = 30
    convergence: Annotated[float, doc("stop when a step |dx| (m and rad) is below this", gt=0)] = 1e-3
    prior_translation: Annotated[
        float, doc("weight of the constant-velocity prediction's translation, in matched-point equivalents "
                   "(holds the directions a corridor or one wall leaves free); 0 = none", ge=0)] = 0.0
    refine_kernel: Annotated[
        float, doc("> 0: a second Gauss-Newton run from the first's result with this Geman-McClure kernel scale "
                   "(compared with squared residuals, m^2, as kernel_ratio x sigma is): down-weights the wrong "
                   "matches the first, wide kernel lets pull; 0 = one run", ge=0)] = 0.1
    coarse_convergence: Annotated[
        float, doc("with refine_kernel: the first run stops when a step |dx| (m and rad) is below this (it only "
                   "has to reach the basin the refinement converges in)", gt=0)] = 0.01
    guard_deviation: Annotated[
        float, doc("a registration that moved more than this from the prediction, or hit max_iterations, is run "
                   "again from the last pose and the better fit kept (guard_distance); 0 = off", "m", ge=0)] = 0.8
    guard_distance: Annotated[
        float, doc("the guard ranks two poses by the mean squared distance of the registration points to the map, "
                   "each distance capped at this", "m", gt=0)] = 0.3
    keyframe_distance: Annotated[
        float, doc("the map takes a frame after this much motion since the last (0 and angle 0: every frame)", "m",
                   ge=0)] = 0.0
    keyframe_angle: Annotated[float, doc("... or this much rotation", "rad", ge=0)] = 0.0
    min_inliers: Annotated[
        int, doc("a registration matching fewer points is rejected: the prediction is kept and the map does not "
                 "take the frame (a partial frame; fewest seen on full frames: 140 Avia, 243 Mid-360 twin)",
                 ge=0)] = 50
    min_frame_share: Annotated[
        float, doc("live: a frame with fewer points than this share of the fullest of the last 10 s (lost packets, "
                   "a frame cut short on a loaded host) is not registered: the next full one is, the IMU "
                   "propagating over the gap (counted: partial); 0 = register every frame", ge=0, le=1)] = 0.25
    min_frame_coverage: Annotated[
        float, doc("live: a frame whose point times cover less than this share of the frame period (point packets "
                   "lost in runs: a starved sender, a socket overrun; unlike min_frame_share it holds when no frame "
                   "of the stream is full) is not registered (counted: partial, thin); 0 = off", ge=0, le=1)] = 0.4
    recover_after: Annotated[
        int, doc("live: after this many rejected frames in a row the odometry is lost and each frame first "
                 "searches the map around the held pose for a start (counted: recover_tries, recovered); "
                 "0 = never", ge=0)] = 3
    recover_radius: Annotated[
        float, doc("the search's radius: recover_speed x the time since the last registered frame, at most "
                   "this", "m", gt=0, le=50)] = 5.0
    recover_speed: Annotated[float, doc("how fast the carrier may have moved while lost", "m/s", gt=0)] = 1.5
    recover_step: Annotated[float, doc("the search grid's spacing (level offsets) and its match reach", "m",
                                       gt=0.05, le=5)] = 0.5
    reinit_after: Annotated[
        float, doc("live: lost this long (no frame registered) and the search found nothing: a new local map "
                   "is started at the held pose (counted: map_resets; the odometry goes on in a frame off by what "
                   "it lost, so the saved cloud and grid take no more frames); 0 = never", "s", ge=0)] = 5.0
    heap_trim_interval: Annotated[
        float, doc("live: every this many seconds (frame time) and after a save the worker gives glibc's free "
                   "heap back to the system (malloc_trim; Linux/glibc only), so RSS follows the memory in use, "
                   "not the heap's high-water mark; 0 = never", "s", ge=0)] = 60.0
    heap_mmap_threshold: Annotated[
        int, doc("glibc's mmap threshold, fixed when the odometry starts (mallopt; trim threshold twice it; "
                 "Linux/glibc only, process-wide): above the per-frame arrays of the map's size, which glibc's "
                 "rising threshold mapped and faulted in anew every frame; 0 = glibc's dynamic one", "bytes",
                 ge=0, le=32 * 1024 * 1024)] = 16 * 1024 * 1024
    # -- outputs -----------------------------------------------------------------------------------
    cloud_voxel: Annotated[float, doc("cloud.pcd keeps one point per voxel of this size", "m", gt=0.01)] = 0.2
    cloud_max_points: Annotated[
        int, doc("cloud.pcd point cap (the voxel doubles until the cloud fits; 24-36 bytes a point: 1 GB "
                 "boards)", ge=1000)] = 1_000_000
    grid_z_min: Annotated[float, doc("lower edge of the height band cut into map.pgm (world z)", "m")] = -0.3
    grid_z_max: Annotated[float, doc("upper edge of the height band", "m")] = 0.5

    def check(self) -> List[str]:
        problems = []
        if not self.grid_z_min < self.grid_z_max:
            problems.append("grid_z_max: must be above grid_z_min")
        if not self.min_range < self.max_range:
            problems.append("max_range: must be above min_range")
        return problems
