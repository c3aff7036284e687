"""CARMEN log reader (drivers/formats/carmen.py, carmen_replay.py): real lines of the shared logs, both laser record types,
compression, bad lines counted and skipped, fuzzed input."""

from __future__ import annotations

import bz2
import gzip
import itertools
import math
from pathlib import Path
from typing import List

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.formats.carmen import (
    CarmenParser,
    LaserRecord,
    OdomRecord,
    ParamRecord,
    iter_records,
    open_text,
    read_log,
    sniff,
)
from drivers.formats.carmen_replay import CarmenReplay, record_to_scan


def _first_lines(path: Path, kinds: List[str], per_kind: int = 2) -> List[str]:
    out: List[str] = []
    counts = {k: 0 for k in kinds}
    with open_text(path) as f:
        for line in f:
            k = line.split(" ", 1)[0]
            if k in counts and counts[k] < per_kind:
                out.append(line)
                counts[k] += 1
            if all(v >= per_kind for v in counts.values()):
                break
    return out


def test_flaser_odom_param_from_fr079(shared_data: Path) -> None:
    lines = _first_lines(shared_data / "carmen" / "fr079.clf.bz2", ["FLASER", "ODOM", "PARAM"], 1)
    p = CarmenParser()
    recs = [r for r in (p.feed(line, i) for i, line in enumerate(lines, 1)) if r is not None]
    kinds = {type(r) for r in recs}
    assert kinds == {LaserRecord, OdomRecord, ParamRecord}
    las = next(r for r in recs if isinstance(r, LaserRecord))
    assert las.kind == "FLASER" and las.n == 360
    assert las.angle_min == pytest.approx(-math.pi / 2)
    assert las.angles()[-1] == pytest.approx(math.pi / 2)  # "n-1": last beam at +90°
    assert las.ranges[0] == pytest.approx(1.67)
    assert las.laser_pose == pytest.approx((-2.994295, 8.292039, -3.120965))
    assert las.robot_pose == pytest.approx((-3.034287, 8.291214, -3.120965))
    assert las.timestamp == pytest.approx(1211.520329)
    assert las.host == "magnum"
    off = las.laser_offset()
    assert off is not None and off[0] == pytest.approx(-0.04, abs=1e-5) and abs(off[1]) < 1e-5


def test_flaser_step_conventions(shared_data: Path) -> None:
    line = _first_lines(shared_data / "carmen" / "aces.clf.bz2", ["FLASER"], 1)[0]
    a = CarmenParser(flaser_step="n-1").feed(line)
    b = CarmenParser(flaser_step="n").feed(line)
    assert isinstance(a, LaserRecord) and isinstance(b, LaserRecord)
    assert a.angle_increment == pytest.approx(math.pi / 179)
    assert b.angle_increment == pytest.approx(math.pi / 180)
    assert b.angles()[-1] == pytest.approx(math.pi / 2 - math.pi / 180)
    with pytest.raises(ValueError):
        CarmenParser(flaser_step="half")


def test_robotlaser1_from_the_hospital(shared_data: Path) -> None:
    lines = _first_lines(shared_data / "carmen" / "fr-clinic_robotlaser.clf.bz2", ["ROBOTLASER1"], 2)
    p = CarmenParser()
    a, b = (p.feed(x) for x in lines)
    assert isinstance(a, LaserRecord) and isinstance(b, LaserRecord)
    assert a.kind == "ROBOTLASER1" and a.n == 181 and b.n == 180
    assert a.angle_min == pytest.approx(-1.570796) and b.angle_min == pytest.approx(-1.566433)  # interleaved starts
    assert a.angle_increment == pytest.approx(math.radians(1.0), abs=1e-6)
    assert a.max_range == pytest.approx(81.9)
    assert a.laser_pose == pytest.approx((0.22, 0.0, 0.0))
    assert a.robot_pose == pytest.approx((0.0, 0.0, 0.0))
    assert a.timestamp == pytest.approx(1232658478.161285)
    r = a.clean_ranges()
    assert np.isinf(r[a.ranges >= 81.8]).all() and np.isfinite(r[a.ranges < 81.0]).all()


def test_mit_flaser_carries_odometry(shared_data: Path) -> None:
    line = _first_lines(shared_data / "carmen" / "mit-csail.clf.bz2", ["FLASER"], 1)[0]
    rec = CarmenParser().feed(line)
    assert isinstance(rec, LaserRecord) and rec.n == 361
    assert rec.robot_pose == pytest.approx(rec.laser_pose)
    assert np.isinf(rec.clean_ranges()[rec.ranges > 81]).all()


def _write(path: Path, lines: List[str], how: str) -> Path:
    data = "".join(lines).encode()
    if how == "bz2":
        path.write_bytes(bz2.compress(data))
    elif how == "gz":
        path.write_bytes(gzip.compress(data))
    else:
        path.write_bytes(data)
    return path


@pytest.mark.parametrize("how", ["plain", "bz2", "gz"])
def test_plain_bz2_gz_read_alike(shared_data: Path, tmp_path: Path, how: str) -> None:
    with open_text(shared_data / "carmen" / "aces.clf.bz2") as f:
        lines = list(itertools.islice(f, 60))
    path = _write(tmp_path / f"slice.{how}", lines, how)
    log = read_log(path)
    assert log.laser_kind == "FLASER"
    assert len(log.lasers) == sum(1 for x in lines if x.startswith("FLASER"))
    assert len(log.odometry) == sum(1 for x in lines if x.startswith("ODOM"))
    assert log.params["robot_frontlaser_offset"] == "0.0"
    assert log.stats.comments == sum(1 for x in lines if x.startswith("#"))
    assert sniff(path)


