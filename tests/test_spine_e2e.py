"""End to end: `scout run` as a subprocess with config/sim.toml; status; sd_notify; SIGTERM."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _wait_for(pred, timeout=15.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.mark.parametrize("loop", ["asyncio", "uvloop"])
def test_run_status_sigterm(tmp_path, loop):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    notify = tmp_path / "notify.sock"
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(str(notify))
    rx.settimeout(15)
    env = dict(os.environ, SCOUT_RUN_DIR=str(run_dir), NOTIFY_SOCKET=str(notify), SCOUT_LOOP=loop)
    cmd = [sys.executable, "-m", "runtime.cli"]
    proc = subprocess.Popen(
        cmd + ["run", "--config", str(REPO / "config" / "sim.toml")],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        first = rx.recv(4096).decode()
        assert first.startswith("READY=1"), first
        out = subprocess.run(cmd + ["status", "--json", "--config", str(REPO / "config" / "sim.toml")],
                             cwd=REPO, env=env, capture_output=True, text=True, timeout=30)
        assert out.returncode == 0, out.stderr
        st = json.loads(out.stdout)
        assert st["profile"] == "sim" and st["state"] == "running"
        assert st["loop"] == loop
        assert "stall-probe" in st["tasks"] and "health" in st["tasks"]
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=15)
        assert rc == 0, proc.stderr.read()
        assert time.monotonic() - t0 < 10.0
        rest = []
        rx.settimeout(0.5)
        try:
            while True:
                rest.append(rx.recv(4096).decode())
        except socket.timeout:
            pass
        assert "STOPPING=1" in rest
        assert not (run_dir / "scout-sim.sock").exists()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_status_without_service_is_a_clear_error(tmp_path):
    env = dict(os.environ, SCOUT_RUN_DIR=str(tmp_path))
    out = subprocess.run([sys.executable, "-m", "runtime.cli", "status", "--config", str(REPO / "config" / "sim.toml")],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=30)
    assert out.returncode == 1
    assert "no Scout service is running" in out.stderr


def test_bad_config_refuses_to_start(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[control]\nsocket = 5\n')
    out = subprocess.run([sys.executable, "-m", "runtime.cli", "run", "--config", str(bad)],
                         cwd=REPO, capture_output=True, text=True, timeout=30)
    assert out.returncode == 1
    assert "control.socket: expected str, got int" in out.stderr


def test_every_subcommand_has_help():
    from runtime.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for name, p in sub.choices.items():
        text = p.format_help()
        assert name in text and len(text) > 40
