"""One simulated world, one scripted motion and one simulated clock, shared by every emulator.

All emulator devices of a process (WT61C, Lakibeam1, Mid-360, Arduino) read their pose and motion from
the same :class:`Scenario`, so the IMU's rotation and the LiDARs' scans agree, and the ground truth
that ``scout demo`` scores against is the trajectory itself. ``scenario_for(app)`` builds it once per
App from the ``[sim]`` config table.

Dynamic obstacles (``[sim] obstacles``, rover drive only): at scheduled times a box appears in front
of the rover, ``obstacle_lead`` seconds before the scripted drive halts ``obstacle_gap`` metres short of
it; it stays ``obstacle_hold`` seconds, goes, and the drive resumes. The drive is scripted, so the rover
halts whatever the runtime commands; what the demo checks is that the decision task slowed and
stopped in time (commands the Arduino twin received, STOP count, latency from appearance to STOP).
Emulators see the obstacles because :attr:`Scenario.world` is a :class:`DynamicWorld` whose ray casts
add the boxes present at the scenario's current time.

Simulated time runs ``speed`` times faster than the host's monotonic clock from ``t0``; sensor
timestamps in the emulators are simulated time, and the host receive times are real, so the drivers'
clock mapping is exercised as on hardware (with speed = 1).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, List, Optional, Sequence, Tuple

import numpy as np

from runtime.sim import world as world_mod
from runtime.sim.trajectory import HandheldWalk, RoverDrive, Trajectory
from runtime.sim.world import World, box_segments

if TYPE_CHECKING:  # pragma: no cover
    from runtime.app import App


@dataclass(frozen=True)
class Obstacle:
    """A square box present from ``appear`` to ``vanish`` (simulated seconds of the motion)."""

    appear: float
    vanish: float
    x: float
    y: float
    yaw: float
    size: float


class DynamicWorld:
    """The static world plus the obstacles present now: ``raycast``/``raycast_batch`` like
    :class:`runtime.sim.world.World` (everything else is the static world's)."""

    def __init__(self, static: Any, obstacles: Sequence[Obstacle], scenario: "Scenario") -> None:
        self.static = static
        self.obstacles = list(obstacles)
        self._scenario = scenario
        self._boxes = [World(box_segments((o.x, o.y), (o.size, o.size), math.degrees(o.yaw)), name="obstacle")
                       for o in self.obstacles]

    def __getattr__(self, name: str) -> Any:
        return getattr(self.static, name)

    def active(self, sim_t: Optional[float] = None) -> List[int]:
        """Indices of the obstacles present at ``sim_t`` (default: now)."""
        sc = self._scenario
        t = sc._motion_t(sc.now() if sim_t is None else sim_t)
        return [i for i, o in enumerate(self.obstacles) if o.appear <= t < o.vanish]

    def raycast(self, origin_xy: Sequence[float], angles_world: np.ndarray, max_range: float = math.inf,
                z: Optional[float] = None) -> np.ndarray:
        out = self.static.raycast(origin_xy, angles_world, max_range, z)
        for i in self.active():
            out = np.minimum(out, self._boxes[i].raycast(origin_xy, angles_world, max_range, z))
        return out

    def raycast_batch(self, origins: np.ndarray, angles: np.ndarray, max_range: float = math.inf,
                      z: Optional[float] = None) -> np.ndarray:
        out = self.static.raycast_batch(origins, angles, max_range, z)
        for i in self.active():
            out = np.minimum(out, self._boxes[i].raycast_batch(origins, angles, max_range, z))
        return out


class Scenario:
    def __init__(self, world: Any, trajectory: Trajectory, speed: float = 1.0, loop_motion: bool = True,
                 t0: Optional[float] = None, seed: int = 0, obstacles: Sequence[Obstacle] = ()) -> None:
        #: the world the emulators cast against (with the obstacles when there are any)
        self.world = DynamicWorld(world, obstacles, self) if obstacles else world
        self.static_world = world
        self.obstacles: List[Obstacle] = list(obstacles)
        self.trajectory = trajectory
        self.speed = float(speed)
        self.loop_motion = loop_motion
        self.t0 = time.monotonic() if t0 is None else t0
        self.seed = seed

    # -- time ---------------------------------------------------------------------------------------
    def now(self) -> float:
        """Simulated seconds since the scenario started."""
        return (time.monotonic() - self.t0) * self.speed

    def host_time(self, sim_t: float) -> float:
        """The host monotonic time at which simulated time ``sim_t`` happens."""
        return self.t0 + sim_t / self.speed

    def _motion_t(self, sim_t: float) -> float:
        d = self.trajectory.duration
        if self.loop_motion and d > 0:
            return sim_t % d
        return min(max(sim_t, 0.0), d)

    # -- motion ---------------------------------------------------------------------------------------
    def pose_at(self, sim_t: float) -> Tuple[float, float, float]:
        return self.trajectory.pose_at(self._motion_t(sim_t))

    def poses_at(self, sim_t: np.ndarray) -> np.ndarray:
        d = self.trajectory.duration
        t = np.mod(sim_t, d) if self.loop_motion and d > 0 else np.clip(sim_t, 0, d)
        return self.trajectory.poses_at(t)

    def motion_at(self, sim_t: float) -> Any:
        return self.trajectory.motion_at(self._motion_t(sim_t))

    def ground_truth(self, until: float, rate: float = 100.0) -> np.ndarray:
        """(N, 4) [sim t, x, y, yaw] from 0 to ``until`` simulated seconds (loops included)."""
        ts = np.arange(0.0, until, 1.0 / rate)
        p = self.poses_at(ts)
        return np.column_stack([ts, p[:, 0], p[:, 1], (p[:, 2] + np.pi) % (2 * np.pi) - np.pi])


def load_world(path: str = "") -> Any:
    if path:
        return world_mod.World.load(path)
    return world_mod.World.default()


def default_waypoints(world: Any, motion: str) -> Sequence[Tuple[float, float]]:
    """The world's own suggested path (``World.waypoints`` if it has one) or a loop inside its bounds."""
    wp = getattr(world, "waypoints", None)
    if wp:
        return [tuple(p) for p in wp]  # type: ignore[misc]
    raise ValueError("the world defines no waypoints: set [sim] waypoints")


def build_scenario(sim_cfg: Any, t0: Optional[float] = None) -> Scenario:
    world = load_world(sim_cfg.world)
    wps = list(sim_cfg.waypoints) or list(default_waypoints(world, sim_cfg.motion))
    traj: Trajectory
    obstacles: List[Obstacle] = []
    # A looped motion must end in the pose it starts in (see waypoint_table's close_heading).
    close = bool(sim_cfg.loop_motion)
    if sim_cfg.motion == "rover":
        n = getattr(sim_cfg, "obstacles", 0)
        if n:
            halts = [(sim_cfg.obstacle_first + k * sim_cfg.obstacle_every, sim_cfg.obstacle_hold) for k in range(n)]
            traj = RoverDrive(wps, stops=halts, close_loop=close)
            obstacles = [_obstacle_ahead(traj, t_halt, hold, sim_cfg) for t_halt, hold in halts
                         if t_halt + hold < traj.duration]
        else:
            traj = RoverDrive(wps, close_loop=close)
    else:
        traj = HandheldWalk(wps, seed=sim_cfg.seed, close_loop=close)
    return Scenario(world, traj, speed=sim_cfg.speed, loop_motion=sim_cfg.loop_motion, t0=t0, seed=sim_cfg.seed,
                    obstacles=obstacles)


def _obstacle_ahead(traj: Trajectory, t_halt: float, hold: float, sim_cfg: Any) -> Obstacle:
    """The box the rover halts for: ``obstacle_gap`` ahead of where it stands during the halt, there
    from ``obstacle_lead`` before the halt until shortly before the drive resumes."""
    x, y, yaw = traj.pose_at(t_halt + hold / 2)
    d = sim_cfg.obstacle_gap + sim_cfg.obstacle_size / 2
    return Obstacle(
        appear=max(0.0, t_halt - sim_cfg.obstacle_lead),
        vanish=t_halt + max(hold - 0.5, hold / 2),
        x=x + d * math.cos(yaw),
        y=y + d * math.sin(yaw),
        yaw=yaw,
        size=sim_cfg.obstacle_size,
    )


def scenario_for(app: "App") -> Scenario:
    """The App's shared scenario, built from ``[sim]`` on first use."""
    if app.sim is None:
        app.sim = build_scenario(app.cfg.sim)
    return app.sim
