"""Atomic saves: injected failures (disk full, I/O error, permission, read-only), real tiny and
read-only file systems when this machine allows mounts, interrupted commits, and kill -9 at random
moments of saving in a loop: the previous map must always load."""

from __future__ import annotations

import errno
import json
import math
import os
import random
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from algos.grid import OccupancyGrid
from drivers.formats import atomic
from runtime import mapsave
from tests.test_mapfiles_format import nav2_load, parse_yaml_subset
from tests import product_params as pp


def versioned_grid(v: int, res: float = 0.1, beams: int = 90) -> OccupancyGrid:
    """A map whose extent depends on ``v`` (so mismatched map.yaml/map.pgm pairs are detectable)."""
    g = OccupancyGrid(pp.grid(resolution=res, max_range=6.0, tile_size=32))
    reach = 1.0 + (v % 7) * 0.7
    ang = np.linspace(-math.pi, math.pi, beams, endpoint=False)
    for _ in range(4):
        g.integrate((0.05, 0.05, 0.0), np.full(beams, reach), ang)
    return g


def save_version(folder: Path, v: int, res: float = 0.1, beams: int = 90) -> mapsave.SaveResult:
    traj = np.array([[float(v), 0.0, 0.0, 0.0], [float(v) + 1, 0.1, 0.0, 0.0]])
    meta = {"version": v, "res": res, "beams": beams}
    return mapsave.save_session(folder, versioned_grid(v, res, beams), traj, meta)


def check_consistent(folder: Path) -> int:
    """Load the folder like Nav2 would and check every file belongs to the same save; returns it."""
    info = json.loads((folder / "session.json").read_text())
    v = info["version"]
    m = nav2_load(folder / "map.yaml")
    assert (m["width"], m["height"]) == (info["map"]["width"], info["map"]["height"])
    assert m["origin"][:2] == pytest.approx(info["map"]["origin"][:2])
    expect = versioned_grid(v, info["res"], info["beams"]).classify(0.65, 0.196)[0]
    assert np.array_equal(m["data"].reshape(m["height"], m["width"]), expect)
    first = (folder / "trajectory.tum").read_text().splitlines()[1].split()[0]
    assert float(first) == v
    assert (folder / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    return v


def leftovers(folder: Path):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


# -- injected failures -------------------------------------------------------------------------------


def _snapshot(folder: Path):
    return {p.name: p.read_bytes() for p in folder.iterdir()}


@pytest.mark.parametrize(
    "where, err, reason",
    [
        ("_write", errno.ENOSPC, "no space left on device"),
        ("_write", errno.EDQUOT, "disk quota exceeded"),
        ("_fsync", errno.EIO, "input/output error (failing storage?)"),
        ("_open", errno.EACCES, "permission denied"),
        ("_open", errno.EROFS, "read-only file system"),
    ],
)
def test_failed_save_keeps_previous_files_and_says_why(tmp_path, monkeypatch, where, err, reason):
    save_version(tmp_path, 1)
    before = _snapshot(tmp_path)
    real = getattr(atomic, where)
    calls = {"n": 0}

    def failing(*a, **k):
        calls["n"] += 1
        if calls["n"] >= 3:  # let a couple of calls through: fail in the middle of the save
            raise OSError(err, os.strerror(err))
        return real(*a, **k)

    monkeypatch.setattr(atomic, where, failing)
    with pytest.raises(atomic.MapSaveError) as ei:
        save_version(tmp_path, 2)
    assert ei.value.reason == reason and ei.value.errno == err
    assert str(tmp_path) in ei.value.path
    monkeypatch.setattr(atomic, where, real)
    assert _snapshot(tmp_path) == before  # nothing changed, nothing left behind
    assert check_consistent(tmp_path) == 1


def test_disk_full_on_a_partial_write(tmp_path, monkeypatch):
    """os.write that accepts part of a buffer, then ENOSPC: the short file must not replace anything."""
    save_version(tmp_path, 3)
    real = atomic._write

    def short(fd, data):
        if len(data) > 100:
            real(fd, data[:100])
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd, data)

    monkeypatch.setattr(atomic, "_write", short)
    with pytest.raises(atomic.MapSaveError, match="no space left"):
        save_version(tmp_path, 4)
    monkeypatch.setattr(atomic, "_write", real)
    assert leftovers(tmp_path) == []
    assert check_consistent(tmp_path) == 3


