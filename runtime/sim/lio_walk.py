"""The handheld-3d demo without sockets or a clock: the Mid-360 twin's bytes through the lio task's work.

``scout demo --profile handheld-3d`` scores the 3D odometry live, so its figure depends on how loaded the
host is (frames skipped latest-wins, a starved worker). This module runs the same chain offline and
deterministically: the twin's :class:`runtime.emulators.livox.packets.PacketSource` (same scenario,
world, scan pattern, noise and seed as the demo profile) makes the byte-exact point and IMU packets in
time order, the real :class:`drivers.livox.LivoxDecoder` (configured as the live device) decodes them,
and :class:`runtime.tasks.lio.LioRunner` (what the task runs on its worker) deskews and registers the
clouds. ``keep`` chooses which clouds are registered, so the skip pattern of a loaded live run (the
stamps of its ``trajectory.tum``) or a synthetic one (:func:`latest_wins`) can be replayed exactly, and
``lost`` which point packets never arrive (:func:`starved_twin`: a starved twin's bursts).

The score is the demo's: planar ATE (SE(2) alignment of :func:`algos.metrics.ate`) of the registered
poses against the scenario's ground truth at the frames' stamps, with the truth anchored at the first
pose (the demo's ``ground_truth.tum``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable, Dict, Iterator, List, Optional, Tuple, Union

import msgspec
import numpy as np

from algos import se2
from algos.metrics import ate
from drivers import livox_control as lc
from runtime.devices.livox.pipeline import _make_decoder
from runtime.devices.livox.twin import emulator_options
from runtime.emulators.livox.geometry import IMU_PERIOD_NS, PACKET_PERIOD_NS
from runtime.emulators.livox.packets import PacketSource
from runtime.messages import ImuSample, PointCloud
from runtime.sim.scenario import Scenario, build_scenario
from runtime.tasks.lio import LioRunner, frame_end

#: Receive time after the packet's last point (loopback): the decoder's clock mapping needs recv >= stamp.
LATENCY = 3e-4

#: Point packets built per call (the emulator's chunk: bounded memory).
CHUNK = 64


def twin_stream(cfg: Any, duration: float, device: str = "mid360",
                lost: Optional[Callable[[float], bool]] = None) -> Iterator[Union[ImuSample, PointCloud]]:
    """The decoded messages of the profile's Mid-360 twin over ``duration`` simulated seconds, in the
    order the live driver would publish them (IMU packets interleaved by time with the point packets).
    ``cfg``: a parsed config with ``[devices.<device>]`` a ``livox-emulator`` and ``[sim]``; simulated
    time is the host time (the scenario starts at 0, speed 1). ``lost(t)``: the point packet sent at
    ``t`` never arrives (a twin behind its backlog bound, or a socket buffer overrun, on a loaded
    host: the frames around it come out partial)."""
    sc = scenario(cfg)
    dev = cfg.devices[device]
    src = PacketSource(emulator_options(dev), sc.world, sc)
    dec = _make_decoder(SimpleNamespace(name=device, config=dev))  # type: ignore[arg-type]
    period, imu_period = PACKET_PERIOD_NS * 1e-9, IMU_PERIOD_NS * 1e-9
    total = int(duration / period)
    t_imu, n = 0.0, 0
    while n < total:
        k = min(CHUNK, total - n)
        t_first = n * period
        # the data type and pattern the driver configures the twin with
        pkts = src.point_packets(t_first, k, dev.data_type, lc.PATTERNS[dev.pattern])
        for i, pkt in enumerate(pkts):
            t_sent = t_first + (i + 1) * period
            while t_imu <= t_sent:
                yield from _data(dec.feed(src.imu_packet(t_imu), t_imu + LATENCY))
                t_imu += imu_period
            if lost is None or not lost(t_sent):
                yield from _data(dec.feed(pkt, t_sent + LATENCY))
        n += k
    yield from _data(dec.flush())


def _data(out: List[Any]) -> List[Union[ImuSample, PointCloud]]:
    """The data messages of a decoder's output (notices are the live device's log lines)."""
    return [m for m in out if isinstance(m, (ImuSample, PointCloud))]


def scenario(cfg: Any) -> Scenario:
    """The demo's scenario for ``cfg`` (``[sim]``), started at host time 0."""
    return build_scenario(cfg.sim, t0=0.0)


@dataclass
class WalkResult:
    """One offline run: the runner, the registered frames' stamps and planar poses, the truth there."""

    runner: LioRunner
    stamps: np.ndarray
    poses: np.ndarray  # (N, 3) x y yaw
    truth: np.ndarray  # (N, 3) x y yaw, anchored at the first pose
    clouds: int = 0
    score: Dict[str, float] = field(default_factory=dict)


