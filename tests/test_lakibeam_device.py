"""The Lakibeam1 devices in a running App: full rate with every packet accounted for, status, faults,
two sensors, REST apply and laser-off on mapping stop, bind failures, replay determinism, the example
config, and ``scout decode lakibeam`` on pcap, pcapng and raw files."""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import math
import subprocess
import sys
import time
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import pytest

from drivers import lakibeam as lk
from runtime import config
from runtime.app import App
from runtime.devices.lakibeam import decode as dev_decode
from runtime.devices.lakibeam import device as dev
from runtime.devices.lakibeam import twin as dev_twin
from runtime.devices.base import DeviceContext
from runtime.emulators.lakibeam import LakibeamEmulator, StaticPose
from runtime.messages import LaserScan, MappingEvent
from drivers.formats.pcap import LINKTYPE_LINUX_SLL, PcapngWriter, PcapWriter
from runtime.sim.world import World
from tests.conftest import REPO, run_async
from tests.test_lakibeam_codec import _accounted


def make_cfg(run_dir: Path, devices: Dict[str, Dict[str, Any]]) -> Any:
    return config.parse({"profile": "lakibeam-test", "control": {"socket": str(run_dir / "ctl.sock")}, "devices": devices})


async def run_app(
    cfg: Any, seconds: float, topics: Tuple[str, ...] = ("scan",), during: Any = None, settled: Any = None
) -> Tuple[App, Dict[str, List[Any]], Dict[str, Any]]:
    """Run the app ``seconds``, then 0.6 s more (one counter refresh after the last packets). With
    ``settled(app, status)``, keep waiting until it holds (10 s at most) and return that snapshot: on a
    loaded machine the socket drain and the driver's 0.5 s counter refresh can both run late."""
    app = App(cfg)
    subs = {t: app.bus.subscribe(t, "test", depth=100_000, policy="all") for t in topics}
    task = asyncio.ensure_future(app.run())
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        await asyncio.sleep(0.05)
        if during is not None:
            await during(app)
    await asyncio.sleep(0.6)
    status = app.status()
    t_end = time.monotonic() + 10.0
    while settled is not None and not settled(app, status) and time.monotonic() < t_end:
        await asyncio.sleep(0.05)
        status = app.status()
    app.request_stop("test")
    assert await task == 0
    return app, {t: s.drain() for t, s in subs.items()}, status


def emu_dev(ip: str, **kw: Any) -> Dict[str, Any]:
    d: Dict[str, Any] = {"type": "lakibeam-emulator", "port": 0, "device_ip": ip}
    emu = kw.pop("emulator", {})
    d.update(kw)
    d["emulator"] = {"source_port": 0, **emu}
    return d


