"""``scout bench match [LOG]``: PL-ICP scan-to-scan over consecutive laser records of a CARMEN log.

The measurement the C reference (Censi's CSM, ``sm2`` with the seed parameters) was timed with: each
laser record is matched against the previous one, first guess = the difference of the two records'
odometry (laser) poses. Per match the time covers building the reference (the previous scan's segment
table and bearing index, plus its kd-tree when a search needs it: CSM also preprocesses its reference
every match) and the match itself, measured as
this thread's CPU time (``time.thread_time``), so other processes on a shared machine do not inflate it.

Printed: matches, failures, median / p90 / mean ms per match, median iterations, beams per scan, the
CSM figure for that log (issue 7: aces 0.22 ms, fr079 0.62, mit-csail 0.67 on this kind of machine) and
the ratio. When a relations file sits next to the log (``<name>.relations``) the chained scan-to-scan
trajectory is scored with the relation metric too (CSM's: aces 0.774 m / 2.35°, fr079 1.035 m /
6.45°, mit-csail 1.279 m / 4.06°), so the speed is not bought with accuracy.

Matcher settings: ``[odometry.icp]`` of ``--config`` (default: the built-in defaults);
``--iterations`` overrides the iteration cap (``--iterations 10`` is the seed value CSM ran with).
"""

from __future__ import annotations

# Scout modules are imported inside the functions that use them, on purpose: `scout` imports every
# command and bench module to build its parser, and `scout status` must not pay for numpy, scipy and
# the App (docs/architecture.md, "Where a line belongs").

import argparse
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from runtime.bench import yardstick
from runtime.bench._common import check, shared_data
from runtime.commands.common import nonneg_int, positive_int

NAME = "match"
BUDGET = "PL-ICP scan-to-scan within 2x of CSM (0.22 ms aces 180 beams, 0.62 ms fr079 360, 0.67 ms mit-csail 361)"

#: The default LOG, in the shared data (``$SCOUT_DATA`` or ../shared/data from the working directory).
DEFAULT_LOG = "carmen/aces.clf.bz2"
#: CSM's ms/match and relation error on the shared logs (issue 7 and the data README).
CSM = {
    "aces": {"ms": 0.22, "trans_m": 0.774, "rot_deg": 2.35},
    "fr079": {"ms": 0.62, "trans_m": 1.035, "rot_deg": 6.45},
    "mit-csail": {"ms": 0.67, "trans_m": 1.279, "rot_deg": 4.06},
}


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", nargs="?", default=None, metavar="LOG", help=f"CARMEN log (default: {DEFAULT_LOG} under $SCOUT_DATA, else ../shared/data)")
    p.add_argument("--config", metavar="PATH", default=None, help="take [odometry] from this config (default: built-in)")
    p.add_argument("--iterations", type=positive_int, default=None, help="iteration cap (default: [odometry.icp] max_iterations)")
    p.add_argument("--limit", type=nonneg_int, default=0, help="match only the first N pairs (0 = all)")
    p.add_argument("--relations", metavar="FILE", default=None, help="relations to score the chained trajectory (default: next to the log)")


def _csm_on_this_log(args: argparse.Namespace, log: Path, published: Optional[Dict[str, float]]) -> Tuple[Optional[float], str]:
    """CSM's median ms per match on the same log, measured now when the yardstick's harness is
    there (the ratio then holds whatever this machine's speed); else the published figure, said so."""
    harness = yardstick.find_harness(getattr(args, "csm", None) or None)
    if harness is not None:
        limit = getattr(args, "limit", 0) or 0
        live = yardstick.measure(harness, log, repeat=3, max_scans=limit + 1 if limit else 0)
        return live["cpu_ms_per_match"], f"measured in this run ({harness})"
    if published is not None:
        return published["ms"], "published figure for another machine (no harness: see scout bench yardstick)"
    return None, ""


def _dataset(path: Path) -> str:
    name = path.name
    for ext in (".bz2", ".gz", ".clf", ".log"):
        if name.endswith(ext):
            name = name[: -len(ext)]
    return name


