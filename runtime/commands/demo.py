"""``scout demo``: the whole runtime against emulated devices in a simulated building.

The emulators (WT61C on a pty, Lakibeam1 and Mid-360 on loopback UDP, Arduino on a pty) speak the real
wire protocols, fed from one shared :class:`runtime.sim.scenario.Scenario`; the runtime reads them
through its real drivers. The demo starts a mapping session, lets the scripted motion run, stops the
session (which saves the map), and prints a summary scored against the simulator's ground truth.
Needs no hardware, no root and no network beyond loopback.
"""

from __future__ import annotations

# Scout modules are imported inside the functions that use them, on purpose: `scout` imports every
# command and bench module to build its parser, and `scout status` must not pay for numpy, scipy and
# the App (docs/architecture.md, "Where a line belongs").

import argparse
import asyncio
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

import msgspec
import numpy as np

from drivers.formats.tum import encode_tum
from runtime.commands.common import Progress, nonneg_int, positive_float

NAME = "demo"
HELP = "run the whole runtime against emulated devices in a simulated world; save a map; print a summary"
DESCRIPTION = __doc__.split("\n\n")[1].replace("\n", " ") if __doc__ else HELP

PROFILE_DIR = Path(__file__).resolve().parents[1] / "sim" / "profiles"

#: Bus deliveries whose age (now - the data's host receive time) the summary reports: the sensor to
#: pose latency (odometry's result reaching the mapper), scan to obstacle state, state to decision.
LATENCY_PATHS = ("scan->odometry", "scan.registered->mapping", "scan->obstacles", "obstacles->decision", "imu.corrected->odometry")


def register(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", metavar="DIR", default="maps", help="folder for the session folder (default: ./maps)")
    p.add_argument("--profile", choices=["handheld", "handheld-3d", "rover"], default="handheld", help="what to simulate")
    p.add_argument("--duration", type=positive_float, default=None, metavar="S",
                   help="simulated seconds to run (default: one pass of the scripted motion, at most 90 s)")
    p.add_argument("--speed", type=positive_float, default=1.0, metavar="N",
                   help="simulated seconds per host second, where the emulators allow it (default 1)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--viz", action="store_true",
                   help="serve the live Foxglove view ([viz] foxglove; needs scout[foxglove]); the URL is printed")
    p.add_argument("--seed", type=nonneg_int, default=0, help="noise/sway seed")
    p.set_defaults(func=main)


def demo_config(profile: str, out: Path, run_dir: Path, speed: float, seed: int) -> Any:
    """The demo's config: the packaged profile with this run's paths filled in."""
    import msgspec

    from runtime import config as config_mod
    from runtime.bench._common import private_loopback

    text = (PROFILE_DIR / f"{profile}.toml").read_text()
    data = config_mod.tomllib.loads(text)
    data.setdefault("control", {})["socket"] = str(run_dir / "scout-demo.sock")
    data.setdefault("mapping", {})["maps_dir"] = str(out)
    sim = data.setdefault("sim", {})
    sim["speed"] = speed
    sim["seed"] = seed
    sim.setdefault("loop_motion", False)
    twin_ip = private_loopback()  # a free one: two demos on one machine must not collide
    for dev in data.get("devices", {}).values():
        if str(dev.get("type", "")).endswith("-emulator") and dev.get("device_ip") == "127.0.0.2":
            dev["device_ip"] = twin_ip  # (the packaged profiles' placeholder)
    cfg = config_mod.parse(data, source=f"demo profile {profile}")
    return msgspec.structs.replace(cfg, source=str(PROFILE_DIR / f"{profile}.toml"))


def main(args: argparse.Namespace) -> int:
    from runtime import log as logsetup
    from runtime import loop as loopmod

    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="scout-demo-") as tmp:
        cfg = demo_config(args.profile, out, Path(tmp), args.speed, args.seed)
        if getattr(args, "viz", False):
            from runtime.tasks import viz

            problem = viz.require()
            if problem:
                print(f"scout demo: {problem}", file=sys.stderr)
                return 2
            cfg = msgspec.structs.replace(cfg, viz=msgspec.structs.replace(cfg.viz, foxglove=True))
            print(f"scout demo: live view on ws://{cfg.viz.host}:{cfg.viz.port} (Foxglove: open connection)", file=sys.stderr)
        logsetup.setup("warning" if not getattr(args, "verbose", 0) else "debug", getattr(args, "verbose", 0))
        summary = loopmod.run(_run(cfg, args), os.environ.get("SCOUT_LOOP") or cfg.runtime.loop)  # type: ignore[arg-type]
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        print(format_summary(summary))
    return 0 if summary.get("ok") else 1


