"""Helpers shared by the live benchmarks (latency, memory, soak): statistics, probes, the test rig's
world and config, and a description of the machine the figures came from.

Not a benchmark itself (the leading underscore keeps :func:`runtime.registry.bench_modules` from
listing it).
"""

from __future__ import annotations

# Scout modules are imported inside the functions that use them, on purpose: `scout` imports every
# command and bench module to build its parser, and `scout status` must not pay for numpy, scipy and
# the App (docs/architecture.md, "Where a line belongs").

import asyncio
import math
import os
import platform
import random
import sys
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

PROFILE_DIR = Path(__file__).resolve().parents[1] / "sim" / "profiles"
REPO = Path(__file__).resolve().parents[2]


# -- files of the source tree and the shared data (pip installs neither) ---------------------------------


def source_file(rel: str, flag: str) -> Path:
    """A file of the source tree that ``pip install .`` does not install (``config/handheld.toml``):
    from the working directory, else from the checkout this module runs from; otherwise
    FileNotFoundError saying what to pass instead (``flag``)."""
    for base in dict.fromkeys((Path.cwd(), REPO)):
        if (base / rel).is_file():
            return base / rel
    raise FileNotFoundError(f"{rel} is not in the working directory ({Path.cwd()}) nor in a source checkout; "
                            f"run from a Scout checkout or pass {flag}")


def shared_data(rel: str, flag: str) -> Path:
    """A file of the shared data set (``carmen/aces.clf.bz2``): under ``$SCOUT_DATA``, else under
    ``../shared/data`` from the working directory (or from the checkout this module runs from);
    otherwise FileNotFoundError saying exactly what to pass or set."""
    env = os.environ.get("SCOUT_DATA")
    bases = [Path(env)] if env else [Path.cwd().parent / "shared" / "data", REPO.parent / "shared" / "data"]
    for base in dict.fromkeys(bases):
        if (base / rel).is_file():
            return base / rel
    where = f"$SCOUT_DATA={env}" if env else f"{bases[0]} (../shared/data from the working directory)"
    raise FileNotFoundError(f"{rel} of the shared data is not in {where}; pass {flag} or set SCOUT_DATA=DIR "
                            "(the folder holding carmen/)")


# -- statistics ----------------------------------------------------------------------------------------


def pct(xs: Sequence[float], q: float) -> float:
    """The q-th percentile (0..100, linear interpolation); nan for no samples."""
    if len(xs) == 0:
        return math.nan
    return float(np.percentile(np.asarray(xs, dtype=np.float64), q))


def summary_ms(xs: Sequence[float]) -> Dict[str, Any]:
    """p50/p99/max in ms (from seconds) and the sample count."""
    if len(xs) == 0:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    return {
        "p50": round(pct(xs, 50) * 1e3, 3),
        "p99": round(pct(xs, 99) * 1e3, 3),
        "max": round(max(xs) * 1e3, 3),
        "n": len(xs),
    }


def slope(ts: Sequence[float], ys: Sequence[float]) -> float:
    """Least-squares slope dy/dt (nan with fewer than 3 points)."""
    if len(ts) < 3:
        return math.nan
    t = np.asarray(ts, dtype=np.float64)
    y = np.asarray(ys, dtype=np.float64)
    t = t - t.mean()
    d = float(np.dot(t, t))
    return float(np.dot(t, y - y.mean()) / d) if d > 0 else math.nan


# -- probes --------------------------------------------------------------------------------------------


