"""``scout bench pipeline-2d``: the handheld profile's whole 2D pipeline offline on one core, as a
real-time factor.

Input: a generated session, the bytes the two sensors of ``config/handheld.toml`` would send during the
simulator's handheld walk through its building (``runtime.sim``): a WT61C at 100 Hz (33-byte readings of
the :class:`runtime.emulators.wt61c.Wt61cEmulator`, noise and gyro bias included) and a Lakibeam1 at
10 Hz, 0.25° (1440 beams a turn, 270° of returns; the 1206-byte packets of
:class:`runtime.emulators.lakibeam.LakibeamEmulator`, ray-cast with range noise), each chunk with the
host time it would be received. Generating them is not timed.

Timed, in receive order, exactly the code the service runs per message:

* ``decode``: the Lakibeam device's feeder (``runtime.devices.lakibeam.device.feeder``: codec, scan assembly,
  clock mapping, publish on the bus) and the WT61C codec (``drivers.wt61c.Wt61cDecoder``, as the
  ``wt61c`` device feeds it) publishing on the bus;
* ``imu``: the imu task's per-device estimator (:class:`runtime.tasks.imu.ImuState`: mounting, bias,
  attitude, rotation history) -> ``imu.corrected``;
* ``deskew`` + ``match``: :class:`runtime.pipeline2d.Pipeline2D` (the odometry task's and ``scout
  replay``'s pipeline) with the gyro from ``imu.corrected``; a scan waits (at most ``[deskew]
  max_imu_gap``) until gyro samples cover its last beam, since the IMU reading of that instant
  arrives a few ms after the scan's last packet (inputs selected by stamp, not by arrival);
* ``grid``: :class:`runtime.tasks.mapping.builder.OfflineMapper` (the mapper's integration) on every pose;
* ``obstacles``: :class:`runtime.tasks.obstacles.ObstacleMonitor` on every scan.

Real-time factor = seconds of session / seconds of processing. Processing is measured as the process's
CPU time (all threads; what it would take on a dedicated core) and as wall time (which on a shared
machine includes waiting for a CPU); the verdict uses the CPU time. Budget: >= 25× (BRIEF §4: real time
on a Sunrise X3 core, with headroom). The ATE of the trajectory against the walk shows that the
pipeline did its job while being timed.
"""

from __future__ import annotations

# Scout modules are imported inside the functions that use them, on purpose: `scout` imports every
# command and bench module to build its parser, and `scout status` must not pay for numpy, scipy and
# the App (docs/architecture.md, "Where a line belongs").

import argparse
import math
import tempfile
import time
import types
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np

from runtime.bench.yardstick import in_units, measure, plain_log
from runtime.bench._common import check, machine, source_file, verdict
from runtime.commands.common import nonneg_int, positive_float, positive_int

NAME = "pipeline-2d"
BUDGET = "handheld 2D pipeline (WT61C 100 Hz + Lakibeam 1440 beams at 10 Hz: decode, imu, deskew, odometry, grid, obstacles) >= 25x real time on one core"
EXPLICIT_ONLY = False