async def _run(cfg: Any, args: argparse.Namespace) -> Dict[str, Any]:
    from runtime.app import App
    from runtime.sim.scenario import build_scenario

    app = App(cfg)
    app.sim = build_scenario(cfg.sim)
    duration = args.duration if args.duration is not None else min(app.sim.trajectory.duration, 90.0)
    result: Dict[str, Any] = {"profile": args.profile, "speed": cfg.sim.speed, "sim_duration_s": duration}
    problems: List[str] = []
    drives: List[Any] = []
    tap_topic(app, "drive", drives)
    cpu0 = _cpu_s()

    async def script() -> None:
        try:
            await _wait_devices(app, timeout=10.0, problems=problems)
            if "map.start" in app.control.handlers:
                await app.control.call("map.start", {})
            t_end = app.sim.host_time(duration)
            progress = Progress.for_stream("auto", "scout demo", smooth=False)
            while time.monotonic() < t_end and not app.stopping.is_set():
                await asyncio.sleep(0.1)
                now = app.sim.now()
                progress.update(now / duration, 0, f"{now:.0f} of {duration:.0f} s simulated")
            progress.close()
            result["status"] = app.status()
            if "map.stop" in app.control.handlers:
                res = await app.control.call("map.stop", {})
                result["map"] = res
        except Exception as e:  # noqa: BLE001 - the demo must report, not hang
            problems.append(f"{type(e).__name__}: {e}")
        finally:
            app.request_stop("demo finished")

    t0 = time.monotonic()
    app.sim.t0 = t0
    started = asyncio.get_running_loop().create_future()
    task: Optional[asyncio.Task] = None

    def ready() -> None:
        nonlocal task
        task = asyncio.ensure_future(script())
        started.set_result(None)

    rc = await app.run(ready=ready)
    if task is not None:
        await task
    result["wall_s"] = round(time.monotonic() - t0, 2)
    result["cpu_s"] = round(_cpu_s() - cpu0, 2)
    result["cpu_share_pct"] = round(100.0 * result["cpu_s"] / result["wall_s"], 1) if result["wall_s"] > 0 else None
    result["exit_code"] = rc
    if app.cfg.enabled_devices() and any(d.type_name == "arduino-emulator" for d in app.cfg.enabled_devices().values()):
        result["drive"] = _drive_stats(app, drives, t0, duration)
    result["problems"] = problems
    result.update(_score(app, result))
    unexplained = {k: v for k, v in (result.get("bus_drops") or {}).items() if k not in result.get("drops_explained", {})}
    result["unexplained_drops"] = unexplained
    result["ok"] = rc == 0 and not problems and bool(result.get("session_dir"))
    return result


def _cpu_s() -> float:
    """CPU seconds (user + system) of this process so far, all threads."""
    t = os.times()
    return t.user + t.system


def tap_topic(app: Any, topic: str, out: List[Any], name: str = "demo-summary") -> None:
    """Keep every message of ``topic`` in ``out`` (a supervised task, so a replay sees its mailbox
    drained and the supervisor cancels it at shutdown)."""
    from runtime.supervisor import ORDER_SERVICE, TaskSpec

    sub = app.bus.subscribe(topic, name, depth=100000, policy="all")

    async def pump(st: Any) -> None:
        try:
            async for m in sub:
                out.append(m)
        finally:
            sub.close()

    app.add_task(TaskSpec(f"{name}-tap-{topic}", pump, order=ORDER_SERVICE))