def test_full_rate_30hz_01deg_without_unexplained_drops(run_dir: Path) -> None:
    cfg = make_cfg(run_dir, {"lidar": emu_dev("127.0.0.51", frequency=30, resolution=0.1, http={"enabled": True, "apply": True})})
    holder: Dict[str, Any] = {}
    t0 = time.monotonic()

    seen = [-1, 0.0, 0]  # datagrams read, since when, checks since

    async def during(app: App) -> None:
        ctx = app.devices["lidar"]
        if "emu" not in holder and time.monotonic() - t0 > 2.5 and ctx in dev_twin._TWINS:
            holder["state"] = ctx.health.state
            holder["emu"] = emu = dev_twin._TWINS[ctx][0]
            await emu.stop()  # stop the twin, let the last datagrams land, then count both ends
            holder["sent"] = emu.stats()["sent"]

    def settled(app: App, status: Dict[str, Any]) -> bool:
        """Drained (nothing new read for 0.3 s and 6 checks: a long stall can delay the reads past
        any fixed sleep), then the status shows the driver's final counters (its 0.5 s refresh ran)."""
        if "emu" not in holder:
            return False
        live = dev._DRIVERS[app.devices["lidar"]].counters()
        now = time.monotonic()
        if live["udp_datagrams"] != seen[0]:
            seen[:] = [live["udp_datagrams"], now, 0]
            return False
        seen[2] += 1
        if now - seen[1] < 0.3 or seen[2] < 6:
            return False
        holder["live"] = live
        shown = status["devices"]["lidar"]["counters"]
        return all(shown.get(k) == live[k] for k in ("packets", "accepted", "scans", "udp_datagrams"))

    app, got, status = run_async(run_app(cfg, 3.0, during=during, settled=settled))
    assert "live" in holder, "the driver kept reading for 10 s after the twin stopped"
    d = status["devices"]["lidar"]
    c = holder["live"]
    # status shows the same counters (refreshed within 10 s after the twin stopped and the socket drained)
    assert {k: d["counters"][k] for k in ("packets", "accepted", "scans", "udp_datagrams")} == {
        k: c[k] for k in ("packets", "accepted", "scans", "udp_datagrams")
    }
    assert holder["state"] == "connected" and d["device_type"] == "lakibeam-emulator"
    sent = holder["sent"]
    # every datagram the twin sent arrived and went into the grid; nothing was rejected
    assert c["udp_datagrams"] == c["packets"] == c["accepted"] == sent
    assert c["udp_kernel_drops"] == 0 and c["udp_foreign"] == 0 and c["udp_callback_errors"] == 0
    for k in lk.ScanAssembler.COUNTERS:
        if k not in ("packets", "accepted", "scans"):
            assert c[k] == 0, k
    # every full turn the twin sent was published (the last one may be cut by the stop)
    turns = sent * 192 // 3600
    assert turns - 1 <= c["scans"] <= turns and len(got["scan"]) == c["scans"]
    s = got["scan"][-1]
    assert isinstance(s, LaserScan) and s.ranges.shape == (3600,) and s.device == "lidar"
    lb = status["lakibeam:lidar"]
    assert lb["beams"] == 3600 and lb["expected_packet_rate_hz"] == 562.5
    assert lb["measured_frequency_hz"] == pytest.approx(30.0, rel=1e-3)
    assert lb["packet_rate_hz"] > 0 and lb["scan_rate_hz"] > 0 and lb["latency_ms"]["n"] == c["scans"]
    assert lb["http"]["state"] == "ok" and lb["http"]["warnings"] == []
    assert lb["rejections"] == "none"


def test_faults_foreign_and_loss_are_counted(run_dir: Path) -> None:
    faults = {"loss": 0.03, "duplicate": 0.03, "foreign": 0.05, "truncate": 0.02, "foreign_ip": "127.0.0.98"}
    cfg = make_cfg(run_dir, {"lidar": emu_dev("127.0.0.52", frequency=25, resolution=0.25, emulator=faults)})
    app, got, status = run_async(run_app(cfg, 1.5))
    c = status["devices"]["lidar"]["counters"]
    assert c["udp_foreign"] > 0 and c["duplicates"] > 0 and c["bad_length"] > 0 and c["missing_points"] > 0
    assert _accounted(c) == c["packets"] == c["udp_datagrams"]
    assert c["scans"] >= 5 and all(s.ranges.shape == (1440,) for s in got["scan"])
    assert status["lakibeam:lidar"]["rejections"] != "none"


def test_two_lakibeams_at_once(run_dir: Path) -> None:
    cfg = make_cfg(
        run_dir,
        {
            "front": emu_dev("127.0.0.53", frequency=25, resolution=0.25),
            "rear": emu_dev("127.0.0.54", frequency=20, resolution=0.1, topic="scan.rear", mounting={"x": -0.3, "yaw": math.pi}),
        },
    )
    app, got, status = run_async(run_app(cfg, 1.2, topics=("scan", "scan.rear")))
    assert {s.device for s in got["scan"]} == {"front"} and {s.device for s in got["scan.rear"]} == {"rear"}
    assert got["scan"][0].ranges.shape == (1440,) and got["scan.rear"][0].ranges.shape == (3600,)
    assert got["scan.rear"][0].origin == (-0.3, 0.0)
    for name in ("front", "rear"):
        c = status["devices"][name]["counters"]
        assert c["accepted"] == c["packets"] and c["udp_foreign"] == 0


