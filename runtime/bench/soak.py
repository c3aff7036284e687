"""``scout bench soak``: endurance — the rover rig of ``scout bench latency`` for an hour, cut into
minutes, and the first minute compared with the last.

What runs: the rover demo profile's tasks (obstacles, decision, motor link, mapping session) with the
real ``lakibeam``, ``livox`` and ``arduino`` drivers against the device twins in their own process
(:mod:`runtime.bench._twins`: the rover's scripted drive looping through the simulated building, a
Mid-360 at full rate), with the instrumentation of :class:`runtime.bench.latency.RoverRig`.
``--twins inprocess`` runs the demo's emulator device types on the runtime's loop instead.

Obstacles (``--obstacles``): ``halt`` (default) puts ``--halts`` world-fixed boxes per lap in the
rover's path, and the scripted rover halts in front of each until it goes, as in ``scout demo
--profile rover`` and as a rover that obeys STOP does. ``popup`` is the latency rig's panel riding
0.55 m in front of the rover for ``--on`` s of every ``--period`` s while the scripted rover drives on:
an object that moves with the rover for half of an hour. Laser-only odometry (the rover rig has no
IMU or wheel odometry) is pulled along by it in the building's 2 m corridor, the estimate drifts
metres per lap, and the map (and so RSS) grows with the drifting estimate; ``scout bench
soak-offline`` reproduces that in minutes (docs/benchmarks.md).

Speed: the twins run at speed 1 (simulated time = host time). The simulator can run faster, but the
WT61C and Arduino twins and the serial links are tied to host time, and a LiDAR clock running faster
than the host's would make the drivers' clock mapping (and the motor link's perception-age check)
see a broken sensor, so a faster soak would not be the same operation. ``--seconds`` sets the length
(default 3600 s: an hour of operation takes an hour).

Per window (``--window``, default 60 s): chain latency p50/p99/max (scan's last packet -> line on the
Arduino pty, commands decided on their scan's arrival), loop stall p99 (and without the run-queue wait
of a shared machine), RSS (end of window and max, sampled every second), the fullest each bus mailbox
got, drops (bus mailboxes and the sensors' loss counters), the decision's failsafe STOPs.

No-growth rule, per figure: the last window's value must not exceed the first window's by more than a
tolerance ``max(floor, 3 × MAD)``, where MAD is the median absolute deviation of that figure over all
windows of the run. The chain latency's p99 is taken over the events of the first and the last few
windows pooled (:func:`pool_size`: enough for 100 events at each end, at most a quarter of the run),
since a minute of halting obstacles holds some 20 events. Why: a per-minute p99 on a machine shared with other work varies from minute to
minute (the 1 % tail is one or two events); 3 × MAD is the run's own robust spread, so what exceeds
it is growth, not noise. Floors: 2 ms for latency and stall (scheduler granularity at these loads),
8 MB for RSS (one Mid-360 frame is about 1.6 MB of float32 arrays per copy, several copies live at
once, and the allocator keeps freed arenas; the grid keeps growing in the first laps of the building),
1 message for mailbox depths, and for drops the first window's count (0 = none allowed beyond noise).
A mailbox that was full in the last window but not in the first also counts as growth.
"""

from __future__ import annotations

# Scout modules are imported inside the functions that use them, on purpose: `scout` imports every
# command and bench module to build its parser, and `scout status` must not pay for numpy, scipy and
# the App (docs/architecture.md, "Where a line belongs").

import argparse
import asyncio
import math
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

from runtime.bench._common import LagProbe, check, machine, proc_memory, summary_ms
from runtime.commands.common import nonneg_float, nonneg_int, positive_float

NAME = "soak"
BUDGET = "no growth: after --seconds (default 3600) of operation, chain latency p99, loop stall p99, RSS, mailbox depths and drops of the last minute within noise of the first"
EXPLICIT_ONLY = True  # an hour