class LagProbe:
    """The loop-stall measurement of :class:`runtime.loop.StallProbe` (how late a periodic timer runs),
    keeping every sample with its time so that windows (the first and last minute of a soak) can be
    compared. ``samples`` is a list of ``(host time, lag s, cpu wait s)``; :meth:`take` empties it.

    ``cpu wait`` is how long the loop's thread was runnable but waiting for a CPU since the previous
    tick (the kernel's run-queue delay, /proc/thread-self/schedstat; 0 where unavailable). On a machine
    shared with other work a late timer is often not the loop's fault: ``lag - cpu wait`` (at least 0)
    is the stall the loop itself caused, approximately (the wait may have fallen anywhere in the tick).
    """

    def __init__(self, interval: float = 0.05) -> None:
        self.interval = interval
        self.samples: List[Tuple[float, float, float]] = []

    async def run(self) -> None:
        due = time.monotonic() + self.interval
        wait0 = run_queue_wait()
        while True:
            await asyncio.sleep(max(0.0, due - time.monotonic()))
            now = time.monotonic()
            wait1 = run_queue_wait()
            self.samples.append((now, max(0.0, now - due), max(0.0, wait1 - wait0)))
            wait0 = wait1
            due += self.interval
            if due < now:
                due = now + self.interval

    def take(self) -> List[Tuple[float, float, float]]:
        out, self.samples = self.samples, []
        return out

    @staticmethod
    def lags(samples: Sequence[Tuple[float, float, float]]) -> List[float]:
        return [s[1] for s in samples]

    @staticmethod
    def own_lags(samples: Sequence[Tuple[float, float, float]]) -> List[float]:
        return [max(0.0, s[1] - s[2]) for s in samples]


def run_queue_wait() -> float:
    """Seconds this thread has spent runnable but not running (waiting for a CPU), or 0.0."""
    try:
        with open("/proc/thread-self/schedstat", "rb") as f:
            return int(f.read().split()[1]) * 1e-9
    except (OSError, ValueError, IndexError):
        return 0.0


def proc_memory(pid: Optional[int] = None) -> Dict[str, float]:
    """``rss_mb`` (VmRSS) and ``peak_mb`` (VmHWM) of a process from /proc (MiB); empty if gone."""
    path = f"/proc/{pid if pid is not None else 'self'}/status"
    out: Dict[str, float] = {}
    try:
        with open(path) as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    out["rss_mb"] = int(line.split()[1]) / 1024.0
                elif line.startswith("VmHWM:"):
                    out["peak_mb"] = int(line.split()[1]) / 1024.0
    except OSError:
        return {}
    return out


# -- addresses -----------------------------------------------------------------------------------------


#: UDP ports the twins bind on their loopback address: the Lakibeam1's source port and the Mid-360's
#: command, point and IMU ports (runtime.devices.lakibeam/livox config defaults)
TWIN_PORTS = (2368, 56100, 56300, 56400)


def private_loopback(salt: int = 0, ports: Sequence[int] = TWIN_PORTS, tries: int = 64) -> str:
    """A 127.x.y.z address (all of 127/8 is loopback on Linux) on which the twins' fixed ports are
    free now, for a bench, a test or ``scout demo`` running beside others on the same machine.

    Why: the twins send from the sensors' real source ports, so two of them on one address collide
    (two demos both on 127.0.0.2: the second one's Lakibeam twin could not bind 2368 and its demo
    mapped nothing). A random address, probed by binding each port; ``salt`` keeps the addresses of
    one rig's twins apart. The last one tried when no probe succeeds (the bind error names it)."""
    import socket

    r = random.Random(os.getpid() * 7919 + salt + int(time.time() * 1000))
    ip = "127.0.0.2"
    for _ in range(tries):
        ip = f"127.{r.randint(64, 250)}.{r.randint(1, 250)}.{r.randint(2, 250)}"
        socks: List[socket.socket] = []
        try:
            for port in ports:
                sk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(sk)
                sk.bind((ip, port))
            return ip
        except OSError:
            continue
        finally:
            for sk in socks:
                sk.close()
    return ip


# -- the rover rig: a pop-up obstacle in front of the driving rover -------------------------------------