def test_bad_lines_are_counted_and_skipped(shared_data: Path, tmp_path: Path) -> None:
    good = _first_lines(shared_data / "carmen" / "fr079.clf.bz2", ["FLASER", "ODOM"], 2)
    flaser = next(x for x in good if x.startswith("FLASER"))
    tokens = flaser.split()
    bad = [
        " ".join(tokens[:100]) + "\n",  # truncated (a cut-off last line)
        "FLASER 360 " + " ".join(["x"] * 369) + "\n",  # not numbers
        "FLASER -5 1 2 3\n",  # negative count
        "FLASER 99999999 1\n",  # absurd count
        "ODOM 1 2\n",  # too few fields
        "ODOM 1 2 3 4 5 6 nan host 0\n",  # non-finite timestamp
        "\x00\xff\xfe garbage \x01\n",
        "SYNC tag 1.0 host 1.0\n",  # a valid but unused message
        "\n",
    ]
    lines = good[:2] + bad + good[2:]
    path = _write(tmp_path / "mixed.clf.bz2", lines, "bz2")
    log = read_log(path)
    assert len(log.lasers) == 2 and len(log.odometry) == 2
    st = log.stats
    assert st.skipped_total == 7
    assert st.skipped["field_count"] >= 2 and st.skipped["bad_count"] == 2
    assert st.ignored == {"SYNC": 1}
    assert st.blank == 1
    assert st.examples and all(isinstance(n, int) for n, _ in st.examples)


_token = st.one_of(
    st.sampled_from(["FLASER", "ROBOTLASER1", "ODOM", "PARAM", "RAWLASER1", "#", "nan", "inf", "-1", "0", "181", "3"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.text(min_size=0, max_size=6),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.lists(_token, min_size=0, max_size=40).map(" ".join), min_size=1, max_size=8))
def test_parser_never_raises_on_arbitrary_lines(lines: List[str]) -> None:
    p = CarmenParser()
    for i, line in enumerate(lines):
        rec = p.feed(line, i)
        if isinstance(rec, LaserRecord):
            assert rec.n >= 2 and rec.ranges.shape == (rec.n,)
            assert math.isfinite(rec.timestamp)
    s = p.stats
    assert s.lines == len(lines)
    assert sum(s.records.values()) + sum(s.ignored.values()) + s.skipped_total + s.comments + s.blank == len(lines)


@settings(max_examples=100, deadline=None)
@given(st.binary(min_size=0, max_size=400))
def test_parser_survives_random_bytes(data: bytes) -> None:
    p = CarmenParser()
    for line in data.decode("utf-8", errors="replace").splitlines():
        p.feed(line)


def test_replay_stream_offsets_and_scans(shared_data: Path, tmp_path: Path) -> None:
    with open_text(shared_data / "carmen" / "fr079.clf.bz2") as f:
        lines = list(itertools.islice(f, 400))
    path = _write(tmp_path / "fr079-slice.clf", lines, "plain")
    src = CarmenReplay(path, flaser_step="n")
    items = list(src)
    assert items and src.offset == pytest.approx((-0.04, 0.0, 0.0)) and src.offset_source == "log poses"
    scan = items[0].scan
    assert scan.frame_id == "base_link" and scan.origin == pytest.approx((-0.04, 0.0))
    assert scan.stamp == pytest.approx(items[0].record.timestamp)
    assert scan.ranges.dtype == np.float32 and np.isinf(scan.ranges[items[0].record.ranges > 81]).all()
    assert items[0].odom_pose == items[0].record.robot_pose
    assert src.fraction() == 1.0
    cfg = CarmenReplay(path, offset=(0.1, 0.0, 0.0))
    next(iter(cfg))
    assert cfg.offset_source == "config"


def test_hospital_offset_and_scan_times(shared_data: Path, tmp_path: Path) -> None:
    lines = _first_lines(shared_data / "carmen" / "fr-clinic_robotlaser.clf.bz2", ["ROBOTLASER1"], 3)
    path = _write(tmp_path / "h.clf", lines, "plain")
    src = CarmenReplay(path, scan_time=0.02)
    items = list(src)
    assert src.offset == pytest.approx((0.22, 0.0, 0.0))
    offs = items[0].scan.time_offsets
    assert offs[0] == pytest.approx(-0.02) and offs[-1] == pytest.approx(0.0)
    s = record_to_scan(items[1].record)
    assert s.angle_min == pytest.approx(-1.566433)


def test_sniff_rejects_other_files(tmp_path: Path) -> None:
    (tmp_path / "x.txt").write_text("hello world\nthis is not carmen\n")
    (tmp_path / "y.bin").write_bytes(bytes(range(256)) * 4)
    assert not sniff(tmp_path / "x.txt")
    assert not sniff(tmp_path / "y.bin")
    assert not sniff(tmp_path / "missing.clf")


def test_iter_records_from_a_list() -> None:
    recs = list(iter_records(["# c", "PARAM robot_front_laser_max 30.0 nohost 0",
                              "FLASER 3 1.0 40.0 2.0 0 0 0 0 0 0 5.0 h 5.0"]))
    las = recs[-1]
    assert isinstance(las, LaserRecord) and las.max_range == 30.0  # from the PARAM seen before
    assert np.isinf(las.clean_ranges()[1])
