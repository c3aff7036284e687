"""The Mid-360 devices in a running App: full rate without drops, faults counted, foreign sources
ignored, time_type change, standby on stop, two sensors on shared ports, configuration failures and
re-configuration, ``scout decode livox`` on pcap and raw files, and ``scout run`` on the example config."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Tuple

import numpy as np
import pytest

from drivers import livox as wire
from drivers import livox_control as lc
from runtime import config
from runtime.app import App
from runtime.devices.livox import decode as dev_decode
from runtime.devices.livox import device as dev
from runtime.devices.livox import ports as dev_ports
from runtime.devices.livox import twin as dev_twin
from runtime.emulators.livox.emulator import LivoxEmulator
from runtime.emulators.livox.geometry import PACKET_PERIOD_NS
from runtime.emulators.livox.packets import PacketSource
from runtime.emulators.livox.state import EmulatorOptions
from runtime.messages import ImuSample, PointCloud
from tests.conftest import REPO, run_async

EPHEMERAL = {"port": 0, "imu_port": 0, "cmd_port": 0, "push_port": 0}


def make_cfg(run_dir: Path, devices: Dict[str, Dict[str, Any]]) -> Any:
    return config.parse(
        {
            "profile": "livox-test",
            "control": {"socket": str(run_dir / "ctl.sock")},
            "sim": {"motion": "rover"},
            "devices": devices,
        }
    )


#: Point packets in one 0.1 s frame (96 points every 480 µs: ~2083 packets/s, 200 000 points/s).
PER_FRAME = 0.1 / (PACKET_PERIOD_NS * 1e-9)


class StopAndDrain:
    """run_app hooks (``during``, ``until``): once the twin ``name`` has sent ``packets`` point packets
    (a count of sensor time, so a loaded machine only makes the run longer), stop it and wait until
    the driver has read what is left in its socket buffers (nothing new for 0.3 s). ``counters`` then
    holds the driver's counts and the twin's (``emu_...``) at that moment: exact, where a status
    snapshot while streaming has packets in flight (seconds of them in the 8 MB buffer when CI's
    shared cores hold the loop back). ``state`` is the device's health state when the twin stopped."""

    def __init__(self, name: str, packets: float) -> None:
        self.name, self.packets = name, packets
        self.twin: Any = None
        self.live: Any = None
        self.state = ""
        self.counters: Dict[str, Any] = {}
        self._seen = (-1, 0.0, 0)  # packets read, since when, checks since

    async def during(self, app: App, seen: Dict[str, Any]) -> None:
        twin = seen.get("twins", {}).get(self.name)
        if twin is not None and self.twin is None and twin.counters["point_packets"] >= self.packets:
            self.state = app.devices[self.name].health.state
            await twin.stop()
            self.twin, self.live = twin, dev._LIVE[app.devices[self.name]]

    def until(self, got: Any, status: Any) -> bool:
        if self.twin is None:
            return False
        live = self.live.stats()
        now = time.monotonic()
        if live["packets"] != self._seen[0]:
            self._seen = (live["packets"], now, 0)
            return False
        # unchanged for 0.3 s *and* over several checks: after one long stall the test can run before
        # that iteration's socket reads, so elapsed time alone does not prove the buffer is empty
        self._seen = (self._seen[0], self._seen[1], self._seen[2] + 1)
        if now - self._seen[1] < 0.3 or self._seen[2] < 6:
            return False
        self.counters = {**live, **{f"emu_{k}": v for k, v in self.twin.counters.items()}}
        return True


async def run_app(
    cfg: Any, seconds: float, topics=("cloud", "imu.livox"), during=None, until=None
) -> Tuple[App, Dict[str, List[Any]], Dict[str, Any]]:
    """Run the app for ``seconds`` (or, with ``until(got, status)``, until that holds, ``seconds`` at
    most: a rate-based check must not fail because a loaded machine runs the twins slower). With
    ``until``, the status returned is the snapshot that met the condition."""
    app = App(cfg)
    subs = {t: app.bus.subscribe(t, "test", depth=100_000, policy="all") for t in topics}
    got: Dict[str, List[Any]] = {t: [] for t in topics}
    task = asyncio.ensure_future(app.run())
    seen: Dict[str, Any] = {}
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        await asyncio.sleep(0.05)
        for t, s in subs.items():
            got[t] += s.drain()
        for name in app.devices:
            ctx = app.devices[name]
            if ctx in dev_twin._TWINS:
                seen.setdefault("twins", {})[name] = dev_twin._TWINS[ctx]
        if during is not None:
            await during(app, seen)
        if until is not None:
            status = app.status()
            if until(got, status):
                break
    else:
        status = app.status()
    app.request_stop("test")
    assert await task == 0
    for t, s in subs.items():
        got[t] += s.drain()
    return app, got, status


