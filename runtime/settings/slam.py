"""``[slam]``: the 2D SLAM back end (pose graph, loop closure) behind the odometry (issue 16).

Off by default: with it off every trajectory is the odometry's, bit for bit. On, ``scout replay``
and the live mapping session (``scout run``, ``scout demo``) write the optimised trajectory as
``trajectory.tum`` (and the map from the corrected nodes) and the odometry's as ``odometry.tum``.
See algos/loops.py for the method, runtime/tasks/mapping/live_slam.py for the live worker.
"""

from __future__ import annotations

from typing import Annotated, List

from runtime.settings.base import Section, doc


class SlamSettings(Section, frozen=True, kw_only=True):
    """``[slam]``: pose graph and loop closure."""

    enabled: Annotated[bool, doc("run the back end (loop closure, optimised trajectory and map)")] = False
    node_distance: Annotated[float, doc("a graph node every this much travel", "m", gt=0)] = 0.5
    node_angle: Annotated[float, doc("... or this much turn", "rad", gt=0)] = 0.35
    node_min_range: Annotated[float, doc("a node's loop points leave out returns nearer than this (and [odometry] min_range): something that moves with the sensor", "m", ge=0)] = 0.0
    node_max_points: Annotated[int, doc("points kept per node (every k-th beam; 0 = all)", ge=0)] = 360
    table_cache: Annotated[int, doc("matcher tables kept, for the nodes the loop search used last (~29 KB each at 360 points; evicted ones are rebuilt, same result; 0 = keep all)", ge=0)] = 256
    edge_sigma_xy: Annotated[float, doc("odometry edge: translation standard deviation", "m", gt=0)] = 0.01
    edge_sigma_xy_rel: Annotated[float, doc("... plus this per metre of the edge", gt=0)] = 0.02
    edge_sigma_yaw: Annotated[float, doc("odometry edge: yaw standard deviation", "rad", gt=0)] = 0.003
    edge_sigma_yaw_rel: Annotated[float, doc("... plus this per radian of the edge's turn", gt=0)] = 0.02
    loop_every: Annotated[int, doc("look for loops at every k-th node (0 = never)", ge=0)] = 2
    loop_min_travel: Annotated[float, doc("a candidate is at least this much travel older", "m", ge=0)] = 15.0
    loop_radius: Annotated[float, doc("candidates within this distance of the graph pose ...", "m", gt=0)] = 2.0
    loop_radius_per_m: Annotated[float, doc("... plus this per metre travelled since the candidate", ge=0)] = 0.05
    loop_max_radius: Annotated[float, doc("... at most this", "m", gt=0)] = 15.0
    loop_candidates: Annotated[int, doc("candidates tried per node", ge=1)] = 2
    loop_submap_nodes: Annotated[int, doc("a candidate's submap: it and this many chain neighbours each side", ge=0)] = 3
    loop_min_score: Annotated[float, doc("a loop match explains at least this fraction of its points", ge=0, le=1)] = 0.35
    loop_max_sigma_xy: Annotated[float, doc("a loop match's largest translation sigma is at most this", "m", gt=0)] = 0.1
    loop_sigma_xy: Annotated[float, doc("loop edge: translation sigma floor (added to the match's)", "m", gt=0)] = 0.03
    loop_sigma_yaw: Annotated[float, doc("loop edge: yaw sigma floor", "rad", gt=0)] = 0.01
    loop_free_xy: Annotated[float, doc("a loop whose correction is below this is accepted alone", "m", ge=0)] = 0.25
    loop_free_yaw: Annotated[float, doc("... and below this turn", "rad", ge=0)] = 0.05
    loop_agree_xy: Annotated[float, doc("a larger correction needs a second match agreeing within this", "m", gt=0)] = 0.2
    loop_agree_yaw: Annotated[float, doc("... and this", "rad", gt=0)] = 0.03
    loop_pending_nodes: Annotated[int, doc("a match waits this many nodes for its partner", ge=1)] = 12
    loop_max_chi2: Annotated[float, doc("a loop's correction is at most this chi2 against the drift_*_per_m expected between its nodes through the graph (0 = off: the odometry's drift is not known to follow that law, e.g. laser only)", ge=0)] = 0.0
    drift_xy_per_m: Annotated[float, doc("expected odometry drift per metre (the kernel's gate)", gt=0)] = 0.03
    drift_yaw_per_m: Annotated[float, doc("expected yaw drift per metre (the kernel's gate)", "rad", gt=0)] = 0.005
    drift_unmatched_m: Annotated[float, doc("a scan whose front-end match failed (pose from the prior) counts as this much more travel for the drift gate and its odometry edge's sigma (0 = none: a laser-only front end jumps there rather than drifting)", "m", ge=0)] = 0.0
    correlative_min_score: Annotated[float, doc("the correlative search's best must score at least this", ge=0, le=1)] = 0.4
    loop_global_every: Annotated[int, doc("wide search at every k-th node whose local search found nothing (0 = off)", ge=0)] = 0
    loop_global_max_radius: Annotated[float, doc("wide search: candidates out to this (the radius law of loop_radius, this cap)", "m", gt=0)] = 50.0
    loop_global_candidates: Annotated[int, doc("wide search: candidates tried per node (in turns along the trajectory)", ge=1)] = 3
    search_global_resolution: Annotated[float, doc("wide search: correlative grid cell", "m", gt=0)] = 0.25
    search_global_window_xy: Annotated[float, doc("wide search: the correlative window around the old node itself", "m", gt=0)] = 8.0
    loop_place_after: Annotated[float, doc("place search (algos/placesearch.py): match a node against every older submap over the whole turn once this much travel passed without an accepted loop (0 = off)", "m", ge=0)] = 0.0
    loop_place_submaps: Annotated[int, doc("place search: submaps matched per loop search (the bound per node; a pass spans several nodes)", ge=1)] = 5
    loop_place_resolution: Annotated[float, doc("place search: correlative grid cell", "m", gt=0)] = 0.3
    loop_place_window_xy: Annotated[float, doc("place search: +- this around each submap's centre node", "m", gt=0)] = 8.0
    loop_place_levels: Annotated[int, doc("place search: coarse level (blocks of 2^k cells)", ge=0, le=6)] = 4
    loop_place_max_points: Annotated[int, doc("place search: at most this many query points", ge=10)] = 100
    loop_place_max_range: Annotated[float, doc("place search: query points within this range (fewer rotation steps)", "m", gt=0)] = 20.0
    loop_place_min_score: Annotated[float, doc("place search: a pass's best scores at least this ...", ge=0, le=1)] = 0.65
    loop_place_margin: Annotated[float, doc("... and this much more than the best at a distinct place (look-alike wings)", ge=0, le=1)] = 0.1
    loop_place_distinct_xy: Annotated[float, doc("place search: two matches implying query poses further apart than this are distinct places", "m", gt=0)] = 2.0
    loop_place_contenders: Annotated[int, doc("place search: a hit's confirming pass (a later node) searches the first pass's best this many submaps", ge=1)] = 8
    loop_place_confirm_nodes: Annotated[int, doc("place search: ... from the node this many nodes after the hit's (a second, independent match)", ge=1)] = 4
    loop_place_icp_min_score: Annotated[float, doc("place search: a hit's ICP refine explains at least this fraction of the scan (the correlative score and the margin are the evidence; the refine places it)", ge=0, le=1)] = 0.15
    loop_place_agree_xy: Annotated[float, doc("place search: a hit is accepted with a confirming hit whose correction agrees within this ...", "m", gt=0)] = 0.5
    loop_place_agree_yaw: Annotated[float, doc("... and this", "rad", gt=0)] = 0.05
    loop_place_max_drift: Annotated[float, doc("place search: a hit's correction is at most this fraction of the travel between its nodes through the graph (a first visit to a look-alike place is not drift; the hospital's revisits: 2-12 %)", ge=0)] = 0.2
    node_cover_xy: Annotated[float, doc("a node within this of an older node (by the graph, loop_min_travel back) keeps only its pose: no scan, no loop points (0 = keep all)", "m", ge=0)] = 0.4
    node_cover_yaw: Annotated[float, doc("... and within this turn of it", "rad", ge=0)] = 0.35
    max_node_scans: Annotated[int, doc("nodes keeping their scan and points at most, the oldest dropped first (0 = no cap; ~9 KB a node at 1440 beams: its ranges and 360 points)", ge=0)] = 3000
    feed_odometry: Annotated[bool, doc("hand the odometry the graph's map->odom after each solve (live, scout replay, soak-offline), so its revisit archive is kept and looked up at the graph's places (it stops following the odometry's drift)")] = False
    rebuild_min_shift: Annotated[float, doc("live: rebuild the grid after a solve moved a node this far from where the live grid has it", "m", gt=0)] = 0.1
    rebuild_min_interval: Annotated[float, doc("live: at most one grid rebuild per this much time of the data (a rebuild integrates every kept node scan: ~1 s at 600 on this VM)", "s", ge=0)] = 30.0
    optimize_every: Annotated[int, doc("re-optimise at most every this many nodes after a new loop", ge=1)] = 10
    optimize_max_seconds: Annotated[float, doc("live: an incremental solve stops after the step that ends past this (0 = no bound; scout replay: none)", "s", ge=0)] = 0.5
    queue_depth: Annotated[int, doc("live: registered scans waiting for the back end's worker (oldest skipped, counted)", ge=1)] = 100
    final_iterations: Annotated[int, doc("iterations of the final solve at the end of a log", ge=1)] = 30
    graph_max_iterations: Annotated[int, doc("LM iterations per incremental solve (bounds its time)", ge=1)] = 5
    graph_epsilon: Annotated[float, doc("stop when the largest step is below this", gt=0)] = 1e-4
    graph_dcs_phi: Annotated[float, doc("dynamic covariance scaling Phi on loop edges (0 = off)", ge=0)] = 5.0
    graph_lm_lambda: Annotated[float, doc("initial Levenberg-Marquardt damping", gt=0)] = 1e-4
    search_resolution: Annotated[float, doc("correlative search: grid cell", "m", gt=0)] = 0.1
    search_window_xy: Annotated[float, doc("correlative search: +- this around the guess", "m", gt=0)] = 3.0
    search_window_yaw: Annotated[float, doc("correlative search: +- this turn", "rad", gt=0)] = 0.5
    search_levels: Annotated[int, doc("correlative search: coarse level (blocks of 2^k cells)", ge=0, le=6)] = 3
    search_max_points: Annotated[int, doc("correlative search: at most this many scan points", ge=10)] = 200

    def check(self) -> List[str]:
        return []