@dataclass
class _Chain:
    """Per-match timings of the scan-to-scan chain, and the chained trajectory."""

    times: List[float] = field(default_factory=list)  # s, reference build + match
    build: List[float] = field(default_factory=list)  # s, reference build alone
    its: List[int] = field(default_factory=list)
    failed: int = 0
    stamps: List[float] = field(default_factory=list)
    poses: List[np.ndarray] = field(default_factory=list)


def _load(args: argparse.Namespace) -> Tuple[Path, Any, Any, List[Any], List[np.ndarray]]:
    """The log, the odometry settings, the ICP parameters, the laser records with poses and their points."""
    from algos.icp_table import scan_points
    from runtime import config as config_mod
    from drivers.formats.carmen import read_log
    from runtime.pipeline2d import icp_params
    from runtime.settings.sections import ScoutConfig

    given = getattr(args, "log", None)
    log_path = Path(given) if given else shared_data(DEFAULT_LOG, "LOG (a CARMEN .clf/.log)")
    if not log_path.is_file():
        raise FileNotFoundError(f"{log_path}: no such log")
    cfg_path = getattr(args, "config", None)
    cfg = config_mod.load(cfg_path) if cfg_path else ScoutConfig()
    s = cfg.odometry
    prm = icp_params(s)
    iters = getattr(args, "iterations", None)
    if iters:
        prm = replace(prm, max_iterations=int(iters), full_search_iterations=min(prm.full_search_iterations, int(iters)))
    log = read_log(log_path, flaser_step=s.carmen.flaser_step)
    recs = [r for r in log.lasers if r.laser_pose is not None]
    limit = int(getattr(args, "limit", 0) or 0)
    if limit > 0:
        recs = recs[: limit + 1]
    if len(recs) < 2:
        raise ValueError(f"{log_path}: fewer than two laser records with poses")
    scans = []
    for r in recs:
        pts = scan_points(r.clean_ranges(s.carmen.max_range_tolerance), r.angles(), s.min_range, s.max_range)
        scans.append(pts)
    return log_path, s, prm, recs, scans


def _match_chain(s: Any, prm: Any, recs: List[Any], scans: List[np.ndarray]) -> _Chain:
    """Match every record against the previous one (guess: the odometry difference), timed."""
    from algos import se2
    from algos.icp import Matcher
    from algos.icp_reference import Reference

    matcher = Matcher(prm)
    ch = _Chain()
    pose = np.zeros(3)
    ch.stamps.append(recs[0].timestamp)
    ch.poses.append(pose.copy())
    clock = time.thread_time
    for k in range(1, len(recs)):
        prev, cur = recs[k - 1], recs[k]
        q = scans[k]
        q = q[np.isfinite(q[:, 0])]
        guess = se2.between(prev.laser_pose, cur.laser_pose)
        c0 = clock()
        ref = Reference.from_scan(scans[k - 1], s.max_segment_length, s.normal_window, s.max_flatness, s.segment_range_factor)
        c1 = clock()
        res = matcher.match(ref, q, guess)
        c2 = clock()
        ch.times.append(c2 - c0)
        ch.build.append(c1 - c0)
        ch.its.append(res.iterations)
        if not res.ok:
            ch.failed += 1
        pose = se2.compose(pose, res.pose)
        ch.stamps.append(cur.timestamp)
        ch.poses.append(pose.copy())
    return ch


def _relation_error(
    args: argparse.Namespace, log_path: Path, name: str, ch: _Chain, ref_csm: Optional[Dict[str, float]]
) -> Optional[Dict[str, Any]]:
    """The chained trajectory scored against ``--relations`` (or ``<name>.relations`` next to the log)."""
    from algos.metrics import relation_metric
    from runtime.commands.eval import load_relations

    rel_path: Optional[Path] = Path(args.relations) if getattr(args, "relations", None) else None
    if rel_path is None:
        cand = log_path.with_name(name + ".relations")
        rel_path = cand if cand.is_file() else None
    if rel_path is None or not rel_path.is_file():
        return None
    rel = load_relations(str(rel_path))
    m = relation_metric(np.array(ch.stamps), np.array(ch.poses), rel)
    out: Dict[str, Any] = {
        "relations": str(rel_path),
        "matched": m["matched"],
        "trans_abs_m": round(float(m["trans_abs_m"]["mean"]), 4),
        "rot_abs_deg": round(float(m["rot_abs_deg"]["mean"]), 3),
    }
    if ref_csm is not None:
        out["csm"] = {"trans_m": ref_csm["trans_m"], "rot_deg": ref_csm["rot_deg"]}
    return out