def counters(status: Dict[str, Any], name: str) -> Dict[str, Any]:
    return status["devices"][name]["counters"]


def test_full_rate_without_drops(run_dir):
    cfg = make_cfg(run_dir, {"mid": {"type": "livox-emulator", "device_ip": "127.0.0.71", **EPHEMERAL}})
    # 2.9 s of stream (3 s on an idle machine, start-up included); a busy one just takes longer
    run = StopAndDrain("mid", 2.9 * 10 * PER_FRAME)
    app, got, status = run_async(run_app(cfg, 20.0, during=run.during, until=run.until))
    c = run.counters
    assert run.state == "connected"
    assert c["control_acks"] >= 3 and c["configures"] == 1 and c["configure_failures"] == 0
    for k in ("lost", "late", "reordered", "duplicates", "foreign", "resyncs", "time_jumps", "imu_lost"):
        assert c[k] == 0, k
    assert sum(v for k, v in c.items() if k.startswith("bad_")) == 0
    assert c["kernel_drops"] == 0 and c["emu_backlog_skipped"] == 0
    # no gap in udp_cnt (lost == 0 above) and no kernel drop: everything sent arrived
    assert c["point_packets"] == c["emu_point_packets"] >= 2.9 * 10 * PER_FRAME
    clouds = [m for m in got["cloud"] if isinstance(m, PointCloud)]
    imus = [m for m in got["imu.livox"] if isinstance(m, ImuSample)]
    # one cloud per 0.1 s of packets (the first frame starts mid-frame, the last is flushed at stop)
    assert c["point_packets"] / PER_FRAME - 2 <= len(clouds) <= c["point_packets"] / PER_FRAME + 2
    full = clouds[1:-1]
    assert all(19_000 <= m.xyz.shape[0] <= 20_200 for m in full)  # 200 k points/s, 100 ms frames
    assert all(m.frame_id == "base_link" and m.device == "mid" for m in clouds)
    assert all(0 <= m.time_offsets.max() <= 0.1 + 0.0005 for m in full)
    stamps = np.array([m.stamp for m in clouds[1:]])  # the first frame starts mid-frame
    # one frame every 0.1 s on the sensor clock: none missing, none bunched like their arrival; give or
    # take the host-clock estimate settling on a loaded machine (it follows the least delayed packet,
    # so a frame can come out a few ms short while the first seconds' delays shrink)
    assert np.median(np.diff(stamps)) == pytest.approx(0.1, abs=0.001)
    assert np.all(np.diff(stamps) > 0.07) and np.all(np.diff(stamps) < 0.13), np.diff(stamps)
    assert all(m.stamp <= m.recv for m in clouds)
    # 200 Hz: every sample the driver took after its clock warm-up, none the twin did not send
    assert c["imu_packets"] - c["imu_warmup"] - 2 <= len(imus) <= c["imu_packets"] <= c["emu_imu_packets"]
    assert len(imus) >= 2.5 * 200 and np.median(np.diff([m.stamp for m in imus])) == pytest.approx(0.005, abs=2e-4)
    acc = np.array([m.accel for m in imus])
    assert abs(np.median(acc[:, 2]) - 9.80665) < 0.3  # level rover: +g up in base_link
    # the cloud is in base_link: the floor is base_height + mount z = 0.3 m below the sensor
    z = np.concatenate([m.xyz[:, 2] for m in full])
    assert np.percentile(z, 1) == pytest.approx(-0.3, abs=0.06)