class PopupWorld:
    """A world that, on a fixed schedule of ``clock`` (host time by default; soak-offline passes
    simulated time), has a panel standing across the rover's path.

    The panel (``width`` m wide, perpendicular to the heading) is ``distance`` m ahead of base_link,
    attached to the rover (someone stepping in front of it), present for ``on`` s of every ``period`` s.
    Everything else is the wrapped :class:`runtime.sim.world.World` (``segments``, ``heights``, ...
    are forwarded), so the Mid-360 twin, which casts against the segments, sees the building but not
    the panel; the Lakibeam twin calls :meth:`raycast` and sees both.
    """

    def __init__(
        self,
        base: Any,
        pose_now: Callable[[], Tuple[float, float, float]],
        distance: float = 0.55,
        width: float = 0.6,
        period: float = 1.2,
        on: float = 0.6,
        t0: Optional[float] = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.base = base
        self.pose_now = pose_now
        self.clock = clock
        self.distance = distance
        self.width = width
        self.period = period
        self.on = on
        self.t0 = clock() if t0 is None else t0
        self.appearances = 0
        self._was_on = False

    def __getattr__(self, name: str) -> Any:  # segments, heights, route, bounds, waypoints, ...
        return getattr(self.base, name)

    def active(self, now: Optional[float] = None) -> bool:
        now = self.clock() if now is None else now
        on = ((now - self.t0) % self.period) < self.on
        if on and not self._was_on:
            self.appearances += 1
        self._was_on = on
        return on

    def panel(self) -> np.ndarray:
        """The panel's end points [x0, y0, x1, y1] in the world now."""
        x, y, yaw = self.pose_now()
        c, s = math.cos(yaw), math.sin(yaw)
        cx, cy = x + c * self.distance, y + s * self.distance
        h = self.width / 2
        return np.array([cx - s * h, cy + c * h, cx + s * h, cy - c * h])

    def raycast(self, origin_xy: Sequence[float], angles_world: np.ndarray, max_range: float = math.inf,
                z: Optional[float] = None) -> np.ndarray:
        r = self.base.raycast(origin_xy, angles_world, max_range, z=z)
        if not self.active():
            return r
        return np.minimum(r, ray_segment(origin_xy, np.asarray(angles_world, dtype=np.float64), self.panel(), max_range))


def ray_segment(origin: Sequence[float], angles: np.ndarray, seg: np.ndarray, max_range: float = math.inf) -> np.ndarray:
    """Distance along each ray from ``origin`` to one segment (+inf where it misses)."""
    ox, oy = float(origin[0]), float(origin[1])
    dx, dy = np.cos(angles), np.sin(angles)
    ex, ey = seg[2] - seg[0], seg[3] - seg[1]
    wx, wy = seg[0] - ox, seg[1] - oy
    den = dx * ey - dy * ex
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (wx * ey - wy * ex) / den
        u = (wx * dy - wy * dx) / den
    hit = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1) & (t <= max_range)
    return np.where(hit, t, np.inf)


#: The soak's halting obstacles: the first 5 s into each lap, then one every 7 s, each standing 2 s
#: (the demo's defaults, 12/15/4 s, give too few obstacle events per minute for a per-minute p99).
HALT_SPACING = {"obstacle_first": 5.0, "obstacle_every": 7.0, "obstacle_hold": 2.0}


def rover_sim_settings(seed: int = 0, halts: int = 0) -> Any:
    """The rover drive, looping; with ``halts`` world-fixed obstacles per lap at :data:`HALT_SPACING`."""
    from runtime.settings.sim import SimSettings

    extra = dict(HALT_SPACING, obstacles=halts) if halts else {}
    return SimSettings(motion="rover", seed=seed, loop_motion=True, **extra)  # type: ignore[arg-type]


def rover_scenario(period: float, on: float, seed: int = 0, distance: float = 0.55, halts: int = 0) -> Any:
    """The rover demo's scenario (its drive through the default building, looping) with the pop-up
    obstacle of :class:`PopupWorld` in its world, or with ``halts`` > 0 instead, that many world-fixed
    obstacles per lap that the scripted rover halts for (``[sim] obstacles`` of the demo)."""
    from runtime.sim.scenario import build_scenario

    sc = build_scenario(rover_sim_settings(seed, halts))
    if not halts:
        sc.world = PopupWorld(sc.world, lambda: sc.pose_at(sc.now()), distance=distance, period=period, on=on)
    return sc


