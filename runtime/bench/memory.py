"""``scout bench memory``: peak RSS of ``scout run`` per profile, over time, with a mapping session.

For each profile the device twins run in a process of their own (:mod:`runtime.bench._twins`: the
simulator's handheld walk, WT61C on a pty, Lakibeam1 on loopback UDP, and for ``mid360`` a Mid-360 at
full rate, 200 000 points/s and 200 Hz IMU), and ``scout run`` runs as a subprocess on the shipped
``config/handheld.toml`` with only what must change for a bench: the devices' ports point at the twins,
the button (an evdev device) is left out, the control socket and maps folder are private. A mapping
session is started over the control socket right after every device is connected and stopped (saved)
at the end, so the grid, the trajectory, the autosaves (every 30 s in the profile) and the final save
are all inside the measurement.

The service's RSS is sampled from /proc every ``--interval`` s; reported: the peak (VmHWM, which also
catches peaks between samples), the RSS at the end, and the slope of the RSS over the second half of
the run (MB per 10 minutes; the first half contains the start-up and the map's first growth).
Budgets (BRIEF §4): <= 150 MB for the handheld profile, <= 300 MB with the Mid-360. ``--profile lio``
runs ``config/handheld-3d.toml`` instead (the Mid-360 twin alone, the 3D odometry task on it, its worker a
thread so that one process holds it all; its session is saved at shutdown, so no mapping session is
started), budget 300 MB.
"""

from __future__ import annotations

# Scout modules are imported inside the functions that use them, on purpose: `scout` imports every
# command and bench module to build its parser, and `scout status` must not pay for numpy, scipy and
# the App (docs/architecture.md, "Where a line belongs").

import argparse
import asyncio
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

from runtime.aio import wait_for
from runtime.bench._common import (
    REPO,
    check,
    free_udp_port,
    machine,
    private_loopback,
    proc_memory,
    real_device_tables,
    slope,
    source_file,
    to_toml,
    verdict,
)
from runtime.commands.common import positive_float

NAME = "memory"
BUDGET = "peak RSS of scout run after --seconds (default 600) with a mapping session: handheld <= 150 MB, with the Mid-360 <= 300 MB"
EXPLICIT_ONLY = True  # ten minutes per profile by default

BUDGETS_MB = {"handheld": 150.0, "mid360": 300.0, "lio": 300.0}

#: The shipped profile each bench profile runs.
PROFILE_FILES = {"handheld": "config/handheld.toml", "mid360": "config/handheld.toml", "lio": "config/handheld-3d.toml"}


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=positive_float, default=600.0, help="run length per profile (default 600 s)")
    p.add_argument("--profile", choices=("handheld", "mid360", "lio", "both"), default="both", help="which profile(s)")
    p.add_argument("--interval", type=positive_float, default=1.0, help="RSS sampling period (s)")
    p.add_argument("--no-mapping", action="store_true", help="do not start a mapping session")


def service_config(tmp: Path, ep: Dict[str, Any], profile_file: str = "config/handheld.toml") -> str:
    """The shipped ``profile_file`` with the twins' endpoints; everything else as shipped."""
    from runtime import config as config_mod

    data = config_mod.tomllib.loads(source_file(profile_file, f"a checkout's {profile_file} (run from it)").read_text())
    shipped = data.get("devices", {})
    devices = real_device_tables(ep)
    for name, table in devices.items():
        base = dict(shipped.get(name, {}))
        for k in ("port", "host", "device_ip", "http"):
            base.pop(k, None)
        base.update(table)
        devices[name] = base
    data["devices"] = devices
    if "lio" in data:  # one process holds the task's map and cloud, so its RSS is the whole figure
        data["lio"] = dict(data["lio"], worker="thread")
    data["profile"] = "bench-" + str(data.get("profile", "handheld")) + ("+mid360" if "mid360" in devices else "")
    data.setdefault("control", {})["socket"] = str(tmp / "ctl.sock")
    data.setdefault("mapping", {})["maps_dir"] = str(tmp / "maps")
    data.setdefault("logging", {})["level"] = "warning"
    text = to_toml(data)
    config_mod.parse(config_mod.tomllib.loads(text), source="bench memory")  # refuse a bad config here
    return text


async def _call(sock: str, cmd: str, args: Optional[Dict[str, Any]] = None, timeout: float = 10.0) -> Any:
    from runtime.control import request

    loop = asyncio.get_running_loop()
    return await loop.run_in_executor(None, lambda: request(sock, cmd, args, timeout))


