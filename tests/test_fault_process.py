"""Process faults of a real ``scout run`` that are not covered elsewhere (audit: docs/benchmarks.md):

* SIGTERM while a map save is in progress: the save completes, the shutdown save follows, exit 0, the
  session folder is complete, consistent and loadable;
* kill -9 while mapping, and kill -9 in the middle of a save: the previous map is intact (byte for
  byte) and loadable, and the next start recovers the interrupted save;
* a corrupt config file (truncated, binary, a typo): the service refuses to start and says why.

The service maps live data from the WT61C and Lakibeam1 twins (emulator device types). To land a signal
inside a save deterministically, its storage is made slow: the child process is ``scout run`` with the
map writer's fsync indirection (``drivers.formats.atomic._fsync``, the hook the map-file tests inject
failures through) sleeping before each real fsync, as on a slow SD card.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

import pytest

from runtime.control import request
from tests.conftest import REPO
from tests.test_mapfiles_format import nav2_load

BOOT = r"""
import sys, time
from drivers.formats import atomic
delay = float(sys.argv[2])
if delay > 0:
    real = atomic._fsync
    def slow_fsync(fd):  # slow storage: every fsync takes `delay` s longer
        time.sleep(delay)
        real(fd)
    atomic._fsync = slow_fsync
from runtime.cli import main
sys.exit(main(["run", "--config", sys.argv[1]]))
"""

FILES = ["map.pgm", "map.png", "map.yaml", "session.json", "session.mcap", "trajectory.tum"]


def write_cfg(tmp: Path, ip: str) -> Path:
    p = tmp / "scout.toml"
    p.write_text(f"""