# -- config ----------------------------------------------------------------------------------------------


def profile_dict(name: str) -> Dict[str, Any]:
    """A packaged demo profile (runtime/sim/profiles/NAME.toml) as a plain dict to adapt."""
    from runtime import config as config_mod

    return config_mod.tomllib.loads((PROFILE_DIR / f"{name}.toml").read_text())


def livox_emulator_table(device_ip: str) -> Dict[str, Any]:
    """A Mid-360 twin at full rate (200 000 points/s, 200 Hz IMU) on a private loopback address, with
    the real driver against it (any free host ports, told to the twin by the control start-up)."""
    return {
        "type": "livox-emulator",
        "host": "127.0.0.1",
        "device_ip": device_ip,
        "port": 0,
        "imu_port": 0,
        "cmd_port": 0,
        "push_port": 0,
        "data_type": 1,
        "pattern": "non-repetitive",
        "imu": True,
        "mount_xyz": [0.0, 0.0, 0.25],
        "base_height": 0.1,
    }


def rover_rig_config(tmp: Path, mid360: bool = True, mapping: bool = True, loop: str = "auto") -> Any:
    """The rover demo profile made private to this run (socket, maps folder, free ports, own loopback
    addresses) plus, with ``mid360``, a Mid-360 twin at full rate."""
    from runtime import config as config_mod

    data = profile_dict("rover")
    data.setdefault("control", {})["socket"] = str(tmp / "scout-bench.sock")
    data.setdefault("mapping", {})["maps_dir"] = str(tmp / "maps")
    data.setdefault("runtime", {})["loop"] = loop
    data.setdefault("logging", {})["level"] = "warning"
    lid = data["devices"]["lidar"]
    lid["port"] = 0
    lid["device_ip"] = private_loopback(1)
    lid.setdefault("emulator", {})["source_port"] = 0
    lid.setdefault("http", {})["enabled"] = False
    if mid360:
        data["devices"]["mid360"] = livox_emulator_table(private_loopback(2))
    # only the Lakibeam counts for the drive decision: the figure is the Lakibeam's chain
    data.setdefault("obstacles", {})["sources"] = ["lidar"]
    if not mapping:
        data["mapping"]["enabled"] = False
    return config_mod.parse(data, source="bench rover rig")


def free_udp_port() -> int:
    """A UDP port free on 127.0.0.1 now (the twin is told to send there, the driver binds it)."""
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
    finally:
        s.close()


def real_device_tables(ep: Dict[str, Any]) -> Dict[str, Dict[str, Any]]:
    """``[devices.*]`` tables with the real driver types against the twins of :mod:`runtime.bench._twins`
    (``ep`` = the endpoints it printed)."""
    out: Dict[str, Dict[str, Any]] = {}
    if "wt61c" in ep:
        out["imu"] = {"type": "wt61c", "port": ep["wt61c"], "baud": 115200}
    if "lakibeam" in ep:
        out["lidar"] = {
            "type": "lakibeam",
            "host": "127.0.0.1",
            "port": ep["lakibeam"]["dest_port"],
            "device_ip": ep["lakibeam"]["ip"],
            "frequency": 10,
            "resolution": 0.25,
            "http": {"enabled": False},
        }
    if "arduino" in ep:
        out["motor"] = {"type": "arduino", "port": ep["arduino"], "boot_wait": 0.5, "heartbeat_period": 0.25}
    if "livox" in ep:
        out["mid360"] = {
            "type": "livox",
            "host": "127.0.0.1",
            "device_ip": ep["livox"]["ip"],
            "port": 0,
            "imu_port": 0,
            "cmd_port": 0,
            "push_port": 0,
            "mount_xyz": [0.0, 0.0, 0.25],
        }
    return out