FLOORS = {"latency_p99_ms": 2.0, "stall_p99_ms": 2.0, "stall_own_p99_ms": 2.0, "rss_mb": 8.0}


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=positive_float, default=3600.0, help="length of the run (default 3600 s)")
    p.add_argument("--window", type=positive_float, default=60.0, help="comparison window (default 60 s)")
    p.add_argument(
        "--obstacles", default="halt", choices=("halt", "popup"),
        help="halt (default): --halts world-fixed obstacles per lap that the rover halts for, as scout demo "
        "--profile rover; popup: the latency rig's panel riding in front of the rover (--period, --on), which "
        "the scripted rover drives on with (a stress case for the laser-only odometry: see docs/benchmarks.md)",
    )
    p.add_argument("--halts", type=nonneg_int, default=12, help="obstacles per lap with --obstacles halt (default 12: one every 7 s, each standing 2 s)")
    p.add_argument("--period", type=positive_float, default=1.2, help="pop-up obstacle period (s), --obstacles popup")
    p.add_argument("--on", type=nonneg_float, default=0.6, help="pop-up obstacle present this long per period (s), --obstacles popup")
    p.add_argument("--no-mid360", action="store_true", help="without the Mid-360 twin")
    p.add_argument("--no-mapping", action="store_true", help="without a mapping session")
    p.add_argument("--twins", default="process", choices=("process", "inprocess"), help="see scout bench latency --help")
    p.add_argument("--loop", default="auto", choices=("auto", "uvloop", "asyncio"), help="event loop")


def mad(xs: List[float]) -> float:
    """Median absolute deviation (0 for fewer than 2 values)."""
    xs = [x for x in xs if x is not None and not math.isnan(x)]
    if len(xs) < 2:
        return 0.0
    m = statistics.median(xs)
    return float(statistics.median(abs(x - m) for x in xs))


#: Chain-latency events wanted in each of the first and last pools (a p99 of fewer is just the maximum).
MIN_POOLED_EVENTS = 100


def _events(ws: List[Dict[str, Any]]) -> int:
    return sum(len(w.get("latencies_s", ())) for w in ws)


def _pooled_p99(ws: List[Dict[str, Any]]) -> Optional[float]:
    return summary_ms([x for w in ws for x in w.get("latencies_s", ())])["p99"]