def run(args: argparse.Namespace) -> Dict[str, Any]:
    """Load (:func:`_load`), match the chain (:func:`_match_chain`), report against CSM and the relations."""
    log_path, s, prm, recs, scans = _load(args)
    ch = _match_chain(s, prm, recs, scans)
    t = np.array(ch.times) * 1e3
    name = _dataset(log_path)
    ref_csm = CSM.get(name)
    beams = int(np.median([r.n for r in recs]))
    out: Dict[str, Any] = {
        "log": str(log_path),
        "beams": beams,
        "matches": len(ch.times),
        "failed": ch.failed,
        "median_ms": round(float(np.median(t)), 4),
        "p90_ms": round(float(np.percentile(t, 90)), 4),
        "mean_ms": round(float(np.mean(t)), 4),
        "reference_build_median_ms": round(float(np.median(ch.build)) * 1e3, 4),
        "median_iterations": float(np.median(ch.its)),
        "max_iterations": prm.max_iterations,
        "timing": "thread CPU time per match (reference build + match)",
        "params": {
            "max_iterations": prm.max_iterations,
            "max_correspondence_dist": prm.max_correspondence_dist,
            "epsilon_xy": prm.epsilon_xy,
            "epsilon_theta": prm.epsilon_theta,
            "outliers_max_perc": prm.outliers_max_perc,
            "outliers_adaptive_order": prm.outliers_adaptive_order,
            "outliers_adaptive_mult": prm.outliers_adaptive_mult,
            "normal_window": s.normal_window,
            "flaser_step": s.carmen.flaser_step,
        },
    }
    csm_ms, source = _csm_on_this_log(args, log_path, ref_csm)
    if csm_ms is not None:
        out["csm_ms"] = csm_ms
        out["csm_source"] = source
        out["ratio_to_csm"] = round(out["median_ms"] / csm_ms, 2)
        out["within_2x_of_csm"] = bool(out["median_ms"] <= 2.0 * csm_ms)
    rel = _relation_error(args, log_path, name, ch, ref_csm)
    if rel is not None:
        out["chained_relation_error"] = rel
    if not math.isfinite(out["median_ms"]):  # pragma: no cover
        raise RuntimeError("no timing")
    return out


def checks(fig: Dict[str, Any]) -> List[Dict[str, Any]]:
    name = _dataset(Path(fig.get("log", "")))
    per = f"median per match ({name}, {fig.get('beams')} beams)"
    csm = fig.get("csm_ms")
    rows = [check(per, fig.get("median_ms"), "ms", limit=2.0 * csm, budget=f"<= 2 x CSM = {2.0 * csm:.4g} ms")
            if csm else check(per, fig.get("median_ms"), "ms")]
    if csm:
        rows.append(check(f"CSM per match, same log ({fig.get('csm_source', '')[:8]})", csm, "ms"))
        rows.append(check("ratio to CSM (goal <= 1)", fig.get("ratio_to_csm"), "x"))
    rows.append(check("failed matches", fig.get("failed")))
    rel = fig.get("chained_relation_error")
    if rel:
        # issue 15: the chained trajectory stays more accurate than CSM's with the seed parameters
        # (its figures from ../shared/anchors/csm/README, scored the same way)
        c = rel.get("csm") or {}
        for what, key, ckey, unit in (("translation", "trans_abs_m", "trans_m", "m"), ("rotation", "rot_abs_deg", "rot_deg", "deg")):
            lim = c.get(ckey)
            rows.append(check(f"chained relation error, {what}", rel.get(key), unit,
                              **({"limit": lim, "budget": f"<= CSM {lim} {unit}"} if lim is not None else {})))
    return rows