def run_walk(cfg: Any, duration: float, keep: Optional[Callable[[int, float], bool]] = None,
             lio: Optional[Any] = None, lost: Optional[Callable[[float], bool]] = None) -> WalkResult:
    """Register the twin's clouds over ``duration`` s with ``lio`` (default ``cfg.lio``); ``keep(i,
    t_ref)`` (cloud index, its last point's time) says which clouds are registered (default all: a
    host that keeps up); ``lost`` as for :func:`twin_stream`. Returns the trajectory and its planar
    ATE against the ground truth."""
    runner = LioRunner(lio if lio is not None else cfg.lio, cfg.mapping)
    sc = scenario(cfg)
    stamps: List[float] = []
    poses: List[List[float]] = []
    clouds = 0
    for m in twin_stream(cfg, duration, lost=lost):
        if isinstance(m, ImuSample):
            runner.add_imu(m)
            continue
        clouds += 1
        t_ref = frame_end(m)
        if keep is not None and not keep(clouds - 1, t_ref):
            continue
        f = runner.process(m)
        if f is None:
            continue
        stamps.append(f.stamp)
        poses.append([float(f.pose[0, 3]), float(f.pose[1, 3]), math.atan2(f.pose[1, 0], f.pose[0, 0])])
    st, ps = np.asarray(stamps), np.asarray(poses).reshape(-1, 3)
    truth = anchored_truth(sc, st, ps)
    res = WalkResult(runner, st, ps, truth, clouds)
    if st.size >= 2:
        a = ate(st, ps, st, truth, 0.02)
        res.score = {"ate_rmse_m": float(a["rmse"]), "ate_max_m": float(a["max"]), "poses": int(a["matched"])}
    return res


def anchored_truth(sc: Scenario, stamps: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """The scenario's planar poses at ``stamps`` in the odometry's frame (anchored at the first pose,
    as the demo's ``ground_truth.tum``)."""
    if stamps.size == 0:
        return np.zeros((0, 3))
    world = sc.poses_at(stamps)
    world_from_map = se2.compose(world[0], se2.inverse(poses[0]))
    return se2.compose(np.broadcast_to(se2.inverse(world_from_map), world.shape), world)


def keep_stamps(trajectory_tum: Union[str, Path], ground_truth_world_tum: Union[str, Path],
                tolerance: float = 0.03) -> Callable[[int, float], bool]:
    """``keep`` for :func:`run_walk` that registers the clouds a live demo registered: the stamps of its
    ``trajectory.tum``, moved to simulated time by its ``ground_truth_world.tum`` (whose first row is
    simulated time 0)."""
    from drivers.formats.poses3d import read_tum3d  # noqa: PLC0415 - the file readers only here

    st, _ = read_tum3d(str(trajectory_tum))
    g0 = float(np.loadtxt(str(ground_truth_world_tum), comments="#", ndmin=2)[0, 0])
    sim = np.sort(st - g0)

    def keep(i: int, t_ref: float) -> bool:
        j = int(np.searchsorted(sim, t_ref))
        near = [abs(sim[k] - t_ref) for k in (j - 1, j) if 0 <= k < sim.size]
        return bool(near) and min(near) <= tolerance

    return keep


def starved_twin(seed: int = 0, run: float = 0.061, ticks: Tuple[float, float] = (0.07, 0.2),
                 start: float = 0.0) -> Callable[[float], bool]:
    """``lost`` for :func:`run_walk`: the point packets a starved twin never sends (issue 17, measured
    live beside two CPU hogs). Starved, the twin's tick comes every 0.07-0.2 s (seeded), sends at most
    its burst (128 packets: ``run`` = 61 ms of the stream) and skips the rest of its backlog beyond
    1 s, so from ``start`` on the stream is a 61 ms run of packets per tick and nothing between: the
    frames carry 0-61 % of their points (the live runs: a median of 48-57 %, one in ten below 15 %),
    and no frame of the stream is full any more. (4,096 ticks, about 9 min; every packet after is lost.)"""
    rng = np.random.default_rng(seed)
    n = 4096
    edges = start + np.concatenate([[0.0], np.cumsum(rng.uniform(ticks[0], ticks[1], n))])

    def lost(t: float) -> bool:
        if t < start:
            return False
        k = int(np.searchsorted(edges, t, side="right")) - 1
        return k >= n or t - edges[k] >= run

    return lost


def latest_wins(seed: int = 0, gaps: Tuple[float, float] = (0.1, 0.8),
                long: Tuple[float, float, float] = (0.1, 0.8, 2.0),
                start: float = 1.5) -> Callable[[int, float], bool]:
    """``keep`` for :func:`run_walk`: the frames a loaded live task takes (latest wins), seeded: after
    each taken frame the next is the first that ends at least ``gaps`` s later, or with probability
    ``long[0]`` ``long[1:]`` s later (the live runs beside two CPU hogs: median gap 0.3 s, 90 % below
    0.75 s, the longest 1.9 s); every frame before ``start`` (the still start)."""
    rng = np.random.default_rng(seed)
    state = {"next": start}

    def keep(i: int, t_ref: float) -> bool:
        if t_ref < start:
            return True
        if t_ref + 1e-6 < state["next"]:
            return False
        lo, hi = (long[1], long[2]) if rng.uniform() < long[0] else gaps
        state["next"] = t_ref + float(rng.uniform(lo, hi))
        return True

    return keep


def demo_profile_config(profile: str = "handheld-3d", seed: int = 0, loop_motion: bool = False) -> Any:
    """The demo profile's config as ``scout demo`` builds it (paths unused here)."""
    from runtime.commands.demo import demo_config  # noqa: PLC0415 - the demo command module imports lazily

    cfg = demo_config(profile, Path("."), Path("."), 1.0, seed)
    return msgspec.structs.replace(cfg, sim=msgspec.structs.replace(cfg.sim, loop_motion=loop_motion))


__all__ = ["WalkResult", "anchored_truth", "demo_profile_config", "keep_stamps", "latest_wins", "run_walk", "scenario", "starved_twin",
           "twin_stream"]