def _drive_stats(app: Any, drives: List[Any], t0: float, duration: float) -> Dict[str, Any]:
    """What the rover was told and what its motor did: commands, STOPs, time stopped, and for each
    obstacle the time from its appearance to the first slower command and to the first STOP."""

    from runtime.devices.arduino import twin as arduino_dev

    out: Dict[str, Any] = {"commands_published": len(drives)}
    out["stop_commands"] = sum(1 for d in drives if str(d.action).lower() == "stop")
    lat = [d.recv - d.stamp for d in drives if math.isfinite(d.stamp)]
    if lat:
        a = np.asarray(lat) * 1e3
        # DriveCommand.stamp is the perception's stamp, i.e. the scan's first beam: this includes
        # the scan's own duration (0.1 s at 10 Hz) besides processing
        out["scan_stamp_to_command_ms"] = {"p50": round(float(np.percentile(a, 50)), 2),
                                           "p99": round(float(np.percentile(a, 99)), 2),
                                           "max": round(float(a.max()), 2)}
    t_end = app.sim.host_time(duration)
    for name, ctx in app.devices.items():
        emu = arduino_dev.emulator_for(ctx)
        if emu is None:
            continue
        fw = emu.firmware
        lines = [ln for t, ln in fw.received if t0 <= t <= t_end]
        out["motor_lines_received"] = len(lines)
        out["motor_stop_lines"] = sum(1 for ln in lines if ln.strip() == b"STOP")
        # The decision publishes on every obstacle state and on its own tick; the motor link writes a
        # command only when it differs from the last one written and fills each heartbeat period
        # with HEARTBEAT otherwise, so lines received = commands that changed + heartbeats.
        out["motor_heartbeat_lines"] = sum(1 for ln in lines if ln.strip() == b"HEARTBEAT")
        out["motor_command_lines"] = len(lines) - out["motor_heartbeat_lines"]
        out["heartbeat_period_s"] = getattr(ctx.config, "heartbeat_period", None)
        out["watchdog_stops"] = fw.watchdog_stops
        # time the motor was stopped during the run, from its change log
        stopped = 0.0
        state_stop, since = True, t0
        for ch in fw.changes:
            if ch.t < t0:
                state_stop = ch.action == "stop"
                continue
            if ch.t > t_end:
                break
            if state_stop:
                stopped += ch.t - since
            state_stop, since = ch.action == "stop", ch.t
        if state_stop:
            stopped += t_end - since
        out["motor_stopped_s"] = round(stopped, 2)
        out["motor_changes"] = sum(1 for ch in fw.changes if t0 <= ch.t <= t_end)
        break
    obs = []
    sc = app.sim
    for o in getattr(sc, "obstacles", []):
        t_app = sc.host_time(o.appear)
        if t_app > t_end:
            continue
        halt = sc.host_time(o.appear + app.cfg.sim.obstacle_lead)
        before = [d for d in drives if d.recv < t_app]
        cruise = before[-1].speed if before else 0
        after = [d for d in drives if t_app <= d.recv <= sc.host_time(o.vanish)]
        slow = next((d for d in after if d.speed < cruise or str(d.action).lower() == "stop"), None)
        stop = next((d for d in after if str(d.action).lower() == "stop"), None)
        t_crit = _critical_time(app, o)
        obs.append({
            "appeared_s": round(o.appear, 2),
            "slowed_after_ms": round((slow.recv - t_app) * 1e3, 1) if slow else None,
            "stopped_after_ms": round((stop.recv - t_app) * 1e3, 1) if stop else None,
            # reaction latency: from the moment the box is truly inside the CRITICAL zone (ground truth)
            # to the STOP command; includes waiting for the scan that sees it to complete (<= 0.1 s)
            "critical_to_stop_ms": (round((stop.recv - sc.host_time(t_crit)) * 1e3, 1)
                                    if stop is not None and t_crit is not None else None),
            "stopped_before_halt": bool(stop is not None and stop.recv <= halt),
        })
    if obs:
        out["obstacles"] = obs
        out["obstacles_stopped_for"] = sum(1 for o in obs if o["stopped_after_ms"] is not None)
    return out


async def _wait_devices(app: Any, timeout: float, problems: List[str]) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if all(c.health.state == "connected" for c in app.devices.values()):
            return
        await asyncio.sleep(0.05)
    late = [n for n, c in app.devices.items() if c.health.state != "connected"]
    problems.append(f"devices not connected after {timeout:.0f} s: {', '.join(late)}")