def test_faults_are_counted_and_foreign_ignored(run_dir):
    cfg = make_cfg(
        run_dir,
        {
            "mid": {
                "type": "livox-emulator",
                "device_ip": "127.0.0.72",
                **EPHEMERAL,
                "loss": 0.01,
                "reorder": 0.01,
                "duplicate": 0.005,
                "bad_crc": 0.005,
                "foreign": 0.02,
                "seed": 3,
            }
        },
    )
    # 2.4 s of stream (~5000 packets: ~50 lost, ~100 foreign, ~25 bad CRCs expected), however long
    # that takes; the counts compared once the driver has read everything the twin sent
    run = StopAndDrain("mid", 2.4 * 10 * PER_FRAME)
    app, got, status = run_async(run_app(cfg, 20.0, during=run.during, until=run.until))
    c = run.counters
    assert c["emu_lost"] > 10 and c["emu_foreign"] > 20 and c["emu_bad_crc"] > 5
    # foreign copies never reach the codec (they would show up as duplicates there)
    assert abs(c["foreign"] - c["emu_foreign"]) <= 3
    assert abs(c["duplicates"] + c["imu_duplicates"] - c["emu_duplicated"]) <= 3
    assert abs(c["bad_crc"] - c["emu_bad_crc"]) <= 3
    # a packet rejected for its CRC never registers its udp_cnt, so the codec also counts it lost
    assert abs(c["lost"] + c["imu_lost"] - c["emu_lost"] - c["bad_crc"]) <= 3
    assert c["reordered"] + c["imu_reordered"] > 0
    assert c["late"] <= c["imu_reordered"] + 2  # only IMU samples older than a published one are dropped
    clouds = [m for m in got["cloud"] if isinstance(m, PointCloud)]
    assert len(clouds) >= 20
    for m in clouds:
        assert np.all(np.diff(m.time_offsets) >= 0)


def test_time_type_change_is_reported_and_stamps_do_not_jump(run_dir):
    cfg = make_cfg(
        run_dir, {"mid": {"type": "livox-emulator", "device_ip": "127.0.0.73", **EPHEMERAL, "ptp_after": 1.2}}
    )
    def switched(got, status):  # 2.5 s on an idle machine: the switch at 1.2 s and a second of stream after it
        c = counters(status, "mid")
        return (
            c.get("time_type_changes", 0) >= 1
            and c.get("imu_time_type_changes", 0) >= 1
            and c.get("notice_time_type", 0) >= 1
            and c.get("notice_imu_time_type", 0) >= 1
            and len(got["cloud"]) >= 22
        )

    app, got, status = run_async(run_app(cfg, 20.0, until=switched))
    c = counters(status, "mid")
    assert c["time_type"] == 1 and c["time_type_changes"] == 1 and c["imu_time_type_changes"] == 1
    assert c["clock_resets"] == 1  # one new time base
    assert c["notice_time_type"] == 1 and c["notice_imu_time_type"] == 1 and c["late"] == 0
    clouds = [m for m in got["cloud"] if isinstance(m, PointCloud)]
    stamps = np.array([m.stamp for m in clouds])
    assert np.all(np.diff(stamps) > 0) and np.all(np.diff(stamps) < 0.2)
    assert all(m.stamp <= m.recv + 1e-9 for m in clouds)
    imu = np.array([m.stamp for m in got["imu.livox"]])
    assert np.all(np.diff(imu) > 0) and np.all(np.diff(imu) < 0.05)


def test_normal_on_start_wakes_a_twin_that_booted_in_standby(run_dir):
    cfg = make_cfg(
        run_dir, {"mid": {"type": "livox-emulator", "device_ip": "127.0.0.74", **EPHEMERAL, "boot_standby": True}}
    )
    captured: Dict[str, Any] = {}

    async def during(app, seen):
        captured.update(seen.get("twins", {}))

    def streaming(got, status):
        return len(got["cloud"]) >= 8 and counters(status, "mid").get("emu_point_packets", 0) > 1000

    # 1.5 s on an idle machine; until it streams (10 s at most: under CPU load 6 clouds came in 1.5 s)
    app, got, status = run_async(run_app(cfg, 10.0, during=during, until=streaming))
    assert np.isfinite(captured["mid"].state.mode_changed_at)  # it was switched from standby to normal
    assert len(got["cloud"]) >= 8
    assert counters(status, "mid")["emu_point_packets"] > 1000


