"""Replay raw device input through the live pipeline: Scout recordings and pcaps of sensor UDP traffic.

Unlike the CARMEN replay (which has only scans and odometry, and drives :class:`runtime.pipeline2d`
directly), a Scout recording holds every driver's raw bytes. Replaying it builds the same
:class:`runtime.app.App` the service runs, from the recorded config, in replay mode: devices get their
context but no transport, and each recorded chunk or datagram goes through the device module's
``feeder(ctx)`` — the very function the live transport calls — in receive order with its recorded
receive time. Every task (imu, odometry, mapping, obstacles...) then runs exactly as it did live, on
the same messages. After each record the replay yields until every mailbox is empty, so no task falls
behind and nothing is dropped; ``--realtime`` paces records by their receive times instead.

A pcap has no device names: each UDP datagram is given to the configured UDP device whose ``port``
matches its destination port and whose ``device_ip`` matches its source (the same rule the live
transport applies); the rest are counted as unmatched.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Optional, Tuple

import msgspec

from runtime import config as config_mod
from runtime import log as logsetup
from runtime import loop as loopmod
from runtime import registry
from runtime.app import App
from drivers.formats.pcap import is_capture, read_udp
from drivers.formats.recording import is_recording, open_recording
from runtime.settings.sections import ScoutConfig
from runtime.tasks.odometry import UPSTREAM_GRACE

log = logging.getLogger("scout.replay")

#: (device name, data, receive time, source)
Record = Tuple[str, bytes, float, str]


def config_from_recording(header: Dict[str, Any]) -> ScoutConfig:
    """The config a recording was made with (its TOML text is stored in the header)."""
    text = header.get("config") or ""
    if not text:
        raise config_mod.ConfigError(["the recording holds no config; pass --config"], "recording")
    return config_mod.parse(config_mod.tomllib.loads(text), source="recording header")


def _feeder_for(app: App, name: str) -> Optional[Callable[[bytes, float, str], None]]:
    ctx = app.devices.get(name)
    if ctx is None:
        return None
    return registry.device(ctx.config.type_name).feeder(ctx)


def recording_records(path: Path) -> Tuple[Iterator[Record], Any]:
    rec = open_recording(path)

    def it() -> Iterator[Record]:
        for r in rec.records():
            yield (r.device, r.data, r.recv, r.source)

    return it(), rec


def pcap_records(path: Path, cfg: ScoutConfig, counters: Dict[str, int]) -> Iterator[Record]:
    """Datagrams of a capture, each given to the UDP device it was addressed to."""
    routes: List[Tuple[int, str, str]] = []
    for name, d in cfg.enabled_devices().items():
        ports = [getattr(d, k) for k in ("port", "imu_port", "cmd_port", "push_port") if isinstance(getattr(d, k, None), int)]
        dev_ip = getattr(d, "device_ip", "")
        for p in ports:
            routes.append((p, dev_ip, name))
    for dg in read_udp(path):
        for port, ip, name in routes:
            if dg.dst_port == port and (not ip or dg.src_ip == ip):
                yield (name, dg.payload, dg.ts, f"{dg.src_ip}:{dg.src_port}")
                break
        else:
            counters["unmatched_datagrams"] = counters.get("unmatched_datagrams", 0) + 1


def _caught_up(app: App) -> bool:
    waiting = app.waiting_on_input
    if any(len(s) for t in app.bus.topics().values() for s in t.subscribers if (t.name, s.name) not in waiting):
        return False
    return all(check() for check in app.idle_checks)


async def _settle(app: App, timeout: float = 0.6) -> None:
    """Yield until every mailbox on the bus is empty and every task with an internal queue (mapping's
    worker, for one) reports it has caught up, so a fast replay never makes a task drop input."""
    for _ in range(20):
        await asyncio.sleep(0)
        if _caught_up(app):
            return
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        await asyncio.sleep(0.001)
        if _caught_up(app):
            return


class ReplayClock:
    """``app.clock`` of a replay: the receive time of the last record fed (the first record's before
    any is fed), so every task sees the recording's time as the live service saw the host clock.

    :meth:`end_of_input` moves it on by ``margin`` past the last record, as time goes on live after
    the last input: every input deadline (odometry's wait for the IMU: at most ``[deskew]
    max_imu_gap`` + its grace after a scan's receive time; the 3D task's, ``[lio] max_imu_wait``) has
    passed then, so nothing waits for
    input that will not come, and the session still ends at a time that belongs to the recording.
    """

    def __init__(self, start: float, margin: float) -> None:
        self.now = start
        self.margin = margin

    def __call__(self) -> float:
        return self.now

    def advance(self, recv: float) -> None:
        self.now = max(self.now, recv)

    def end_of_input(self) -> None:
        self.now += self.margin


def _input_margin(cfg: ScoutConfig) -> float:
    """How far past the last record the replay clock moves at the end of the input (see ReplayClock)."""
    return max(cfg.deskew.max_imu_gap + UPSTREAM_GRACE, cfg.lio.max_imu_wait) + 1e-3


async def _feed(app: App, records: Iterator[Record], clock: ReplayClock, feeders: Dict[str, Any],
                summary: Dict[str, Any], realtime: bool, progress: Optional[Callable[[int], None]]) -> None:
    """Every record through its device's feeder, in order, the clock at its receive time."""
    first_rec: Optional[float] = None
    t0 = time.monotonic()  # host time: only for --realtime pacing
    for name, data, recv, source in records:
        feed = feeders.get(name)
        if feed is None:
            summary["skipped"][name] = summary["skipped"].get(name, 0) + 1
            continue
        if realtime:
            if first_rec is None:
                first_rec = recv
            delay = (recv - first_rec) - (time.monotonic() - t0)
            if delay > 0:
                await asyncio.sleep(delay)
        clock.advance(recv)
        feed(data, recv, source)
        summary["records"] += 1
        if progress is not None and summary["records"] % 500 == 0:
            progress(summary["records"])
        await _settle(app)