def test_real_device_type_against_a_standalone_twin(run_dir: Path) -> None:
    """type = "lakibeam" (the hardware driver) on a fixed port, the twin started by the test."""
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    cfg = make_cfg(run_dir, {"lidar": {"type": "lakibeam", "host": "127.0.0.1", "port": port, "device_ip": "127.0.0.55"}})

    async def main() -> Tuple[List[Any], Dict[str, Any]]:
        emu = LakibeamEmulator(World.default(), StaticPose(3.0, 4.0), ("127.0.0.1", port), bind=("127.0.0.55", 0))
        started = False

        async def during(app: App) -> None:
            nonlocal started
            if not started and app.devices["lidar"].health.connects > 0:
                started = True
                await emu.start()

        try:
            _, got, status = await run_app(cfg, 1.2, during=during)
        finally:
            await emu.stop()
        return got["scan"], status

    scans, status = run_async(main())
    assert len(scans) >= 5 and status["devices"]["lidar"]["counters"]["rejected_missing"] == 0


def test_bind_failure_is_reported_and_retried(run_dir: Path) -> None:
    cfg = make_cfg(run_dir, {"lidar": {"type": "lakibeam", "host": "192.0.2.77", "port": 2399, "retry_initial": 0.1}})
    app, got, status = run_async(run_app(cfg, 0.5))
    d = status["devices"]["lidar"]
    assert d["state"] == "absent" and "cannot bind" in d["detail"]
    assert status["tasks"]["device:lidar"]["restarts"] == 0  # handled by the device, not a crash


def test_laser_off_when_mapping_stops_and_silence_is_diagnosed(run_dir: Path) -> None:
    cfg = make_cfg(
        run_dir,
        {
            "lidar": emu_dev(
                "127.0.0.56",
                frequency=25,
                stale_after=0.2,
                http={"enabled": True, "laser_off_when_idle": True, "diagnose_after": 0.5},
            )
        },
    )
    seen: Dict[str, Any] = {}

    async def during(app: App) -> None:
        ctx = app.devices["lidar"]
        t = time.monotonic()
        seen.setdefault("t0", t)
        if t - seen["t0"] > 0.5 and "stopped" not in seen:
            seen["stopped"] = t
            app.bus.publish("mapping", MappingEvent(stamp=t, recv=t, event="stopped", state="idle"))
        if ctx in dev_twin._TWINS:
            seen["fake"] = dev_twin._TWINS[ctx][1]
        seen.setdefault("details", []).append(ctx.health.detail)

    app, got, status = run_async(run_app(cfg, 3.0, during=during))
    fake = seen["fake"]
    assert ("PUT", "/api/v1/sensor/laser_enable", "false") in fake.requests
    assert fake.state["laser_enable"] is False
    d = status["devices"]["lidar"]
    assert d["state"] == "stale" and "laser disabled" in d["detail"]
    assert got["scan"] and got["scan"][-1].recv < seen["stopped"] + 0.3


def test_feeder_replays_deterministically(run_dir: Path) -> None:
    cfg = make_cfg(run_dir, {"lidar": {"type": "lakibeam", "resolution": 0.1, "frequency": 30}})
    emu = LakibeamEmulator(World.default(), StaticPose(8.25, 9.3, 1.0), ("127.0.0.1", 9), frequency=30, resolution=0.1, noise=0.01, seed=3)
    emu.reset_timeline(0.0)
    pkts = [(emu.packet(p * 192), 50.0 + (p + 1) * 192 / (30 * 3600) + 0.0003) for p in range(120)]
    runs = []
    for _ in range(2):
        app = App(cfg)
        sub = app.bus.subscribe("scan", "t", depth=100, policy="all")
        ctx = DeviceContext(app, "lidar", cfg.devices["lidar"])
        feed = dev.feeder(ctx)
        for d, r in pkts:
            feed(d, r, "127.0.0.1:2368")
        runs.append(sub.drain())
    assert len(runs[0]) == len(runs[1]) >= 5
    for a, b in zip(*runs):
        assert a.stamp == b.stamp and a.recv == b.recv
        np.testing.assert_array_equal(a.ranges, b.ranges)
        np.testing.assert_array_equal(a.time_offsets, b.time_offsets)