def test_failure_after_the_commit_point_is_finished_by_recover(tmp_path, monkeypatch):
    save_version(tmp_path, 5)
    real = atomic._replace
    state = {"n": 0}

    def dies(src, dst):
        # Let the journal's own rename happen, then fail on the second data file.
        state["n"] += 1
        if state["n"] == 3:
            raise OSError(errno.EIO, "I/O error")
        return real(src, dst)

    monkeypatch.setattr(atomic, "_replace", dies)
    with pytest.raises(atomic.MapSaveError):
        save_version(tmp_path, 6)
    monkeypatch.setattr(atomic, "_replace", real)
    assert atomic.JOURNAL in leftovers(tmp_path)
    done = atomic.recover(tmp_path)
    assert done and "completed" in done[0]
    assert leftovers(tmp_path) == []
    assert check_consistent(tmp_path) == 6


def test_recover_rolls_back_a_save_that_died_before_its_commit_point(tmp_path):
    save_version(tmp_path, 7)
    (tmp_path / ".map.pgm.new").write_bytes(b"P5\n1 1\n255\n\x00")  # staged, no journal
    (tmp_path / ".map.yaml.tmp.123.456").write_bytes(b"half")
    done = atomic.recover(tmp_path)
    assert len(done) == 2 and leftovers(tmp_path) == []
    assert check_consistent(tmp_path) == 7


def test_atomic_write_replaces_or_keeps(tmp_path, monkeypatch):
    p = tmp_path / "f.txt"
    atomic.atomic_write(p, b"one")
    atomic.atomic_write(p, b"two")
    assert p.read_bytes() == b"two"
    monkeypatch.setattr(atomic, "_fsync", lambda fd: (_ for _ in ()).throw(OSError(errno.EIO, "x")))
    with pytest.raises(atomic.MapSaveError):
        atomic.atomic_write(p, b"three")
    assert p.read_bytes() == b"two" and sorted(x.name for x in tmp_path.iterdir()) == ["f.txt"]


def test_latest_link_and_session_folder_names(tmp_path):
    import datetime as dt

    when = dt.datetime(2026, 12, 12, 10, 3, 22)
    a = atomic.new_session_folder(tmp_path, when)
    b = atomic.new_session_folder(tmp_path, when)
    assert a.name == "2026-12-12T10-03-22" and b.name == "2026-12-12T10-03-22-2"
    latest = tmp_path / "latest"
    assert latest.is_symlink() and os.readlink(latest) == b.name
    atomic.point_latest(tmp_path, a)
    assert os.readlink(latest) == a.name
    assert [p.name for p in atomic.session_folders(tmp_path)] == [a.name, b.name]
    atomic.point_latest(tmp_path, None)
    assert not latest.exists() and not latest.is_symlink()


def test_check_writable(tmp_path, monkeypatch):
    assert atomic.check_writable(tmp_path / "new" / "dir") is None
    real = atomic._open
    monkeypatch.setattr(atomic, "_open", lambda *a, **k: (_ for _ in ()).throw(OSError(errno.EROFS, "ro")))
    assert "read-only file system" in atomic.check_writable(tmp_path)
    monkeypatch.setattr(atomic, "_open", real)


# -- real file systems (when this machine lets the tests mount) ---------------------------------------


def _mount(target: Path, opts: str) -> bool:
    if os.geteuid() != 0:
        return False
    target.mkdir(exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(target)], capture_output=True)
    return r.returncode == 0


def _umount(target: Path) -> None:
    subprocess.run(["umount", "-l", str(target)], capture_output=True)