def rover_real_config(tmp: Path, ep: Dict[str, Any], mapping: bool = True, loop: str = "auto",
                      lio: str = "") -> Any:
    """The rover demo profile's tasks with the real drivers against the twins process; ``lio``
    ("thread" or "process", the ``[lio] worker``): with the 3D odometry task on the Mid-360 (the
    profile's ``[lio]``, switched on, and the Mid-360's IMU)."""
    from runtime import config as config_mod

    data = profile_dict("rover")
    data.pop("sim", None)
    data["devices"] = real_device_tables(ep)
    data.setdefault("control", {})["socket"] = str(tmp / "scout-bench.sock")
    data.setdefault("mapping", {})["maps_dir"] = str(tmp / "maps")
    data.setdefault("runtime", {})["loop"] = loop
    data.setdefault("logging", {})["level"] = "warning"
    data.setdefault("obstacles", {})["sources"] = ["lidar"]
    if not mapping:
        data["mapping"]["enabled"] = False
    if lio and "mid360" in data["devices"]:
        data["lio"] = dict(data.get("lio", {}), enabled=True, worker=lio)
        data["devices"]["mid360"]["imu"] = True
    return config_mod.parse(data, source="bench rover rig (twins in their own process)")


def to_toml(data: Dict[str, Any]) -> str:
    """A TOML document for the plain config dicts built here (scalars, lists, nested tables)."""
    import json

    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        raise TypeError(f"cannot write {type(v).__name__} to TOML")

    lines: List[str] = []

    def table(prefix: str, d: Dict[str, Any]) -> None:
        scalars = [(k, v) for k, v in d.items() if not isinstance(v, dict)]
        subs = [(k, v) for k, v in d.items() if isinstance(v, dict)]
        if prefix and (scalars or not subs):
            lines.append(f"[{prefix}]")
        for k, v in scalars:
            lines.append(f"{k} = {val(v)}")
        if prefix and scalars:
            lines.append("")
        for k, v in subs:
            table(f"{prefix}.{k}" if prefix else k, v)

    table("", data)
    return "\n".join(lines) + "\n"


# -- the machine -----------------------------------------------------------------------------------------


def machine() -> Dict[str, Any]:
    """Where the figures came from: CPU model and count, Python, numpy, the event loop available."""
    model = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        import uvloop  # type: ignore[import-not-found]

        uv = uvloop.__version__
    except ImportError:
        uv = None
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = None
    return {
        "cpu": model,
        "cpus": os.cpu_count(),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "uvloop": uv,
        "load_avg": load,
        "openblas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
    }