def _score(app: Any, result: Dict[str, Any]) -> Dict[str, Any]:
    """ATE/RPE of the saved trajectory against the scenario's ground truth, and the headline rates."""
    out: Dict[str, Any] = {}
    st = result.get("status") or {}
    out["devices"] = {
        n: {"state": d.get("state"), "rate_hz": d.get("rate_hz"), "counters": d.get("counters")}
        for n, d in (st.get("devices") or {}).items()
    }
    drops = {}
    for topic, t in (st.get("bus") or {}).items():
        for sub, s in t.get("subscribers", {}).items():
            if s.get("dropped"):
                drops[f"{topic}->{sub}"] = s["dropped"]
    out["bus_drops"] = drops
    out["latency_ms"] = {
        f"{topic}->{sub}": (s.get("age_ms") or {})
        for topic, t in (st.get("bus") or {}).items()
        for sub, s in t.get("subscribers", {}).items()
        if f"{topic}->{sub}" in LATENCY_PATHS and s.get("delivered")
    }
    out["loop_stall_ms"] = st.get("loop_stall_ms")
    out["rss_mb"] = st.get("rss_mb")
    out["tasks"] = {n: {"state": t.get("state"), "restarts": t.get("restarts"), "step_ms": t.get("step_ms")}
                    for n, t in (st.get("tasks") or {}).items()}
    m = result.get("map") or {}
    session = m.get("path") if isinstance(m, dict) else None
    if not session and "lio" in app.status_providers:  # handheld-3d: the 3D task saved at shutdown
        session = app.status_providers["lio"]().get("session") or None
        out["lio"] = app.status_providers["lio"]()
        out["drops_explained"] = {"cloud->lio": "latest wins: frames that arrive while one registers are skipped"}
    out["session_dir"] = session or ""
    if session:
        traj = Path(session) / "trajectory.tum"
        gt_path = Path(session) / "ground_truth.tum"
        sc = app.sim
        gt = sc.ground_truth(result["sim_duration_s"])
        world = np.column_stack([[sc.host_time(t) for t in gt[:, 0]], gt[:, 1:4]])
        (Path(session) / "ground_truth_world.tum").write_bytes(encode_tum(world))
        gt_path.write_bytes(encode_tum(_in_map_frame(world, traj, sc)))
        out["ground_truth"] = str(gt_path)
        if traj.exists():
            try:
                out["accuracy"] = _accuracy(traj, gt_path)
                odo = Path(session) / "odometry.tum"  # the SLAM back end's session: the odometry's, before
                if odo.exists():
                    out["accuracy_odometry"] = _accuracy(odo, gt_path)
            except Exception as e:  # noqa: BLE001
                out["accuracy_error"] = f"{type(e).__name__}: {e}"
    slam = ((st.get("mapping") or {}).get("slam") or {}) if isinstance(st.get("mapping"), dict) else {}
    saved = (m.get("slam") if isinstance(m, dict) else None) or slam
    if saved:
        out["slam"] = {k: saved.get(k) for k in ("counters", "rejected", "loop_edges", "solve_s_max", "worker")}
    return out


def _accuracy(traj: Path, gt_path: Path) -> Dict[str, Any]:
    """ATE and 1 s RPE of a TUM trajectory against the ground truth (both in the map frame)."""
    from algos.metrics import ate, rpe
    from runtime.commands.eval import load_tum

    ts, ps = load_tum(str(traj))
    gs, gp = load_tum(str(gt_path))
    a = ate(ts, ps, gs, gp, 0.02)
    r = rpe(ts, ps, gs, gp, 1.0, 0.02)
    return {
        "ate_rmse_m": round(float(a["rmse"]), 4),
        "ate_max_m": round(float(a["max"]), 4),
        "rpe_1s_trans_mean_m": round(float(r["trans_abs_m"]["mean"]), 4),
        "rpe_1s_rot_mean_deg": round(float(r["rot_abs_deg"]["mean"]), 3),
        "poses": int(a["matched"]),
    }


def _in_map_frame(world: Any, traj: Path, sc: Any) -> Any:
    """The ground truth ``[t, x, y, yaw]`` rows in the map frame: the trajectory's, anchored where
    the trajectory's first pose is (the odometry starts at the origin; the simulator's world frame
    is elsewhere), so ``ground_truth.tum`` and ``trajectory.tum`` overlay without an alignment.
    Without a trajectory the rows stay in the world frame."""
    from algos import se2
    from runtime.commands.eval import load_tum

    try:
        ts, ps = load_tum(str(traj))
    except (OSError, ValueError):
        return world
    if ts.size == 0:
        return world
    t0 = float(ts[0])
    true0 = sc.poses_at(np.array([(t0 - sc.t0) * sc.speed]))[0]
    world_from_map = se2.compose(true0, se2.inverse(ps[0]))
    poses = se2.compose(np.broadcast_to(se2.inverse(world_from_map), world[:, 1:4].shape), world[:, 1:4])
    return np.column_stack([world[:, 0], poses])


def _ms(d: Any, key: str) -> str:
    v = (d or {}).get(key)
    return "-" if v is None else f"{v:.1f}" if isinstance(v, (int, float)) else str(v)