def pool_size(windows: List[Dict[str, Any]]) -> int:
    """How many windows at each end the latency p99 is pooled over: the fewest that hold
    :data:`MIN_POOLED_EVENTS` events at both ends, at most a quarter of the run (at least 1). With
    the halting obstacles a minute has some 20 obstacle events, not the pop-up's 100."""
    if not all("latencies_s" in w for w in windows):
        return 1  # windows without the events themselves: compare their own p99s
    k = 1
    while k < max(1, len(windows) // 4) and min(_events(windows[:k]), _events(windows[-k:])) < MIN_POOLED_EVENTS:
        k += 1
    return k


def compare(windows: List[Dict[str, Any]]) -> Dict[str, Any]:
    """First vs last window for every figure, with the tolerance rule of the module docstring."""
    if len(windows) < 2:
        return {"verdict": "n/a", "reason": "fewer than two windows"}
    first, last = windows[0], windows[-1]
    out: Dict[str, Any] = {}
    ok = True
    k = pool_size(windows)
    for key, floor in FLOORS.items():
        vals = [w.get(key) for w in windows]
        a, b = first.get(key), last.get(key)
        extra: Dict[str, Any] = {}
        if key == "latency_p99_ms" and k > 1:
            a, b = (_pooled_p99(windows[:k]), _pooled_p99(windows[-k:]))
            extra = {"windows_pooled": k, "events": [_events(windows[:k]), _events(windows[-k:])]}
        if a is None or b is None:
            out[key] = {"first": a, "last": b, "verdict": "n/a"}
            continue
        tol = max(floor, 3.0 * mad([v for v in vals if v is not None]))
        good = b <= a + tol
        ok &= good
        out[key] = {"first": a, "last": b, "tolerance": round(tol, 3), **extra, "verdict": "pass" if good else "FAIL"}
    # mailboxes: no fuller than first + max(1, 3 MAD); none newly full
    qa, qb = first.get("max_queued", {}), last.get("max_queued", {})
    depths = last.get("depths", {})
    q_bad = []
    for name, n in qb.items():
        series = [w.get("max_queued", {}).get(name, 0) for w in windows]
        tol = max(1.0, 3.0 * mad(series))
        newly_full = n >= depths.get(name, math.inf) and qa.get(name, 0) < depths.get(name, math.inf)
        if n > qa.get(name, 0) + tol or newly_full:
            q_bad.append({"mailbox": name, "first": qa.get(name, 0), "last": n, "depth": depths.get(name), "tolerance": tol})
    ok &= not q_bad
    out["mailboxes"] = {"verdict": "pass" if not q_bad else "FAIL", "grown": q_bad}
    da, db = first.get("drops_total", 0), last.get("drops_total", 0)
    dtol = max(float(da), 3.0 * mad([w.get("drops_total", 0) for w in windows]))
    out["drops_total"] = {"first": da, "last": db, "tolerance": dtol, "verdict": "pass" if db <= max(da, dtol) else "FAIL"}
    ok &= db <= max(da, dtol)
    out["verdict"] = "pass" if ok else "FAIL"
    return out


def _window(
    r: Any, t_start: float, window: float, rss_now: float, rss_max: float, drops0: Dict[str, int], fs0: Optional[int]
) -> Tuple[Dict[str, Any], Dict[str, int], Optional[int]]:
    """One window's figures (events and their latencies, loop stalls, memory, queues, drops since
    ``drops0``, fail-safe stops since ``fs0``), and the drop and fail-safe counts it ends with."""
    ev = r.take_events()
    lags = r.lag.take()
    drops1 = r.drop_counters()
    fs1 = _failsafe(r)
    lat = summary_ms([e.latency for e in ev if e.immediate])
    stall = summary_ms(LagProbe.lags(lags))
    own = summary_ms(LagProbe.own_lags(lags))
    delta = {n: v - drops0.get(n, 0) for n, v in drops1.items() if v - drops0.get(n, 0)}
    depths = {f"{t}->{s.name}": s.depth for t, tp in r.app.bus.topics().items() for s in tp.subscribers}
    row: Dict[str, Any] = {
        "t_end_s": round(time.monotonic() - t_start, 1),
        "events": lat["n"],
        "latencies_s": [e.latency for e in ev if e.immediate],
        "latency_p50_ms": lat["p50"],
        "latency_p99_ms": lat["p99"],
        "latency_max_ms": lat["max"],
        "stall_p99_ms": stall["p99"],
        "stall_own_p99_ms": own["p99"],
        "stall_max_ms": stall["max"],
        "cpu_wait_share": round(sum(s[2] for s in lags) / window, 3),
        "rss_mb": round(rss_now, 1),
        "rss_max_mb": round(rss_max, 1),
        "max_queued": r.take_queues(),
        "depths": depths,
        "drops": delta,
        "drops_total": sum(delta.values()),
        "failsafe_stops": None if fs0 is None or fs1 is None else fs1 - fs0,
        "rates_hz": {n: round(c.health.rate.rate(), 1) for n, c in r.app.devices.items()},
    }
    return row, drops1, fs1


async def soak(tmp: Path, args: argparse.Namespace) -> Dict[str, Any]:
    """The rover rig at speed 1 for ``--seconds``, a row per ``--window`` (:func:`_window`), the first
    windows compared with the last."""
    from runtime.bench.latency import RoverRig

    rig = RoverRig(
        tmp,
        mid360=not getattr(args, "no_mid360", False),
        mapping=not getattr(args, "no_mapping", False),
        loop=getattr(args, "loop", "auto"),
        period=float(getattr(args, "period", 1.2)),
        on=float(getattr(args, "on", 0.6)),
        twins=getattr(args, "twins", "process"),
        halts=int(getattr(args, "halts", 12)) if getattr(args, "obstacles", "halt") == "halt" else 0,
    )
    seconds = float(getattr(args, "seconds", 3600.0))
    window = float(getattr(args, "window", 60.0))
    windows: List[Dict[str, Any]] = []

    async def body(r: RoverRig) -> None:
        await asyncio.sleep(min(5.0, window))  # start-up transients (connect, the first STOP) are not the soak
        r.take_events()
        r.lag.take()
        r.take_queues()
        drops0 = r.drop_counters()
        fs0 = _failsafe(r)
        t_start = time.monotonic()
        k = 0
        while time.monotonic() - t_start < seconds - 1e-6:
            k += 1
            t_end = t_start + min(k * window, seconds)
            rss_max = 0.0
            while time.monotonic() < t_end:
                await asyncio.sleep(min(1.0, max(0.0, t_end - time.monotonic())))
                rss_max = max(rss_max, proc_memory().get("rss_mb", 0.0))
            rss_now = proc_memory().get("rss_mb", math.nan)
            rss_max = max(rss_max, rss_now)
            row, drops0, fs0 = _window(r, t_start, window, rss_now, rss_max, drops0, fs0)
            windows.append(row)

    rc = await rig.run(body)
    if rig.problems:
        raise RuntimeError("; ".join(rig.problems))
    res = compare(windows)
    slim = [{k: v for k, v in w.items() if k not in ("depths", "latencies_s")} for w in windows]
    for w in slim:
        w["max_queued"] = {k: v for k, v in w["max_queued"].items() if v > 1}
    return {
        "verdict": res.get("verdict"),
        "seconds": seconds,
        "window_s": window,
        "windows": len(windows),
        "first_vs_last": res,
        "per_window": slim,
        "exit_code": rc,
        "rig": {"twins": rig.twins_mode, "mid360": rig.mid360, "mapping": rig.mapping,
                "obstacles": {"halt": rig.halts} if rig.halts else {"popup": [rig.period, rig.on]}, "speed": 1.0},
        "twins_counters": rig.twins_stats,
        "machine": machine(),
    }


def _failsafe(r: Any) -> Optional[int]:
    from runtime.tasks.decision import state_for

    st = state_for(r.app)
    return None if st is None else int(st.counters.get("failsafe_stops", 0))


def run(args: argparse.Namespace) -> Dict[str, Any]:
    from runtime import log as logsetup
    from runtime.loop import run as run_loop

    logsetup.setup("warning")
    with tempfile.TemporaryDirectory(prefix="scout-bench-soak-") as d:
        return run_loop(soak(Path(d), args), getattr(args, "loop", "auto"))  # type: ignore[arg-type]


def checks(fig: Dict[str, Any]) -> List[Dict[str, Any]]:
    """One row per compared figure: first window -> last window, against first + tolerance."""
    rows = []
    for key, r in (fig.get("first_vs_last") or {}).items():
        if not isinstance(r, dict) or "verdict" not in r:
            continue
        if key == "mailboxes":
            rows.append(check("mailboxes grown", len(r.get("grown", [])), budget="none", ok=r["verdict"] == "pass"))
        elif r["verdict"] == "n/a":
            rows.append(check(f"{key}: first -> last window", None, budget="<= first + tolerance"))
        else:
            rows.append(check(f"{key}: first -> last window", f"{r.get('first')} -> {r.get('last')}",
                              budget=f"<= first + {r.get('tolerance')}", ok=r["verdict"] == "pass"))
    if not rows:
        rows.append(check("windows compared", fig.get("windows"), budget=">= 2", ok=False))
    return rows