def verdict(value: Optional[float], budget: float, higher_is_better: bool = False) -> str:
    """``pass`` / ``FAIL`` / ``n/a`` for a measured figure against its budget."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    ok = value >= budget if higher_is_better else value <= budget
    return "pass" if ok else "FAIL"


# -- the shape every benchmark reports in: figures beside budgets, one verdict each ----------------------
#
# A benchmark module's ``run(args)`` returns its figures (a dict, as detailed as it likes) and its
# ``checks(figures)`` turns them into rows made with :func:`check`; :func:`run_bench` wraps both in
# the one envelope ``scout bench`` prints (a table, or JSON with --json) and judges (--strict).

PASS, FAIL, INFO, NA, ERROR = "PASS", "FAIL", "INFO", "N/A", "ERROR"
#: The overall verdict is the first of these that any row has (INFO: figures without a budget).
_RANK = (ERROR, FAIL, NA, PASS, INFO)


def check(figure: str, value: Any, unit: str = "", *, limit: Optional[float] = None, higher_is_better: bool = False,
          budget: str = "", ok: Optional[bool] = None) -> Dict[str, Any]:
    """One row: ``figure`` measured as ``value`` ``unit`` against its budget.

    With ``limit`` the verdict is computed (``value <= limit``, or ``>=`` with ``higher_is_better``)
    and the budget text written from it; with ``ok`` the benchmark judged it itself (``budget`` says
    the rule, e.g. the soak's "<= first + tolerance"); with neither the row is a figure without a
    budget (INFO). A budgeted figure that was not measured (None, nan; or ``ok`` None) is N/A, never
    a pass."""
    if limit is not None:
        budget = budget or f"{'>=' if higher_is_better else '<='} {_fmt(limit)}{' ' + unit if unit else ''}"
        v = verdict(value if isinstance(value, (int, float)) else None, limit, higher_is_better)
        result = {"pass": PASS, "FAIL": FAIL}.get(v, NA)
    elif budget and (value is None or ok is None):
        result = NA
    elif ok is not None:
        result = PASS if ok else FAIL
    else:
        result = INFO
    return {"figure": figure, "value": value, "unit": unit, "budget": budget, "verdict": result}


def overall(checks: Sequence[Dict[str, Any]]) -> str:
    """The verdict of a list of rows (:data:`_RANK` order); INFO when nothing has a budget."""
    seen = {c.get("verdict") for c in checks}
    return next((v for v in _RANK if v in seen), INFO)


def run_bench(mod: Any, args: Any) -> Dict[str, Any]:
    """Run one benchmark module; ``{"bench", "budget", "verdict", "checks", "figures"}`` (+ ``error``).
    A benchmark that raises is an ERROR row, so one broken benchmark does not hide the others."""
    env: Dict[str, Any] = {"bench": mod.NAME, "budget": getattr(mod, "BUDGET", "")}
    try:
        figures = mod.run(args)
        ys = getattr(args, "yardstick", None)
        # checks() may budget in CSM-aces units: it sees the run's yardstick beside the figures
        seen = {**figures, "yardstick": ys} if ys and isinstance(figures, dict) else figures
        rows = list(mod.checks(seen)) if hasattr(mod, "checks") else []
    except Exception as e:  # noqa: BLE001 - reported as the benchmark's verdict
        env.update(verdict=ERROR, checks=[], figures={}, error=f"{type(e).__name__}: {e}")
        return env
    env.update(verdict=overall(rows), checks=rows, figures=figures)
    ys = getattr(args, "yardstick", None)
    if ys:
        env["yardstick"] = ys
    return env


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return "-" if math.isnan(v) else f"{v:.4g}" if abs(v) < 1e5 else f"{v:.0f}"
    return "-" if v is None else str(v)


def format_result(env: Dict[str, Any]) -> str:
    """The human table of one benchmark: figure, value, budget, verdict per row, then the verdict."""
    rows = [(c["figure"], _fmt(c["value"]) + (f" {c['unit']}" if c.get("unit") and _fmt(c["value"]) != "-" else ""),
             c.get("budget") or "-", c["verdict"]) for c in env.get("checks", [])]
    lines = [f"== {env['bench']}: {env.get('budget', '')}"]
    if rows:
        w = [max(len(r[i]) for r in rows + [("figure", "value", "budget", "verdict")]) for i in range(3)]
        lines.append(f"   {'figure':<{w[0]}}  {'value':>{w[1]}}  {'budget':<{w[2]}}  verdict")
        lines += [f"   {f:<{w[0]}}  {v:>{w[1]}}  {b:<{w[2]}}  {r}" for f, v, b, r in rows]
    if env.get("error"):
        lines.append(f"   error: {env['error']}")
    ys = env.get("yardstick")
    if ys and ys.get("unit_ms"):
        u = float(ys["unit_ms"])
        ms = [f"{c['figure']} {float(c['value']) / u:.3g}" for c in env.get("checks", [])
              if c.get("unit") == "ms" and not c.get("units_in_figure") and isinstance(c.get("value"), (int, float)) and math.isfinite(c["value"])]
        lines.append(f"   yardstick: 1 unit = CSM {u:.4g} ms/match on aces (this machine x{ys.get('speed_vs_reference')} "
                     "of the 0.22 ms reference)" + (f"; in units: {', '.join(ms)}" if ms else ""))
    lines.append(f"   => {env['verdict']}")
    return "\n".join(lines)