RTF_BUDGET = 25.0
HOST0 = 1000.0  # host monotonic time of simulated time 0


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=positive_float, default=60.0, help="length of the generated session (s of the walk; past one 53 s lap the walk goes round again)")
    p.add_argument("--config", default=None, metavar="PATH",
                   help="profile to take the settings from (default: config/handheld.toml of the source tree)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="noise seed")
    p.add_argument("--repeat", type=positive_int, default=1, help="timed passes over the session (the median is reported)")


def walk_scenario(seed: int = 0) -> Any:
    """The simulator's handheld walk, looped for sessions longer than one lap (53 s). The looped
    motion ends in the pose it starts in (runtime.sim.trajectory's ``close_heading``): before that,
    the restart snapped the heading by 90° while the emulated gyro saw nothing, and the odometry
    carried on 90° off the ground truth (ATE 0.70 m rmse / 5.15 m max for a 60 s session)."""
    from runtime.settings.sim import SimSettings
    from runtime.sim.scenario import build_scenario

    return build_scenario(SimSettings(motion="handheld", seed=seed, loop_motion=True), t0=0.0)


def generate(seconds: float, seed: int = 0) -> Tuple[List[Tuple[float, str, bytes]], Any]:
    """``[(recv, "imu"|"lidar", bytes)]`` in receive order, and the scenario (ground truth)."""
    from drivers import lakibeam as lk
    from runtime.emulators.lakibeam import LakibeamEmulator
    from runtime.emulators.wt61c import Wt61cEmulator

    sc = walk_scenario(seed)
    out: List[Tuple[float, str, bytes]] = []
    imu = Wt61cEmulator(types.SimpleNamespace(on_data=None), sc, motion_time=lambda t: t, clock=lambda: 0.0, seed=seed)  # type: ignore[arg-type]
    byte_time = 10.0 / 115200  # 8N1
    for k in range(int(seconds * 100)):
        t = k / 100.0
        data = imu.reading(t)
        out.append((HOST0 + t + len(data) * byte_time, "imu", data))
    lid = LakibeamEmulator(sc.world, sc, ("127.0.0.1", 9), frequency=10, resolution=0.25, keep_truth=0,
                           seed=seed, timestamp_start=2**32 - 30_000_000)
    lid.reset_timeline(0.0)
    P = lk.POINTS_PER_PACKET
    p0 = 0
    while True:
        t_last = lid._point_time(p0 + P - 1)
        if t_last >= seconds:
            break
        out.append((HOST0 + t_last + 0.0002, "lidar", lid.packet(p0)))
        p0 += P
    out.sort(key=lambda r: r[0])
    return out, sc


class Handheld2D:
    """The pipeline's pieces wired as the handheld service wires them, fed synchronously."""

    def __init__(self, cfg: Any) -> None:
        from drivers import wt61c as wt
        from runtime import registry
        from runtime.app import App
        from runtime.devices.base import DeviceContext
        from runtime.pipeline2d import Pipeline2D
        from runtime.tasks.imu import ImuState
        from runtime.tasks.mapping.builder import OfflineMapper
        from runtime.tasks.obstacles import ObstacleMonitor

        self.app = App(cfg)
        devs = cfg.enabled_devices()
        imu_name = next(n for n, d in devs.items() if d.type_name == "wt61c")
        lidar_name = next(n for n, d in devs.items() if d.type_name == "lakibeam")
        self.imu_ctx = DeviceContext(self.app, imu_name, devs[imu_name])
        self.lidar_ctx = DeviceContext(self.app, lidar_name, devs[lidar_name])
        self.lidar_feed = registry.device("lakibeam").feeder(self.lidar_ctx)
        icfg = devs[imu_name]
        self.imu_dec = wt.Wt61cDecoder(imu_name, icfg.frame, icfg.baud)
        bus = self.app.bus
        depth = cfg.bus.sensor_depth
        self.imu_sub = bus.subscribe("imu", "imu-task", depth=cfg.imu.depth, policy="latest")
        self.corr_sub = bus.subscribe("imu.corrected", "odometry", depth=max(depth, 64), policy="latest")
        self.scan_sub = bus.subscribe("scan", "odometry", depth=depth, policy="latest")
        self.obs_sub = bus.subscribe("scan", "obstacles", depth=depth, policy="latest")
        self.imu_state = ImuState(self.app)
        self.pipe = Pipeline2D(cfg.odometry, cfg.deskew)
        self.mapper = OfflineMapper(cfg.mapping)
        self.monitor = ObstacleMonitor(cfg.obstacles)
        self.t: Dict[str, float] = {k: 0.0 for k in ("decode", "imu", "pipeline", "grid", "obstacles")}
        self.poses: List[Tuple[float, np.ndarray]] = []
        self.levels: Dict[str, int] = {}
        #: scans waiting for the gyro to cover their last beam (selection by stamp, not arrival)
        self.pending: List[Any] = []
        self.imu_wait = float(cfg.deskew.max_imu_gap)
        self.last_gyro = -math.inf
        self.held = 0

        def on_registered(reg: Any) -> None:
            c0 = time.process_time()
            self.mapper.add(reg)
            self.t["grid"] += time.process_time() - c0

        self.pipe.on_registered.append(on_registered)
        # the pipeline's own stage timings are wall clock; the budget table wants CPU per part
        self.parts: Dict[str, float] = {"deskew": 0.0, "match": 0.0}
        self.pipe._deskew = self._cpu_timed("deskew", self.pipe._deskew)  # type: ignore[method-assign]
        self.pipe.odometry.update = self._cpu_timed("match", self.pipe.odometry.update)  # type: ignore[method-assign]

    def _cpu_timed(self, part: str, fn: Any) -> Any:
        """``fn`` with its CPU time added to ``self.parts[part]`` (bench instrumentation only)."""
        def timed(*args: Any, **kwargs: Any) -> Any:
            c0 = time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                self.parts[part] += time.process_time() - c0
        return timed

    def feed(self, recv: float, kind: str, data: bytes) -> None:
        t = self.t
        c0 = time.process_time()
        if kind == "imu":
            for s in self.imu_dec.feed(data, recv):
                self.imu_ctx.publish("imu", s)
        else:
            self.lidar_feed(data, recv, "")
        c1 = time.process_time()
        t["decode"] += c1 - c0
        out = self.app.bus.topic("imu.corrected")
        for msg in self.imu_sub.drain():
            out.publish(self.imu_state.track(msg.device).process(msg, recv))
        c2 = time.process_time()
        t["imu"] += c2 - c1
        for s in self.corr_sub.drain():
            self.pipe.add_imu(s.stamp, s.gyro[2])
            self.last_gyro = s.stamp
        self.pending += self.scan_sub.drain()
        self._process_pending(recv)
        c4 = time.process_time()
        for scan in self.obs_sub.drain():
            st = self.monitor.process(scan, "forward", recv)
            if st is not None:
                self.levels[st.level] = self.levels.get(st.level, 0) + 1
        t["obstacles"] += time.process_time() - c4

    def finish(self) -> None:
        """End of input: the scans still waiting for gyro samples are processed as they are."""
        self._process_pending(math.inf)

    def _process_pending(self, recv: float) -> None:
        t = self.t
        while self.pending:
            scan = self.pending[0]
            end = scan.stamp + (float(np.max(scan.time_offsets)) if scan.time_offsets.size else 0.0)
            if self.last_gyro < end and recv - scan.recv < self.imu_wait:
                break  # the samples that cover this scan's last beams are still on the wire
            if self.last_gyro < end:
                self.held += 1  # waited long enough: deskew falls back to constant velocity
            self.pending.pop(0)
            g0 = t["grid"]
            c3 = time.process_time()
            pe = self.pipe.process(scan)
            t["pipeline"] += time.process_time() - c3 - (t["grid"] - g0)  # the grid hook is timed on its own
            if pe is not None:
                self.poses.append((scan.stamp, pe.pose.copy()))


def _accuracy(h: Handheld2D, sc: Any) -> Dict[str, Any]:
    from algos import metrics

    if len(h.poses) < 3:
        return {"poses": len(h.poses)}
    st = np.array([p[0] for p in h.poses])
    P = np.array([p[1] for p in h.poses])
    # the scan stamps are host times; the scan's time on the walk is stamp - HOST0 (clock mapping aside)
    gt = np.array([sc.pose_at(float(t - HOST0)) for t in st])
    a = metrics.ate(st, P, st, gt)
    return {"poses": int(st.size), "ate_rmse_m": round(float(a["rmse"]), 4), "ate_max_m": round(float(a.get("max", math.nan)), 4)}


def run(args: argparse.Namespace) -> Dict[str, Any]:
    from runtime import config as config_mod

    seconds = float(getattr(args, "seconds", 60.0))
    cfg = config_mod.load(getattr(args, "config", None) or source_file("config/handheld.toml", "--config PATH"))
    t0 = time.perf_counter()
    stream, sc = generate(seconds, int(getattr(args, "seed", 0)))
    gen_s = time.perf_counter() - t0
    passes = []
    last: Any = None
    beside = _yardstick_beside(getattr(args, "yardstick", None))
    units: List[float] = []
    for _ in range(max(1, int(getattr(args, "repeat", 1)))):
        unit_ms = beside() if beside is not None else None
        h = Handheld2D(cfg)
        c0, w0 = time.process_time(), time.perf_counter()
        for recv, kind, data in stream:
            h.feed(recv, kind, data)
        h.finish()
        passes.append((time.process_time() - c0, time.perf_counter() - w0, h))
        if unit_ms:
            units.append(passes[-1][0] / max(h.pipe.counters["scans"], 1) * 1e3 / unit_ms)
    passes.sort(key=lambda p: p[0])
    cpu, wall, last = passes[len(passes) // 2]
    pipe = last.pipe
    rtf_cpu = seconds / cpu
    rtf_wall = seconds / wall
    n_scans = pipe.counters["scans"]
    return {
        "budget_rtf": RTF_BUDGET,
        "rtf_cpu": round(rtf_cpu, 1),
        "rtf_wall": round(rtf_wall, 1),
        "verdict": verdict(rtf_cpu, RTF_BUDGET, higher_is_better=True),
        "session_s": seconds,
        "processing_cpu_s": round(cpu, 3),
        "processing_wall_s": round(wall, 3),
        "cpu_ms_per_scan_total": round(cpu / max(n_scans, 1) * 1e3, 3),
        "cpu_s_by_stage": {k: round(v, 3) for k, v in last.t.items()},
        "cpu_ms_per_scan_by_stage": {k: round(v / max(n_scans, 1) * 1e3, 3) for k, v in last.t.items()},
        "pipeline_stages_ms": pipe.timing_summary(),
        "cpu_ms_per_scan_in_pipeline": {k: round(v / max(n_scans, 1) * 1e3, 3) for k, v in last.parts.items()},
        "inputs": {
            "imu_readings": sum(1 for r in stream if r[1] == "imu"),
            "lidar_packets": sum(1 for r in stream if r[1] == "lidar"),
            "scans": n_scans,
            "beams_per_scan": int(last.lidar_feed.assembler.n),
        },
        "pipeline": {
            "counters": dict(pipe.counters),
            "odometry": dict(pipe.odometry.counters),
            "grid_scans": last.mapper.grid.stats.scans,
            "scans_without_gyro_cover": last.held,
            "obstacle_levels": last.levels,
            "lakibeam": last.lidar_feed.assembler.counters(),
        },
        "accuracy_vs_walk": _accuracy(last, sc),
        "generate_s (not timed)": round(gen_s, 2),
        "passes": [{"cpu_s": round(c, 3), "wall_s": round(w, 3)} for c, w, _ in passes],
        **({"units_per_pass_interleaved": [round(u, 2) for u in units],
            "units_interleaved": round(float(np.median(units)), 2)} if units else {}),
        "machine": machine(),
    }


def checks(fig: Dict[str, Any]) -> List[Dict[str, Any]]:
    return [
        # with the yardstick the budget is judged in its units (the same 25x, normalised to the
        # machine: issue 15); without it, on this machine's own speed
        check("real-time factor (CPU time)", fig.get("rtf_cpu"), "x",
              **({} if fig.get("yardstick") else {"limit": RTF_BUDGET, "higher_is_better": True})),
        check("real-time factor (wall time)", fig.get("rtf_wall"), "x"),
        check("CPU per scan, all stages", fig.get("cpu_ms_per_scan_total"), "ms"),
        _units_row(fig),
        *stage_rows(fig),
    ]


def stage_budget(fig: Dict[str, Any]) -> List[Tuple[str, float]]:
    """CPU ms per scan by stage, the pipeline stage split into its deskew, matching (odometry step:
    ICP, keyframes, revisits) and the rest (points, rebinning, the registered message): where the
    time goes, for issue 15's per-stage budget table."""
    by = dict(fig.get("cpu_ms_per_scan_by_stage") or {})
    parts = dict(fig.get("cpu_ms_per_scan_in_pipeline") or {})
    out: List[Tuple[str, float]] = []
    for name, ms in by.items():
        if name == "pipeline" and parts:
            for k, v in parts.items():
                out.append((f"pipeline: {k}", v))
            out.append(("pipeline: other", max(float(ms) - sum(parts.values()), 0.0)))
        else:
            out.append((name, float(ms)))
    return out


def stage_rows(fig: Dict[str, Any]) -> List[Dict[str, Any]]:
    """One INFO row per stage: ms per scan, with its share of the total and (with a yardstick) units."""
    rows = stage_budget(fig)
    total = sum(v for _, v in rows) or 1.0
    ys = fig.get("yardstick")
    if fig.get("units_interleaved") and fig.get("cpu_ms_per_scan_total"):
        # the unit the interleaved ratio implies, so the stages add up to the budgeted figure
        ys = {"unit_ms": float(fig["cpu_ms_per_scan_total"]) / float(fig["units_interleaved"])}
    out = []
    for name, ms in rows:
        u = in_units(ms, ys)
        label = f"  stage {name} ({100.0 * ms / total:.0f} %" + (f", {u:.2f} u)" if u is not None else ")")
        row = check(label, round(ms, 3), "ms")
        row["units_in_figure"] = True  # (the yardstick line need not repeat them)
        out.append(row)
    return out


#: Issue 15: <= 18 CSM-aces units of CPU per scan (4.0 ms where CSM takes 0.22 ms: real time on an X3
#: core with headroom); the goal is 9.
UNITS_BUDGET = 18.0


def _yardstick_beside(ys: Optional[Dict[str, Any]]) -> Optional[Callable[[], float]]:
    """A function measuring one CSM-aces unit now (one pass of the harness over aces), when ``scout
    bench`` found the harness.

    Why each timed pass gets its own: this VM's speed moved by 1.5x within minutes at a load under 1
    (the same code measured 3.9 and 6.0 ms per scan in consecutive runs, and the yardstick taken once
    before them could not follow), so the ratio is taken pass by pass, each beside a yardstick
    measured right before it, and the budget judges the median ratio."""
    if not ys or not ys.get("harness") or not ys.get("log"):
        return None
    harness = Path(ys["harness"])
    tmp = tempfile.TemporaryDirectory(prefix="scout-csm-")  # lives as long as the function below
    plain = plain_log(Path(ys["log"]), Path(tmp.name))  # expanded once, not before every pass

    def unit_ms(_tmp: Any = tmp) -> float:
        return float(measure(harness, plain, repeat=1)["cpu_ms_per_match"])

    return unit_ms


def _units_row(fig: Dict[str, Any]) -> Dict[str, Any]:
    """The per-scan CPU in yardstick units: budgeted when ``scout bench`` measured the yardstick (the
    median of the per-pass ratios when each pass had its own, see :func:`_yardstick_beside`)."""
    if fig.get("units_interleaved") is not None:
        return check("CPU per scan, CSM-aces units (each pass beside its own yardstick; median)",
                     fig["units_interleaved"], "u", limit=UNITS_BUDGET)
    ys = fig.get("yardstick")
    units = in_units(fig.get("cpu_ms_per_scan_total"), ys)
    if units is None:
        return check("CPU per scan, CSM-aces units (no yardstick in this run)", None, "u")
    return check("CPU per scan, CSM-aces units", units, "u", limit=UNITS_BUDGET)
