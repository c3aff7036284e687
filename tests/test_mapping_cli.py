"""`scout map ...` against a real `scout run` subprocess: start, status, save, SIGTERM while mapping
saves before exit; and a clear error when no service runs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CMD = [sys.executable, "-m", "runtime.cli"]


def write_cfg(tmp_path: Path, **mapping) -> Path:
    extra = "".join(f"{k} = {json.dumps(v)}\n" for k, v in mapping.items())
    p = tmp_path / "scout.toml"
    p.write_text(
        f'[control]\nsocket = "{tmp_path}/ctl.sock"\n[logging]\nlevel = "info"\n'
        f'[mapping]\nmaps_dir = "{tmp_path}/maps"\nautosave_interval = 0.0\n{extra}'
    )
    return p


def scout(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run(CMD + list(args), cwd=REPO, capture_output=True, text=True, timeout=timeout)


def test_no_service_is_a_clear_error(tmp_path):
    cfg = write_cfg(tmp_path)
    for action in ("start", "stop", "save", "status"):
        r = scout("map", action, "--config", str(cfg))
        assert r.returncode == 1
        assert "no Scout service is running" in r.stderr and str(tmp_path / "ctl.sock") in r.stderr
    r = scout("map")
    assert r.returncode == 2 and "start" in r.stdout


@pytest.mark.parametrize("loop", ["asyncio", "uvloop"])
def test_map_commands_and_sigterm_while_mapping(tmp_path, loop):
    cfg = write_cfg(tmp_path)
    env = dict(os.environ, SCOUT_LOOP=loop)
    proc = subprocess.Popen(CMD + ["run", "--config", str(cfg)], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 20
        while not (tmp_path / "ctl.sock").exists():
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, "service did not start"
            time.sleep(0.05)
        r = scout("map", "stop", "--config", str(cfg))
        assert r.returncode == 1 and "not mapping" in r.stderr
        r = scout("map", "start", "--config", str(cfg))
        assert r.returncode == 0, r.stderr
        assert r.stdout.startswith("state: mapping") and "session: " in r.stdout
        r = scout("map", "status", "--json", "--config", str(cfg))
        st = json.loads(r.stdout)
        assert st["state"] == "mapping" and st["maps_dir"] == str(tmp_path / "maps")
        folder = Path(st["folder"])
        r = scout("map", "save", "--config", str(cfg))
        assert r.returncode == 0 and "saved: " + str(folder) in r.stdout
        r = scout("status", "--json", "--config", str(cfg))
        full = json.loads(r.stdout)
        assert full["mapping"]["state"] == "mapping" and "map: mapping" in full["summary"]
        r = scout("status", "--config", str(cfg))  # the human block by default
        assert r.returncode == 0 and "mapping: mapping; session " in r.stdout and "loop stall: p50" in r.stdout
        (folder / "session.json").unlink()  # so the file we check next comes from the SIGTERM save
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=30)
        err = proc.stderr.read()
        assert rc == 0, err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "saving session" in err
    names = sorted(p.name for p in folder.iterdir())
    assert names == ["map.pgm", "map.png", "map.yaml", "session.json", "session.mcap", "trajectory.tum"]
    info = json.loads((folder / "session.json").read_text())
    assert info["saved_because"] == "stop"
    assert os.readlink(tmp_path / "maps" / "latest") == folder.name
