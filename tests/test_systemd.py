"""The shipped unit: required settings, `systemd-analyze verify`, and its ExecStart actually starting."""

from __future__ import annotations

import os
import shlex
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
UNIT = REPO / "systemd" / "scout.service"


def _settings():
    out = {}
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith(("#", "[")) and "=" in line:
            k, v = line.split("=", 1)
            out.setdefault(k, []).append(v)
    return out


def test_unit_has_the_required_settings():
    s = _settings()
    assert s["Type"] == ["notify"] and s["NotifyAccess"] == ["main"]
    assert s["Restart"] == ["on-failure"]
    assert int(s["WatchdogSec"][0]) > 0
    assert int(s["TimeoutStopSec"][0]) >= 30  # enough for motor STOP + a map save
    assert s["ProtectSystem"] == ["strict"] and s["NoNewPrivileges"] == ["yes"]
    assert s["DevicePolicy"] == ["closed"] and len(s["DeviceAllow"]) >= 4
    assert "StateDirectory" in s and "RuntimeDirectory" in s
    assert set(s["SupplementaryGroups"][0].split()) >= {"dialout", "i2c", "gpio", "input"}
    assert "CPUSchedulingPolicy" not in s  # no realtime FIFO scheduling
    assert "Nice" in s


def test_default_paths_match_the_unit():
    from runtime.config import parse

    cfg = parse({})
    s = _settings()
    assert cfg.control.socket.startswith(f"/run/{s['RuntimeDirectory'][0]}/")
    assert cfg.mapping.maps_dir.startswith(f"/var/lib/{s['StateDirectory'][0]}/")


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not available")
def test_systemd_analyze_verify(tmp_path):
    scout = shutil.which("scout") or str(Path(sys.executable).with_name("scout"))
    unit = tmp_path / "scout.service"
    unit.write_text(UNIT.read_text().replace("/opt/scout/venv/bin/scout", scout))
    out = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True)
    problems = [l for l in (out.stdout + out.stderr).splitlines() if "scout.service" in l]
    assert out.returncode == 0 and not problems, out.stdout + out.stderr


def test_execstart_line_starts_against_sim_config(tmp_path):
    """Run the unit's ExecStart (binary and config swapped for this checkout) the way systemd would."""
    argv = shlex.split(_settings()["ExecStart"][0])
    assert argv[1:3] == ["run", "--config"]
    scout = shutil.which("scout") or str(Path(sys.executable).with_name("scout"))
    if not Path(scout).exists():
        pytest.skip("scout console script not installed")
    argv = [scout] + argv[1:3] + [str(REPO / "config" / "sim.toml")]
    notify = tmp_path / "n.sock"
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(str(notify))
    rx.settimeout(20)
    env = dict(os.environ, NOTIFY_SOCKET=str(notify), SCOUT_RUN_DIR=str(tmp_path), WATCHDOG_USEC="1000000",
               WATCHDOG_PID="")
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        assert rx.recv(4096).startswith(b"READY=1")
        got = set()
        for _ in range(20):
            got.add(rx.recv(4096).split(b"\n")[0].split(b"=")[0])
            if b"WATCHDOG" in got:
                break
        assert b"WATCHDOG" in got
        proc.terminate()
        assert proc.wait(timeout=20) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()


# -- sandbox (systemd/HARDENING.md) -----------------------------------------------------------------

EXPOSURE_LIMIT = 3.5  # issue 14 item 12: at most 3.5 ("OK"); the shipped unit measures 1.4 on systemd 252


def test_unit_has_the_sandbox_settings():
    """Each setting HARDENING.md counts on is there with its value (runs without systemd)."""
    s = {k: " ".join(v) for k, v in _settings().items()}
    want = {
        "CapabilityBoundingSet": "", "AmbientCapabilities": "", "PrivateMounts": "yes",
        "ProtectKernelModules": "yes", "ProtectKernelTunables": "yes", "ProtectKernelLogs": "yes",
        "ProtectControlGroups": "yes", "ProtectClock": "yes", "ProtectHostname": "yes",
        "ProtectProc": "invisible", "RestrictNamespaces": "yes", "RestrictRealtime": "yes",
        "RestrictSUIDSGID": "yes", "RemoveIPC": "yes", "LockPersonality": "yes",
        "MemoryDenyWriteExecute": "yes", "SystemCallArchitectures": "native",
        "SystemCallErrorNumber": "EPERM", "IPAddressDeny": "any", "UMask": "0007",
    }
    assert {k: s.get(k) for k in want} == want
    assert _settings()["SystemCallFilter"] == ["@system-service", "~@privileged @resources"]
    assert set(s["RestrictAddressFamilies"].split()) == {"AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK"}
    # Left out on purpose (HARDENING.md says why): each would cut Scout off from its devices or data.
    for key in ("PrivateDevices", "PrivateNetwork", "PrivateUsers", "ProcSubset", "DynamicUser"):
        assert key not in s, key


def test_ip_allow_list_covers_the_sensor_defaults():
    """The sensors' default addresses (and the Livox discovery broadcast) pass IPAddressAllow=."""
    import ipaddress

    import msgspec

    from runtime import registry

    allowed = []
    for entry in " ".join(_settings()["IPAddressAllow"]).split():
        allowed += (["127.0.0.0/8", "::1/128"] if entry == "localhost" else [entry])
    nets = [ipaddress.ip_network(a) for a in allowed]

    def default(type_name, field):
        cfg = registry.device(type_name).config
        return next(f.default for f in msgspec.structs.fields(cfg) if f.name == field)

    for type_name, field in (("lakibeam", "device_ip"), ("livox", "device_ip"), ("livox", "host"),
                             ("livox", "discovery_address")):
        addr = ipaddress.ip_address(default(type_name, field))
        assert any(addr in n for n in nets), f"{type_name}.{field} = {addr} is outside IPAddressAllow"
    assert any(ipaddress.ip_address("192.168.8.2") in n for n in nets)  # Lakibeam1 over USB-C (protocols.md)


def _exposure(unit: Path):
    """``systemd-analyze security --offline=true`` overall figure, or None when this systemd lacks it."""
    out = subprocess.run(["systemd-analyze", "security", "--offline=true", "--no-pager", str(unit)],
                         capture_output=True, text=True)
    text = out.stdout + out.stderr
    for line in text.splitlines():
        if "Overall exposure level" in line:
            return float(line.split(":", 1)[1].split()[0]), text
    return None, text


@pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                    reason="systemd-analyze not installed (Debian: apt-get install systemd); the unit's "
                           "settings are still checked by test_unit_has_the_sandbox_settings")
def test_systemd_analyze_security_exposure(tmp_path):
    unit = tmp_path / "scout.service"
    unit.write_text(UNIT.read_text())
    level, text = _exposure(unit)
    if level is None and "offline" in text:
        pytest.skip("this systemd-analyze has no --offline (systemd < 250)")
    assert level is not None, text
    assert level <= EXPOSURE_LIMIT, text