def test_config_errors_name_their_keys(run_dir: Path) -> None:
    with pytest.raises(config.ConfigError) as e:
        make_cfg(
            run_dir,
            {"l": {"type": "lakibeam", "frequency": 15, "resolution": 0.3333, "window": [300, 100], "device_ip": "nope", "port": 0, "mounting": {"yaww": 1}}},
        )
    text = "\n".join(e.value.problems)
    assert "devices.l.mounting.yaww: unknown key" in text
    e2 = pytest.raises(config.ConfigError, make_cfg, run_dir, {"l": {"type": "lakibeam", "frequency": 15, "resolution": 0.3333, "window": [300, 100], "device_ip": "nope", "port": 0}})
    text = "\n".join(e2.value.problems)
    for key in ("devices.l.frequency", "devices.l.resolution", "devices.l.window", "devices.l.device_ip", "devices.l.port"):
        assert key in text, key


def test_example_config_is_valid(run_dir: Path) -> None:
    cfg = config.load(REPO / "tests" / "lakibeam_example.toml")
    d = cfg.devices["lidar"]
    assert d.type_name == "lakibeam-emulator" and d.frequency == 30 and d.resolution == 0.1


# -- scout decode lakibeam -------------------------------------------------------------------------


def _offline_packets(n: int = 60, res: float = 0.25) -> List[bytes]:
    emu = LakibeamEmulator(World.default(), StaticPose(3.0, 4.0, 0.5), ("127.0.0.1", 9), frequency=25, resolution=res, timestamp_start=2**32 - 100_000)
    emu.reset_timeline(0.0)
    return [emu.packet(p * 192) for p in range(n)]


def _decode(path: Path, *extra: str) -> Tuple[int, List[Dict[str, Any]], str]:
    p = argparse.ArgumentParser()
    p.add_argument("input")
    dev_decode.add_decode_args(p)
    args = p.parse_args([str(path), *extra])
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        rc = dev_decode.decode(args)
    lines = [json.loads(x) for x in out.getvalue().splitlines()]
    return rc, lines, err.getvalue()


@pytest.mark.parametrize("fmt", ["pcap", "pcapng"])
def test_decode_pcap(tmp_path: Path, fmt: str) -> None:
    pk = _offline_packets()
    path = tmp_path / f"cap.{fmt}"
    w = PcapWriter(path, nanosecond=True) if fmt == "pcap" else PcapngWriter(path, links=(1, LINKTYPE_LINUX_SLL), tsresol=(9, 6))
    t = 1000.0
    for i, d in enumerate(pk):
        t += 192 / (25 * 1440)
        w.write_udp(t, "192.168.198.2", 2368, "192.168.198.1", 2368, d, interface=i % 2 if fmt == "pcapng" else 0)
        if i == 10:
            w.write_udp(t, "192.168.198.9", 2368, "192.168.198.1", 2368, d)  # another sensor
            w.write_udp(t, "192.168.198.2", 2368, "192.168.198.1", 2368, d[:600])  # truncated
    w.close()
    rc, scans, err = _decode(path, "--device-ip", "192.168.198.2")
    assert rc == 0 and len(scans) == 60 * 192 // 1440
    s = scans[0]
    assert s["beams"] == 1440 and len(s["ranges"]) == 1440 and len(s["time_offsets"]) == 1440
    assert None in s["ranges"] and all(r is None or r > 0 for r in s["ranges"])
    assert s["angle_min"] == pytest.approx(-math.pi)
    assert "bad_length=1" in err and '"filtered_out": 1' in err
    summary = json.loads(err.strip().splitlines()[-1])
    assert summary["scans"] == len(scans) and summary["rejected"]["bad_length"] == 1