def test_standby_written_on_stop(run_dir):
    cfg = make_cfg(run_dir, {"mid": {"type": "livox-emulator", "device_ip": "127.0.0.75", **EPHEMERAL}})
    captured: Dict[str, Any] = {}

    async def during(app, seen):
        captured.update(seen.get("twins", {}))

    def streaming(got, status):  # configured to normal mode and streaming before the stop
        return "mid" in captured and len(got["cloud"]) >= 3

    run_async(run_app(cfg, 20.0, during=during, until=streaming))
    twin = captured["mid"]
    assert twin.state.value(lc.KEY_WORK_MODE) == lc.WORK_MODE_STANDBY
    assert twin.state.value(lc.KEY_PCL_DATA_TYPE) == 1 and twin.state.value(lc.KEY_IMU_DATA_EN) == 1


def test_two_sensors_share_the_host_ports(run_dir):
    base = 40000 + (os.getpid() % 5000) * 4
    ports = {"port": base, "imu_port": base + 1, "cmd_port": base + 2, "push_port": base + 3}
    cfg = make_cfg(
        run_dir,
        {
            "a": {"type": "livox-emulator", "device_ip": "127.0.0.76", **ports, "seed": 1},
            "b": {"type": "livox-emulator", "device_ip": "127.0.0.77", **ports, "seed": 2, "data_type": 3},
        },
    )

    # both streamed 1.6 s (16 frames; 2 s on an idle machine), then stopped and drained
    runs = [StopAndDrain(name, 16 * PER_FRAME) for name in ("a", "b")]

    async def during(app, seen):
        for r in runs:
            await r.during(app, seen)

    def until(got, status):
        # both stopped first: on the shared port one twin's packets can wait behind the other's
        return all(r.twin is not None for r in runs) and all([r.until(got, status) for r in runs])

    app, got, status = run_async(run_app(cfg, 20.0, during=during, until=until))
    clouds = [m for m in got["cloud"] if isinstance(m, PointCloud)]
    by = {d: [m for m in clouds if m.device == d] for d in ("a", "b")}
    assert len(by["a"]) >= 15 and len(by["b"]) >= 15
    for r in runs:
        c = r.counters
        assert c["lost"] == 0 and c["duplicates"] == 0 and c["foreign"] == 0
        # each got all of its own and none of the other's; on a loaded machine the kernel can drop the
        # tail of a twin's last burst (no later packet shows the gap), and then it says so
        assert c["point_packets"] <= c["emu_point_packets"], c
        assert c["point_packets"] == c["emu_point_packets"] or c["kernel_drops"] > 0, c
    assert runs[1].counters["emu_point_packets"] > 2000


def test_a_twin_streams_only_while_its_route_on_the_shared_ports_exists(run_dir, monkeypatch):
    """The twin starts after its driver's sockets are routed and stops before they are released:
    on a shared port a twin streaming without its route was counted as the other sensor's foreign
    traffic (CI: foreign 34 at start-up in the shared-port test)."""
    base = 40000 + (os.getpid() % 5000) * 4 + 2
    ports = {"port": base, "imu_port": base + 1, "cmd_port": base + 2, "push_port": base + 3}
    seen: List[Tuple[str, str, bool]] = []

    def routed(ip: str) -> bool:
        muxes = [m for m in dev_ports._MUXES.values() if m.key[1] in (ports["port"], ports["imu_port"])]
        return len(muxes) == 2 and all(ip in m.routes for m in muxes)

    start, stop = LivoxEmulator.start, LivoxEmulator.stop

    async def checked_start(self: Any) -> None:
        seen.append(("start", self.opt.device_ip, routed(self.opt.device_ip)))
        await start(self)

    async def checked_stop(self: Any) -> None:
        if self._task is not None:
            seen.append(("stop", self.opt.device_ip, routed(self.opt.device_ip)))
        await stop(self)

    monkeypatch.setattr(LivoxEmulator, "start", checked_start)
    monkeypatch.setattr(LivoxEmulator, "stop", checked_stop)
    cfg = make_cfg(
        run_dir,
        {
            "a": {"type": "livox-emulator", "device_ip": "127.0.0.86", **ports, "seed": 1},
            "b": {"type": "livox-emulator", "device_ip": "127.0.0.87", **ports, "seed": 2},
        },
    )
    def both_streaming(got, status):  # 0.8 s on an idle machine
        devices = {m.device for m in got["cloud"]}
        return devices == {"a", "b"} and all("foreign" in counters(status, n) for n in ("a", "b"))

    app, got, status = run_async(run_app(cfg, 20.0, until=both_streaming))
    assert sorted(seen) == [
        ("start", "127.0.0.86", True),
        ("start", "127.0.0.87", True),
        ("stop", "127.0.0.86", True),
        ("stop", "127.0.0.87", True),
    ]
    for name in ("a", "b"):
        assert counters(status, name)["foreign"] == 0