def test_real_tiny_file_system_fills_up(tmp_path):
    mnt = tmp_path / "tiny"
    if not _mount(mnt, "size=256k"):
        pytest.skip("cannot mount a tmpfs here (needs root and CAP_SYS_ADMIN)")
    try:
        save_version(mnt, 1, res=0.1)  # small: fits
        before = _snapshot(mnt)
        with pytest.raises(atomic.MapSaveError) as ei:
            save_version(mnt, 2, res=0.005, beams=720)  # 2,000 x 2,000 px: does not fit
        assert ei.value.reason == "no space left on device"
        assert _snapshot(mnt) == before
        assert check_consistent(mnt) == 1
        assert atomic.check_writable(mnt) is None  # the small probe still fits
    finally:
        _umount(mnt)


def test_real_read_only_file_system(tmp_path):
    mnt = tmp_path / "ro"
    if not _mount(mnt, "size=1m"):
        pytest.skip("cannot mount a tmpfs here (needs root and CAP_SYS_ADMIN)")
    try:
        save_version(mnt, 1)
        r = subprocess.run(["mount", "-o", "remount,ro", str(mnt)], capture_output=True)
        if r.returncode != 0:
            pytest.skip("cannot remount read-only here")
        with pytest.raises(atomic.MapSaveError) as ei:
            save_version(mnt, 2)
        assert ei.value.reason == "read-only file system"
        assert "read-only file system" in atomic.check_writable(mnt)
        assert check_consistent(mnt) == 1
    finally:
        _umount(mnt)


def test_real_permission_denied(tmp_path):
    """A folder this user may not write: as root, a forked child drops to nobody first."""
    folder = tmp_path / "locked"
    folder.mkdir()
    save_version(folder, 1)
    os.chmod(folder, 0o755)
    os.chmod(tmp_path, 0o755)
    rd, wr = os.pipe()
    pid = os.fork()
    if pid == 0:  # child
        try:
            os.close(rd)
            if os.geteuid() == 0:
                os.setgid(65534)
                os.setuid(65534)
            else:
                os.chmod(folder, 0o555)
            try:
                save_version(folder, 2)
                msg = "saved"
            except atomic.MapSaveError as e:
                msg = e.reason
            os.write(wr, msg.encode())
        finally:
            os._exit(0)
    os.close(wr)
    msg = os.read(rd, 200).decode()
    os.waitpid(pid, 0)
    os.close(rd)
    os.chmod(folder, 0o755)
    assert msg == "permission denied"
    assert check_consistent(folder) == 1


# -- kill -9 while saving ----------------------------------------------------------------------------


def _kill_rounds(tmp_path: Path, rounds: int) -> dict:
    folder = tmp_path / "session"
    folder.mkdir()
    save_version(folder, 0, res=0.02, beams=360)
    rng = random.Random(1234)
    stats = {"interrupted": 0, "versions": set()}
    v0 = 1
    for k in range(rounds):
        rd, wr = os.pipe()
        pid = os.fork()
        if pid == 0:  # child: save new versions back to back until killed
            try:
                os.close(rd)
                v = v0 + 1000 * k
                os.write(wr, b"go")
                while True:
                    save_version(folder, v, res=0.02, beams=360)
                    v += 1
            finally:
                os._exit(1)
        os.close(wr)
        assert os.read(rd, 2) == b"go"
        time.sleep(rng.uniform(0.0, 0.12))
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        os.close(rd)
        # Before recovery every final file is a complete file of some save.
        for name in ("map.yaml", "session.json"):
            parse = parse_yaml_subset if name.endswith("yaml") else json.loads
            parse((folder / name).read_text())
        if leftovers(folder):
            stats["interrupted"] += 1
        atomic.recover(folder)  # what the service does at start-up and before each save
        assert leftovers(folder) == []
        stats["versions"].add(check_consistent(folder))
    return stats


def test_kill_9_during_saves_never_breaks_the_map(tmp_path):
    stats = _kill_rounds(tmp_path, 30)
    assert stats["interrupted"] >= 1  # kills really landed inside saves
    assert len(stats["versions"]) >= 2  # and saves really completed between kills


@pytest.mark.slow
def test_kill_9_during_saves_many_times(tmp_path):
    stats = _kill_rounds(tmp_path, 200)
    assert stats["interrupted"] >= 20