def test_decode_raw_payloads_with_garbage(tmp_path: Path) -> None:
    pk = _offline_packets(40, res=0.1)
    path = tmp_path / "raw.bin"
    path.write_bytes(b"".join(pk[:20]) + b"\x00junk\xff\xee" * 50 + b"".join(pk[20:]) + pk[0][:100])
    rc, scans, err = _decode(path, "--no-arrays")
    summary = json.loads(err.strip().splitlines()[-1])
    assert rc == 0 and summary["resolution_deg"] == 0.1 and summary["raw"]["rejected_bytes"] == 50 * 7 + 100
    assert len(scans) == 40 * 192 // 3600 and "ranges" not in scans[0] and scans[0]["beams"] == 3600


def test_scout_decode_cli(tmp_path: Path) -> None:
    path = tmp_path / "cap.pcap"
    w = PcapWriter(path)
    for i, d in enumerate(_offline_packets(20)):
        w.write_udp(5.0 + i * 0.005, "192.168.198.2", 2368, "192.168.198.1", 2368, d)
    w.close()
    r = subprocess.run([sys.executable, "-m", "runtime.cli", "decode", "lakibeam", str(path)], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert len(lines) == 2 and json.loads(lines[0])["beams"] == 1440
    assert "lakibeam: 2 scan(s) from 20 packet(s)" in r.stderr
    r = subprocess.run([sys.executable, "-m", "runtime.cli", "decode", "lakibeam", str(tmp_path / "none")], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 2 and "no such file" in r.stderr


def test_bench_decode_reports_throughput() -> None:
    res = dev_decode.bench_decode()
    assert res["line_rate_packets_per_s"] == 562.5 and res["packets_per_s"] > 0 and res["scans"] >= 55
    # the figure is rounded to 2 decimals: on a slow (loaded) machine a small multiple is off by up to 0.005
    assert res["multiple_of_line_rate"] == pytest.approx(res["packets_per_s"] / 562.5, abs=0.005 + 1e-9)


def test_decode_of_bytes_that_are_no_lakibeam_payload_reports_them(tmp_path: Path) -> None:
    """issue 14: a file of other bytes said "0 scans, rejected: none" although every byte was rejected."""
    path = tmp_path / "other.bin"
    path.write_bytes(bytes(range(256)) * 20)
    rc, scans, err = _decode(path)
    first = err.splitlines()[0]
    assert rc == 0 and scans == []
    assert "rejected: none" not in first and "5120 byte(s) that are no Lakibeam payload" in first
    # in a capture: datagrams of another length are counted by the assembler and named
    cap = tmp_path / "other.pcap"
    w = PcapWriter(cap)
    for i in range(5):
        w.write_udp(1.0 + i, "192.168.198.2", 2368, "192.168.198.1", 2368, b"\x01" * 100)
    w.close()
    rc, scans, err = _decode(cap)
    assert rc == 0 and scans == [] and "bad_length=5" in err.splitlines()[0]


def test_decode_pcap_keeps_the_configured_sensor_and_counts_other_senders(tmp_path: Path) -> None:
    """issue 14: two senders on the same port were merged into the same scans."""
    pk = _offline_packets(60)
    other = _offline_packets(60, res=0.25)
    path = tmp_path / "two.pcap"
    w = PcapWriter(path)
    t = 10.0
    for a, b in zip(pk, other):
        t += 192 / (25 * 1440)
        w.write_udp(t, "192.168.198.2", 2368, "192.168.198.1", 2368, a)
        w.write_udp(t, "192.168.198.7", 2368, "192.168.198.1", 2368, b)
    w.close()
    rc, scans, err = _decode(path, "--no-arrays")
    summary = json.loads(err.strip().splitlines()[-1])
    assert rc == 0 and len(scans) == 60 * 192 // 1440  # one sensor's scans, not a mix of both
    assert summary["device_ip"] == "192.168.198.2"
    assert summary["other_senders"] == {"192.168.198.7": 60}
    assert summary["packets"] == 60 and summary["rejected"] == {}
    first = err.splitlines()[0]
    assert "60 datagram(s) from other senders (192.168.198.7)" in first and "--device-ip" in first
    rc, scans7, err = _decode(path, "--no-arrays", "--device-ip", "192.168.198.7")
    assert rc == 0 and len(scans7) == 60 * 192 // 1440
    assert json.loads(err.strip().splitlines()[-1])["other_senders"] == {"192.168.198.2": 60}