async def replay_through_app(
    cfg: ScoutConfig,
    records: Iterator[Record],
    realtime: bool = False,
    progress: Optional[Callable[[int], None]] = None,
    map_session: bool = True,
    on_app: Optional[Callable[[App], None]] = None,
    extra_feeders: Optional[Dict[str, Callable[[App], Callable[[bytes, float, str], None]]]] = None,
) -> Dict[str, Any]:
    """Run ``records`` through an App built from ``cfg`` in replay mode; returns a summary dict
    with the saved session folder (``map.path``; the 3D task's in ``lio.session``), counters and the
    final status. ``on_app(app)`` is
    called before the App starts (tests subscribe to topics there). ``extra_feeders`` maps a record's
    device name to ``make(app) -> feed`` for inputs that are not a configured device (a ROS bag's
    messages, decoded and published by :mod:`runtime.bagsource`)."""
    app = App(cfg, replay=True)
    records = iter(records)
    head = next(records, None)
    clock = ReplayClock(head[2] if head is not None else time.monotonic(), _input_margin(cfg))
    if head is not None:
        records = itertools.chain([head], records)
    app.clock = clock  # set before any task starts: tasks know only the recording's time
    if on_app is not None:
        on_app(app)
    summary: Dict[str, Any] = {"records": 0, "skipped": {}, "map": None}
    problems: List[str] = []

    async def drive() -> None:
        try:
            feeders: Dict[str, Any] = {}
            for name, ctx in app.devices.items():
                f = _feeder_for(app, name)
                if f is not None:
                    feeders[name] = f
                    ctx.health.connected("replay")
            for name, make in (extra_feeders or {}).items():
                feeders[name] = make(app)
            if map_session and "map.start" in app.control.handlers:
                await app.control.call("map.start", {})
            await _feed(app, records, clock, feeders, summary, realtime, progress)
            for f in feeders.values():  # end of input: assemblers holding a partial frame emit it
                flush = getattr(f, "flush", None)
                if callable(flush):
                    flush()
            await _settle(app, 10.0)
            clock.end_of_input()  # no more input: every wait for it ends now
            await _settle(app, 10.0)
            summary["status"] = app.status()
            session = app.mapping
            if map_session and session is not None and not session.running:
                # stopped already (SIGINT/SIGTERM during the replay saves the session on the way out)
                summary["map"] = dict(session.status(), path=session.last_save.get("path", ""))
            elif map_session and "map.stop" in app.control.handlers:
                summary["map"] = await app.control.call("map.stop", {})
        except Exception as e:  # noqa: BLE001 - report it, do not hang
            log.exception("replay failed")
            problems.append(f"{type(e).__name__}: {e}")
        finally:
            app.request_stop("replay finished")

    task: List[asyncio.Task] = []
    rc = await app.run(ready=lambda: task.append(asyncio.ensure_future(drive())))
    if task:
        await task[0]
    summary["exit_code"] = rc
    lio = app.status_providers.get("lio")
    if lio is not None:  # the 3D task saved its session at shutdown (runtime.tasks.lio): its folder
        summary["lio"] = lio()
    summary["problems"] = problems
    return summary


def prepare_config(cfg: ScoutConfig, out: Path, run_dir: Path) -> ScoutConfig:
    """The replay's config: recorded devices and tasks, this run's paths, no recording, no autostart."""
    rs = msgspec.structs.replace
    return rs(
        cfg,
        control=rs(cfg.control, socket=str(run_dir / "replay.sock")),
        mapping=rs(cfg.mapping, maps_dir=str(out), autostart=False, autosave_interval=0.0),
        recording=rs(cfg.recording, enabled=False),
    )


def replay_file(path: Path, cfg: Optional[ScoutConfig], out: Path, realtime: bool = False,
                loop_kind: str = "auto", log_setup: bool = True, verbose: int = 0,
                progress: Optional[Callable[[int], None]] = None) -> Dict[str, Any]:
    """``scout replay`` for a Scout recording or a pcap; blocking; returns the summary.
    ``progress(records)`` is called every 500 records (the CLI's progress line)."""
    counters: Dict[str, int] = {}
    with tempfile.TemporaryDirectory(prefix="scout-replay-") as tmp:
        if is_recording(path):
            records, rec = recording_records(path)
            base = cfg or config_from_recording(rec.header)
            report = rec
        elif is_capture(path):
            if cfg is None:
                raise config_mod.ConfigError(["a pcap holds no device config: pass --config"], str(path))
            base = cfg
            records = pcap_records(path, cfg, counters)
            report = None
        else:
            raise ValueError(f"{path}: neither a Scout recording nor a pcap capture")
        run_cfg = prepare_config(base, out, Path(tmp))
        if log_setup:
            # The recorded config's level, but the per-device "connected"/task chatter only on -v.
            level = run_cfg.logging.level if verbose else ("warning" if run_cfg.logging.level in ("debug", "info") else run_cfg.logging.level)
            logsetup.setup(level, verbose, run_cfg.logging.timestamps)
        out.mkdir(parents=True, exist_ok=True)
        summary = loopmod.run(replay_through_app(run_cfg, records, realtime, progress), loop_kind)  # type: ignore[arg-type]
    summary["counters"] = counters
    if report is not None:
        summary["recording"] = {"chunks": report.report.chunks, "records": report.report.records,
                                "complete": report.report.complete, "problem": report.report.problem}
    return summary