def _critical_time(app: Any, o: Any) -> Optional[float]:
    """First simulated time after the obstacle appears at which its near face is within
    ``[obstacles] critical_radius`` of the rover footprint's front (ground truth; the box is placed
    straight ahead, so the distance along the heading is the distance)."""
    import numpy as np

    oc = app.cfg.obstacles
    front = oc.footprint_center_x + oc.footprint_length / 2
    ts = np.arange(o.appear, o.vanish, 0.005)
    if ts.size == 0:
        return None
    p = app.sim.poses_at(ts)
    ahead = (o.x - p[:, 0]) * np.cos(p[:, 2]) + (o.y - p[:, 1]) * np.sin(p[:, 2]) - o.size / 2 - front
    inside = np.flatnonzero(ahead <= oc.critical_radius)
    return float(ts[inside[0]]) if inside.size else None


def format_summary(s: Dict[str, Any]) -> str:
    """The human summary; one ``key: value`` idea per line so tests (and people) can grep it."""
    lines = [f"scout demo ({s.get('profile')}): {s.get('sim_duration_s', 0):.0f} s simulated in {s.get('wall_s', 0):.1f} s wall"]
    lines.append("  rates:")
    for n, d in (s.get("devices") or {}).items():
        lines.append(f"    {n:<10} {d.get('state') or '?':<10} {d.get('rate_hz') or 0:7.1f} Hz")
    drops = s.get("bus_drops") or {}
    unexplained = s.get("unexplained_drops") or {}
    lines.append(f"  drops: {sum(drops.values())} ({len(unexplained)} unexplained){': ' + str(drops) if drops else ''}")
    lines.append("  latency (data receive -> delivery, ms, p50/p99):")
    for k, v in (s.get("latency_ms") or {}).items():
        lines.append(f"    {k:<26} {_ms(v, 'p50')} / {_ms(v, 'p99')}")
    stall = s.get("loop_stall_ms") or {}
    lines.append(f"  loop stall: p50 {_ms(stall, 'p50')} ms, p99 {_ms(stall, 'p99')} ms, max {_ms(stall, 'max')} ms")
    lines.append(f"  cpu: {s.get('cpu_s')} s = {s.get('cpu_share_pct')}% of one core; rss {s.get('rss_mb')} MB")
    acc = s.get("accuracy")
    if acc:
        lines.append(f"  accuracy: ATE rmse {acc.get('ate_rmse_m')} m (max {acc.get('ate_max_m')} m), RPE 1 s "
                     f"{acc.get('rpe_1s_trans_mean_m')} m / {acc.get('rpe_1s_rot_mean_deg')} deg, {acc.get('poses')} poses")
    elif s.get("accuracy_error"):
        lines.append(f"  accuracy: not scored ({s['accuracy_error']})")
    sl = s.get("slam")
    if sl:
        c = sl.get("counters") or {}
        odo = s.get("accuracy_odometry") or {}
        lines.append(f"  slam: loops tried {c.get('loops_tried', 0)}, accepted {c.get('loops_accepted', 0)}, rejected "
                     f"{c.get('loops_rejected', 0)}; optimisations {c.get('optimizations', 0)}; ATE rmse odometry "
                     f"{odo.get('ate_rmse_m', '-')} m -> optimised {(acc or {}).get('ate_rmse_m', '-')} m")
    dr = s.get("drive")
    if dr:
        lines.append(f"  drive: {dr.get('commands_published')} decisions published ({dr.get('stop_commands')} STOP; one per "
                     f"obstacle state and decision tick), {dr.get('motor_lines_received')} lines sent to the Arduino: "
                     f"{dr.get('motor_command_lines')} changed commands ({dr.get('motor_stop_lines')} STOP) + "
                     f"{dr.get('motor_heartbeat_lines')} heartbeats (the link writes only changes, and HEARTBEAT "
                     f"every {dr.get('heartbeat_period_s')} s otherwise)")
        lines.append(f"  motor: stopped {dr.get('motor_stopped_s')} s, watchdog stops {dr.get('watchdog_stops')}")
        pc = dr.get("scan_stamp_to_command_ms")
        if pc:
            lines.append(f"  scan start -> drive command (includes the scan's own duration): p50 {pc['p50']} ms, "
                         f"p99 {pc['p99']} ms")
        for o in dr.get("obstacles") or []:
            lines.append(f"  obstacle at {o['appeared_s']} s: slowed after {o['slowed_after_ms']} ms, STOP after "
                         f"{o['stopped_after_ms']} ms ({'before' if o['stopped_before_halt'] else 'NOT before'} the halt); "
                         f"critical -> STOP {o.get('critical_to_stop_ms')} ms")
    lines.append(f"  map: {s.get('session_dir') or 'not saved'}")
    for p in s.get("problems") or []:
        lines.append(f"  PROBLEM: {p}")
    return "\n".join(lines)