profile = "fault-test"
[control]
socket = "{tmp}/ctl.sock"
[logging]
level = "info"
[runtime]
shutdown_timeout = 30.0
[mapping]
maps_dir = "{tmp}/maps"
autosave_interval = 0.0
[devices.imu]
type = "wt61c-emulator"
motion = "scenario"
[devices.lidar]
type = "lakibeam-emulator"
host = "127.0.0.1"
port = 0
device_ip = "{ip}"
frequency = 10
resolution = 0.25
[devices.lidar.emulator]
source_port = 0
""")
    return p


class Service:
    def __init__(self, tmp: Path, cfg: Path, slow_fsync: float = 0.0) -> None:
        self.tmp = tmp
        self.sock = str(tmp / "ctl.sock")
        self.log = open(tmp / f"scout-{time.monotonic_ns()}.log", "w+")
        env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.proc = subprocess.Popen([sys.executable, "-c", BOOT, str(cfg), str(slow_fsync)], cwd=REPO, env=env,
                                     stdout=self.log, stderr=subprocess.STDOUT, text=True)
        deadline = time.monotonic() + 30
        while True:
            assert self.proc.poll() is None, self.output()
            assert time.monotonic() < deadline, "service did not start: " + self.output()
            try:
                st = request(self.sock, "status", timeout=2.0)
                if all(d["state"] == "connected" for d in st["devices"].values()):
                    break
            except Exception:  # noqa: BLE001 - not up yet
                pass
            time.sleep(0.05)

    def call(self, cmd: str, args: Optional[Dict[str, Any]] = None, timeout: float = 30.0) -> Any:
        return request(self.sock, cmd, args, timeout)

    def output(self) -> str:
        self.log.flush()
        self.log.seek(0)
        return self.log.read()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.log.close()


def staged(folder: Path) -> List[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def snapshot(folder: Path) -> Dict[str, bytes]:
    return {n: (folder / n).read_bytes() for n in FILES}


def loadable(folder: Path) -> Dict[str, Any]:
    """Load like Nav2's map_server would, and check the session files agree with each other."""
    m = nav2_load(folder / "map.yaml")
    info = json.loads((folder / "session.json").read_text())
    assert (m["width"], m["height"]) == (info["map"]["width"], info["map"]["height"])
    assert (folder / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (folder / "trajectory.tum").read_text()
    return info


def save_in_thread(svc: Service, out: Dict[str, Any]) -> threading.Thread:
    def go() -> None:
        try:
            out["reply"] = svc.call("map.save", timeout=60.0)
        except Exception as e:  # noqa: BLE001 - the service may die or close the socket on purpose
            out["error"] = f"{type(e).__name__}: {e}"

    t = threading.Thread(target=go, daemon=True)
    t.start()
    return t


def wait_staged(folder: Path, timeout: float = 10.0) -> List[str]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        s = [n for n in staged(folder) if n.endswith(".new")]
        if s:
            return s
        time.sleep(0.002)
    raise AssertionError("the save never started writing")


def test_sigterm_during_a_save_completes_it_then_exits_cleanly(tmp_path: Path) -> None:
    cfg = write_cfg(tmp_path, "127.0.0.83")
    svc = Service(tmp_path, cfg, slow_fsync=0.15)
    try:
        folder = Path(svc.call("map.start")["folder"])
        time.sleep(0.5)
        out: Dict[str, Any] = {}
        th = save_in_thread(svc, out)
        during = wait_staged(folder)
        svc.proc.send_signal(signal.SIGTERM)
        rc = svc.proc.wait(timeout=60)
        th.join(10)
        log = svc.output()
    finally:
        svc.close()
    assert during  # the signal arrived while the save was writing its files
    assert rc == 0, log
    assert "shutting down while mapping: saving session" in log
    assert sorted(p.name for p in folder.iterdir()) == FILES  # complete, no staged files or journal left
    info = loadable(folder)
    assert info["saved_because"] == "stop"  # the shutdown save ran after the one in progress
    assert os.readlink(tmp_path / "maps" / "latest") == folder.name
    # the save that SIGTERM interrupted completed and was answered before the socket closed
    assert "reply" in out, out
    last = out["reply"]["last_save"]
    assert last["ok"] and last["why"] == "snapshot" and out["reply"]["path"] == str(folder)


def test_kill_9_while_mapping_and_during_a_save_keeps_the_previous_map(tmp_path: Path) -> None:
    cfg = write_cfg(tmp_path, "127.0.0.84")
    maps = tmp_path / "maps"
    # 1. kill -9 while mapping (between saves): the snapshot on disk is untouched
    svc = Service(tmp_path, cfg)
    try:
        f1 = Path(svc.call("map.start")["folder"])
        time.sleep(0.3)
        svc.call("map.save")
        before1 = snapshot(f1)
        time.sleep(0.5)  # mapping goes on
        svc.proc.send_signal(signal.SIGKILL)
        svc.proc.wait(10)
    finally:
        svc.close()
    assert snapshot(f1) == before1 and staged(f1) == []
    loadable(f1)
    # 2. kill -9 in the middle of a save (slow storage, so the kill lands between staging and commit)
    svc = Service(tmp_path, cfg, slow_fsync=0.2)
    try:
        f2 = Path(svc.call("map.start")["folder"])
        assert f2 != f1
        time.sleep(0.3)
        svc.call("map.save", timeout=60)
        before2 = snapshot(f2)
        time.sleep(0.3)
        out: Dict[str, Any] = {}
        save_in_thread(svc, out)
        wait_staged(f2)
        svc.proc.send_signal(signal.SIGKILL)
        svc.proc.wait(10)
    finally:
        svc.close()
    left = staged(f2)
    assert left, "the kill did not land inside the save"
    assert snapshot(f2) == before2  # the previous version of every file is intact
    loadable(f2)
    # 3. the next start recovers the interrupted save: no leftovers, the same complete map
    svc = Service(tmp_path, cfg)
    try:
        st = svc.call("map.status")
        svc.proc.send_signal(signal.SIGTERM)
        assert svc.proc.wait(30) == 0, svc.output()
    finally:
        svc.close()
    assert staged(f2) == [] and snapshot(f2) == before2
    loadable(f2)
    assert snapshot(f1) == before1
    assert st["state"] == "idle"
    assert os.readlink(maps / "latest") == f2.name


CORRUPT = {
    # cut inside a string, as a write interrupted by a power cut leaves it
    "truncated": lambda shipped: shipped[: shipped.index(b'port = "/dev/scout-imu"') + 12],
    "binary": lambda shipped: b"\x00\xff\xfe\x01 scout \x80\x81" * 20,
    "typo": lambda shipped: shipped.replace(b"resolution = 0.05", b"resolutoin = 0.05"),
    "bad value": lambda shipped: shipped.replace(b"baud = 115200", b"baud = 115201"),
}


@pytest.mark.parametrize("kind", sorted(CORRUPT))
def test_corrupt_config_refuses_to_start_and_says_why(tmp_path: Path, kind: str) -> None:
    shipped = (REPO / "config" / "handheld.toml").read_bytes()
    bad = CORRUPT[kind](shipped)
    assert bad != shipped
    path = tmp_path / "scout.toml"
    path.write_bytes(bad)
    r = subprocess.run([sys.executable, "-m", "runtime.cli", "run", "--config", str(path)], cwd=REPO,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 1
    assert "Traceback" not in r.stderr
    assert str(path) in r.stderr
    expect = {
        "truncated": "TOML syntax error",
        "binary": "not UTF-8 text",
        "typo": "mapping.resolutoin: unknown key",
        "bad value": "devices.imu.baud",
    }[kind]
    assert expect in r.stderr, r.stderr