def test_discovery_finds_the_sensor_before_configuring(run_dir):
    cfg = make_cfg(
        run_dir,
        {
            "mid": {
                "type": "livox-emulator",
                "device_ip": "127.0.0.79",
                **EPHEMERAL,
                "discover": True,
                "discovery_address": "127.0.0.79",
                "discovery_port": 0,
            }
        },
    )
    def configured(got, status):  # 1.2 s on an idle machine
        d = status["devices"]["mid"]
        return "sn 47MDLEMU0000001" in d["detail"] and d["counters"].get("configures", 0) >= 1 and len(got["cloud"]) >= 5

    app, got, status = run_async(run_app(cfg, 20.0, until=configured))
    d = status["devices"]["mid"]
    assert "sn 47MDLEMU0000001" in d["detail"] and d["counters"]["configures"] == 1
    assert len(got["cloud"]) >= 5
    with pytest.raises(config.ConfigError, match="discovery_address"):
        make_cfg(run_dir, {"mid": {"type": "livox-emulator", "discover": True}})


def test_configuration_failure_is_reported_and_data_path_stays_up(run_dir):
    cfg = make_cfg(
        run_dir,
        {
            "ghost": {
                "type": "livox",
                "host": "127.0.0.1",
                "device_ip": "127.0.0.99",
                **EPHEMERAL,
                "control_timeout": 0.2,
                "control_retries": 1,
            }
        },
    )
    def gave_up(got, status):  # 1.2 s on an idle machine
        d = status["devices"]["ghost"]
        return d["counters"].get("configure_failures", 0) >= 1 and "no ACK after 2 attempt(s)" in d["detail"]

    app, got, status = run_async(run_app(cfg, 20.0, until=gave_up))
    d = status["devices"]["ghost"]
    assert d["counters"]["configure_failures"] >= 1 and d["counters"]["control_timeouts"] >= 1
    assert "control: parameter config to 127.0.0.99: no ACK after 2 attempt(s)" in d["detail"]
    assert d["state"] in ("connected", "stale")
    assert status["tasks"]["device:ghost"]["state"] == "running"


def test_reconfigures_after_silence(run_dir):
    cfg = make_cfg(
        run_dir,
        {"mid": {"type": "livox-emulator", "device_ip": "127.0.0.78", **EPHEMERAL, "reconfigure_after": 0.6}},
    )
    state: Dict[str, Any] = {}

    async def during(app, seen):
        twin = seen.get("twins", {}).get("mid")
        if twin is None:
            return
        if "t" not in state and twin.counters["point_packets"] > 1000:
            # as if the sensor rebooted into standby and forgot where to send
            twin.state.params[lc.KEY_WORK_MODE] = lc.u8(lc.WORK_MODE_STANDBY)
            twin.state.params[lc.KEY_IMU_DATA_EN] = lc.u8(0)
            state["t"] = time.monotonic()
            state["twin"] = twin

    def flowing_again(got, status):  # 3 s on an idle machine
        c = counters(status, "mid")
        clouds = [m for m in got["cloud"] if isinstance(m, PointCloud)]
        return (
            "t" in state and c.get("reconfigures", 0) >= 1 and bool(clouds) and clouds[-1].recv > state["t"] + 0.6
        )

    app, got, status = run_async(run_app(cfg, 20.0, during=during, until=flowing_again))
    c = counters(status, "mid")
    assert c["reconfigures"] >= 1 and c["configures"] >= 2
    last = [m for m in got["cloud"] if isinstance(m, PointCloud)][-1]
    assert last.recv > state["t"] + 0.6  # points flowed again after the re-configuration


# -- scout decode livox ---------------------------------------------------------------------------------

SENSOR = ("192.168.1.12", 56300)
HOST = ("192.168.1.5", 56301)