async def _wait_ready(sock: str, proc: Any, timeout: float) -> Dict[str, Any]:
    deadline = time.monotonic() + timeout
    last: Any = None
    while time.monotonic() < deadline:
        if proc.returncode is not None:
            raise RuntimeError(f"scout run exited with {proc.returncode}")
        try:
            st = await _call(sock, "status", timeout=2.0)
            last = st
            devs = st.get("devices") or {}
            if devs and all(d.get("state") == "connected" for d in devs.values()):
                return st
        except Exception:  # noqa: BLE001 - not up yet
            pass
        await asyncio.sleep(0.2)
    states = {n: d.get("state") for n, d in ((last or {}).get("devices") or {}).items()}
    raise RuntimeError(f"devices not connected after {timeout:.0f} s: {states}")


async def measure_profile(tmp: Path, profile: str, seconds: float, interval: float, mapping: bool = True) -> Dict[str, Any]:
    from runtime.bench._twins import Twins

    twins = await Twins.spawn(
        str(tmp), motion="handheld", wt61c=profile != "lio",
        lakibeam="" if profile == "lio" else f"{private_loopback(1)}:{free_udp_port()}",
        livox=private_loopback(2) if profile in ("mid360", "lio") else "",
    )
    mapping = mapping and profile != "lio"  # the 3D task saves its own session at shutdown
    cfg_path = tmp / "scout.toml"
    cfg_path.write_text(service_config(tmp, twins.endpoints, PROFILE_FILES[profile]))
    sock = str(tmp / "ctl.sock")
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    log_path = tmp / "scout.log"
    log = open(log_path, "wb")
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "runtime.cli", "run", "--config", str(cfg_path),
        stdout=log, stderr=log, env=env, cwd=str(REPO),
    )
    samples: List[tuple] = []
    out: Dict[str, Any] = {"profile": profile, "budget_mb": BUDGETS_MB[profile]}
    try:
        await _wait_ready(sock, proc, 30.0)
        t0 = time.monotonic()
        samples.append((0.0, proc_memory(proc.pid).get("rss_mb", math.nan)))
        if mapping:
            await _call(sock, "map.start")
        lio_rows: List[Dict[str, Any]] = []
        next_lio = 0.0
        while time.monotonic() - t0 < seconds:
            await asyncio.sleep(interval)
            m = proc_memory(proc.pid)
            if not m:
                raise RuntimeError(f"scout run exited with {proc.returncode}")
            samples.append((time.monotonic() - t0, m["rss_mb"]))
            if profile == "lio" and samples[-1][0] >= next_lio:
                next_lio += LIO_SAMPLE_S
                lio_rows.append(await _lio_row(sock, samples[-1][0], m["rss_mb"]))
        if lio_rows:
            out["lio_by_30s"] = lio_rows
            out["lio_heap_slope_mb_per_10min_second_half"] = _half_slope(lio_rows, "heap_in_use_mb", seconds)
        st = await _call(sock, "status")
        if mapping:
            save = await _call(sock, "map.stop", timeout=60.0)
            out["final_save"] = {k: save.get(k) for k in ("path", "saved", "files", "timings")} if isinstance(save, dict) else save
        m = proc_memory(proc.pid)
        out["peak_mb"] = round(m.get("peak_mb", math.nan), 1)
        out["rss_end_mb"] = round(m.get("rss_mb", math.nan), 1)
        out["status_at_end"] = _status_summary(st)
    finally:
        if proc.returncode is None:
            proc.terminate()
            try:
                await wait_for(proc.wait(), 30.0)
            except asyncio.TimeoutError:
                proc.kill()
                await proc.wait()
        log.close()
        out["twins"] = await twins.stop()
    out["exit_code"] = proc.returncode
    ts = [s[0] for s in samples]
    ys = [s[1] for s in samples]
    half = [i for i, t in enumerate(ts) if t >= seconds / 2]
    out["seconds"] = seconds
    out["rss_samples"] = len(samples)
    out["rss_start_mb"] = round(ys[0], 1) if ys else None
    out["rss_max_sampled_mb"] = round(max(ys), 1) if ys else None
    s2 = slope([ts[i] for i in half], [ys[i] for i in half]) if len(half) >= 3 else math.nan
    out["rss_slope_mb_per_10min_second_half"] = None if math.isnan(s2) else round(s2 * 600.0, 2)
    s_all = slope(ts, ys)
    out["rss_slope_mb_per_10min_whole_run"] = None if math.isnan(s_all) else round(s_all * 600.0, 2)
    out["rss_by_minute_mb"] = [round(ys[i], 1) for i, t in enumerate(ts) if i == 0 or int(t // 60) != int(ts[i - 1] // 60)]
    out["verdict"] = verdict(out.get("peak_mb"), BUDGETS_MB[profile])
    if out["exit_code"] not in (0, None):
        out["log_tail"] = log_path.read_text(errors="replace")[-1500:]
    return out


#: The lio profile's status is sampled this often (s): what the memory in use is made of.
LIO_SAMPLE_S = 30.0

#: The ``lio`` status fields kept per sample.
LIO_FIELDS = ("frames", "skipped", "partial", "thin", "imu_holes", "rejected", "recovered", "map_resets", "map_points",
              "cloud_points", "frame_age_s_max", "heap_in_use_mb", "heap_free_mb", "heap_trims")


async def _lio_row(sock: str, t: float, rss_mb: float) -> Dict[str, Any]:
    """One sample of the 3D task's structures beside the RSS: whether RSS follows the heap in use (the
    worker trims glibc's free heap every ``[lio] heap_trim_interval``) and what grows with it."""
    try:
        lio = (await _call(sock, "status", timeout=5.0)).get("lio") or {}
    except Exception as e:  # noqa: BLE001 - a busy service: the row says so, the run goes on
        lio = {"error": str(e)}
    return {"t_s": round(t), "rss_mb": round(rss_mb, 1), **{k: lio.get(k) for k in LIO_FIELDS if k in lio}}


def _half_slope(rows: List[Dict[str, Any]], key: str, seconds: float) -> Optional[float]:
    """The slope of ``key`` over the rows of the second half (MB per 10 min), None with fewer than 3."""
    pts = [(r["t_s"], r[key]) for r in rows if r["t_s"] >= seconds / 2 and isinstance(r.get(key), (int, float))]
    if len(pts) < 3:
        return None
    s = slope([p[0] for p in pts], [p[1] for p in pts])
    return None if math.isnan(s) else round(s * 600.0, 2)


def run(args: argparse.Namespace) -> Dict[str, Any]:
    from runtime.loop import run as run_loop

    which = getattr(args, "profile", "both")
    profiles = ["handheld", "mid360"] if which == "both" else [which]
    out: Dict[str, Any] = {}
    for prof in profiles:
        with tempfile.TemporaryDirectory(prefix=f"scout-bench-memory-{prof}-") as d:
            out[prof] = run_loop(measure_profile(Path(d), prof, float(getattr(args, "seconds", 600.0)),
                                                 float(getattr(args, "interval", 1.0)),
                                                 not getattr(args, "no_mapping", False)))
    out["summary"] = {p: {"peak_mb": out[p].get("peak_mb"), "budget_mb": BUDGETS_MB[p], "verdict": out[p].get("verdict"),
                          "slope_mb_per_10min": out[p].get("rss_slope_mb_per_10min_second_half"),
                          # (the lio profile has no 2D odometry: nothing to drop there)
                          **({"heap_in_use_slope_mb_per_10min": out[p].get("lio_heap_slope_mb_per_10min_second_half")}
                             if p == "lio" else {"scans_dropped": _scans_dropped(out[p])})} for p in profiles}
    out["machine"] = machine()
    return out


def _status_summary(st: Dict[str, Any]) -> Dict[str, Any]:
    """What the run's last ``status`` says that the figures need (memory, loop, devices, mapping,
    mailbox drops, the 3D task)."""
    return {
        "rss_mb": st.get("rss_mb"),
        "peak_rss_mb": st.get("peak_rss_mb"),
        "loop_stall_ms": st.get("loop_stall_ms"),
        "devices": {n: {"state": d.get("state"), "rate_hz": d.get("rate_hz")} for n, d in (st.get("devices") or {}).items()},
        "mapping": {k: (st.get("mapping") or {}).get(k) for k in ("state", "scans", "counters", "grid")},
        # messages a full mailbox dropped, per topic -> subscriber (issue 15: no scan dropped
        # because matching fell behind: ``scan -> odometry`` must stay 0)
        "bus_dropped": {f"{t}->{n}": sub.get("dropped") for t, b in (st.get("bus") or {}).items()
                        for n, sub in (b.get("subscribers") or {}).items() if sub.get("dropped")},
        "lio": st.get("lio"),
    }


def _scans_dropped(prof: Dict[str, Any]) -> Optional[int]:
    """Scans the odometry's mailbox dropped (matching behind the LiDAR); None without a status."""
    st = prof.get("status_at_end")
    if not isinstance(st, dict) or "bus_dropped" not in st:
        return None
    return int(sum(v for k, v in st["bus_dropped"].items() if k.startswith("scan->odometry")))


def checks(fig: Dict[str, Any]) -> List[Dict[str, Any]]:
    rows = []
    for prof, s in (fig.get("summary") or {}).items():
        rows.append(check(f"{prof}: peak RSS", s.get("peak_mb"), "MB", limit=BUDGETS_MB[prof]))
        rows.append(check(f"{prof}: RSS slope, second half", s.get("slope_mb_per_10min"), "MB/10 min"))
        if "scans_dropped" in s:
            rows.append(check(f"{prof}: scans dropped before matching", s.get("scans_dropped"), limit=0))
    return rows