def capture_packets() -> Tuple[List[bytes], List[bytes]]:
    from runtime.sim.world import World

    class Still:
        def pose_at(self, t):
            return (8.25, 9.3, 0.3)

    src = PacketSource(EmulatorOptions(range_noise=0.0), World.default(), Still())
    pts = src.point_packets(0.0, 250, 1, 0)
    imu = [src.imu_packet(k * 0.005) for k in range(25)]
    return pts, imu


def write_pcap(path: Path, pts: List[bytes], imu: List[bytes]) -> None:
    from drivers.formats.pcap import PcapWriter

    with PcapWriter(str(path)) as w:
        t = 1000.0
        ack = lc.build_frame(lc.ControlFrame(cmd_id=0x0100, seq=1, cmd_type=lc.ACK, sender_type=1, data=b"\0\0\0"))
        w.write_udp(t, SENSOR[0], 56100, HOST[0], 56101, ack)
        for i, p in enumerate(pts):
            t += 0.00048
            w.write_udp(t, *SENSOR, *HOST, p)
            if i % 10 == 0:
                w.write_udp(t, SENSOR[0], 56400, HOST[0], 56401, imu[i // 10])
        w.write_udp(t, *SENSOR, *HOST, b"\x00\x01garbage")
        w.write_udp(t, "192.168.1.77", 56300, *HOST, pts[0])  # another sensor


def decode_cli(capsys, *argv: str) -> Tuple[List[Dict[str, Any]], Dict[str, Any]]:
    from runtime.cli import main

    assert main(["decode", "livox", *argv]) == 0
    cap = capsys.readouterr()
    lines = [json.loads(x) for x in cap.out.splitlines()]
    summary = json.loads(cap.err.strip().split("livox: ", 1)[1])
    return lines, summary


def test_decode_pcap_per_packet(tmp_path, capsys):
    pts, imu = capture_packets()
    path = tmp_path / "mid360.pcap"
    write_pcap(path, pts, imu)
    lines, summary = decode_cli(capsys, str(path))
    kinds = [o["type"] for o in lines]
    assert kinds.count("points") == 251 and kinds.count("imu") == 25 and kinds.count("control") == 1
    assert summary["rejected"] == {"short": 1} or summary["rejected"] == {"length": 1}
    first = next(o for o in lines if o["type"] == "points" and o["source"] == "192.168.1.12:56300")
    ref = wire.decode_packet(pts[0])
    assert first["udp_cnt"] == 0 and first["timestamp_ns"] == ref.header.timestamp
    assert first["points_valid"] == ref.xyz.shape[0]
    np.testing.assert_allclose(np.array(first["xyz_refl_tag"])[:, :3], ref.xyz, atol=1e-4)
    im = next(o for o in lines if o["type"] == "imu")
    assert im["accel"][2] == pytest.approx(9.80665, abs=0.05)
    ctl = next(o for o in lines if o["type"] == "control")
    assert ctl["cmd"] == "parameter config" and ctl["ack"] is True


def test_decode_pcap_frames_and_source_filter(tmp_path, capsys):
    pts, imu = capture_packets()
    path = tmp_path / "mid360.pcapng"
    from drivers.formats.pcap import PcapngWriter

    with PcapngWriter(str(path)) as w:
        for i, p in enumerate(pts):
            w.write_udp(2000.0 + i * 0.00048, *SENSOR, *HOST, p)
        w.write_udp(2000.2, "192.168.1.77", 56300, *HOST, pts[5])
    lines, summary = decode_cli(capsys, str(path), "--frames", "--device-ip", "192.168.1.12", "--no-points")
    assert [o["type"] for o in lines] == ["frame", "frame"]
    assert sum(o["points"] for o in lines) == sum(wire.decode_packet(p).xyz.shape[0] for p in pts)
    assert summary["rejected"] == {"other_source": 1}
    assert summary["streams"]["192.168.1.12"]["point_packets"] == 250


def test_decode_raw_payloads_with_garbage(tmp_path, capsys):
    pts, imu = capture_packets()
    path = tmp_path / "mid360.bin"
    path.write_bytes(b"\x07" * 11 + b"".join(pts[:20]) + b"\xff" * 5 + imu[0] + b"\x00" * 3)
    lines, summary = decode_cli(capsys, str(path))
    assert [o["type"] for o in lines].count("points") == 20 and lines[-1]["type"] == "imu"
    assert summary["raw_skipped_bytes"] == 11 + 5 + 3


def test_decode_missing_file_is_a_clean_error(tmp_path, capsys):
    from runtime.cli import main

    assert main(["decode", "livox", str(tmp_path / "nope.pcap")]) == 1
    assert "nope.pcap" in capsys.readouterr().err


def test_bench_decode_reports_line_rate_multiple():
    r = dev_decode.bench_decode()
    assert set(r) >= {"type1", "type2", "type3", "line_rate_multiple"}
    assert r["type1"]["points_per_s"] == pytest.approx(r["type1"]["packets_per_s"] * 96, rel=0.01)
    print(json.dumps(r))


def test_feeder_is_deterministic_for_replay(run_dir):
    from runtime import wire as codec_wire
    from runtime.devices.base import DeviceContext

    cfg = make_cfg(run_dir, {"mid": {"type": "livox", "host": "127.0.0.1", "device_ip": "192.168.1.12"}})
    pts, imu = capture_packets()
    runs = []
    for _ in range(2):
        app = App(cfg)
        ctx = DeviceContext(app, "mid", cfg.devices["mid"])
        subs = [app.bus.subscribe(t, "t", depth=1000, policy="all") for t in ("cloud", "imu.livox")]
        feed = dev.feeder(ctx)
        for i, p in enumerate(pts):
            feed(p, 100.0 + i * 0.00048, "192.168.1.12:56300")
            if i % 10 == 0:
                feed(imu[i // 10], 100.0 + i * 0.00048, "192.168.1.12:56400")
        feed(pts[3], 100.2, "192.168.1.99:56300")  # another sensor's packet: ignored
        feed.flush()
        runs.append([codec_wire.encode(m) for s in subs for m in s.drain()])
        assert feed.foreign == 1
    assert runs[0] == runs[1]
    assert len(runs[0]) == 2 + 25 - feed.decoder.counters()["imu_warmup"]


# -- scout run ------------------------------------------------------------------------------------------


def test_scout_run_with_the_example_config(run_dir):
    env = dict(os.environ, SCOUT_RUN_DIR=str(run_dir), OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "runtime.cli", "run", "--config", str(REPO / "tests" / "livox_example.toml")],
        cwd=str(REPO),
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        from runtime.control import ControlClientError, request

        sock = str(run_dir / "scout-livox.sock")
        status = None
        # 20 frames (a few seconds when idle, start-up included); CI's shared cores took longer than
        # 20 s (13 frames), so the bound is generous: the condition ends the wait
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            time.sleep(0.3)
            try:
                status = request(sock, "status", timeout=2.0)
            except ControlClientError:
                continue
            c = status["devices"]["mid360"]["counters"]
            if c.get("frames", 0) >= 20:
                break
        assert status is not None, "the service never answered"
        d = status["devices"]["mid360"]
        assert d["state"] == "connected" and d["counters"]["frames"] >= 20, d
        assert d["counters"]["lost"] == 0 and d["counters"]["late"] == 0 and d["counters"]["kernel_drops"] == 0
        assert status["rss_mb"] < 300
    finally:
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, out.decode(errors="replace")[-2000:]
    assert b"sensor set to standby" in out


def test_decode_frames_are_assembled_per_sender(tmp_path, capsys):
    """issue 14: with two Mid-360s in one capture, --frames builds each sender's frames apart."""
    pts, imu = capture_packets()
    path = tmp_path / "two.pcap"
    from drivers.formats.pcap import PcapWriter

    other = "192.168.1.77"
    with PcapWriter(str(path)) as w:
        for i, p in enumerate(pts):
            w.write_udp(3000.0 + i * 0.00048, *SENSOR, *HOST, p)
            w.write_udp(3000.0 + i * 0.00048, other, 56300, *HOST, p)
    lines, summary = decode_cli(capsys, str(path), "--frames", "--no-points")
    by_src: Dict[str, int] = {}
    for o in lines:
        assert o["type"] == "frame"
        ip = o["source"].rsplit(":", 1)[0]
        by_src[ip] = by_src.get(ip, 0) + o["points"]
    total = sum(wire.decode_packet(p).xyz.shape[0] for p in pts)
    assert by_src == {SENSOR[0]: total, other: total}
    assert summary["streams"][SENSOR[0]]["point_packets"] == summary["streams"][other]["point_packets"] == len(pts)
