"""PCD v0.7 writer/reader: the header and binary layout against the spec, round trips, other files."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from drivers.formats.pcd import PcdError, decode_pcd, encode_pcd, load_pcd, load_xyz, save_pcd
from drivers.formats.atomic import content_bytes


def test_header_and_binary_layout_follow_pcd_v07() -> None:
    xyz = np.array([[1.0, 2.0, 3.0], [-4.5, 0.25, 1e3]])
    data = content_bytes(encode_pcd(xyz, np.array([7.0, 9.5])))
    head, _, body = data.partition(b"DATA binary\n")
    lines = [ln for ln in head.decode("ascii").splitlines() if not ln.startswith("#")]
    keys = [ln.split()[0] for ln in lines]
    # The spec's order, every keyword once, DATA last.
    assert keys == ["VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS"]
    kv = {ln.split()[0]: ln.split()[1:] for ln in lines}
    assert kv["VERSION"] == ["0.7"]
    assert kv["FIELDS"] == ["x", "y", "z", "intensity"]
    assert kv["SIZE"] == ["4"] * 4 and kv["TYPE"] == ["F"] * 4 and kv["COUNT"] == ["1"] * 4
    assert kv["WIDTH"] == ["2"] and kv["HEIGHT"] == ["1"] and kv["POINTS"] == ["2"]
    assert kv["VIEWPOINT"] == ["0", "0", "0", "1", "0", "0", "0"]  # tx ty tz qw qx qy qz: identity
    # Binary: little-endian float32 records x y z intensity, packed, nothing after.
    assert len(body) == 2 * 16
    assert struct.unpack("<8f", body) == (1.0, 2.0, 3.0, 7.0, -4.5, 0.25, 1000.0, 9.5)


def test_round_trip_through_a_file(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(1000, 3)) * 30
    inten = rng.uniform(0, 255, 1000)
    save_pcd(tmp_path / "c.pcd", xyz, inten)
    assert [p.name for p in tmp_path.iterdir()] == ["c.pcd"]  # no temp file left
    cols = load_pcd(tmp_path / "c.pcd")
    assert set(cols) == {"x", "y", "z", "intensity"}
    assert np.array_equal(np.stack([cols["x"], cols["y"], cols["z"]], 1), xyz.astype(np.float32))
    assert np.array_equal(cols["intensity"], inten.astype(np.float32))
    p, i = load_xyz(tmp_path / "c.pcd")
    assert p.dtype == np.float64 and p.shape == (1000, 3)


def test_empty_cloud(tmp_path: Path) -> None:
    save_pcd(tmp_path / "e.pcd", np.zeros((0, 3)))
    p, i = load_xyz(tmp_path / "e.pcd")
    assert p.shape == (0, 3) and i.shape == (0,)


def test_reads_ascii_and_other_binary_fields() -> None:
    ascii_pcd = (
        b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
        b"WIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n1 2 3 0.5\n4 5 nan 1\n"
    )
    cols = decode_pcd(ascii_pcd)
    assert np.allclose(cols["x"], [1, 4]) and np.allclose(cols["rgb"], [0.5, 1])
    # binary with float64 fields, a uint8 field, a COUNT 3 field and PCL "_" padding
    dt = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("ring", "u1"), ("_", "u1"), ("n", "<f4", (3,))])
    rec = np.zeros(3, dtype=dt)
    rec["x"] = [1, 2, 3]
    rec["ring"] = [5, 6, 7]
    rec["n"] = [[0, 0, 1]] * 3
    head = (b"VERSION .7\nFIELDS x y z ring _ n\nSIZE 8 8 8 1 1 4\nTYPE F F F U U F\nCOUNT 1 1 1 1 1 3\n"
            b"WIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA binary\n")
    cols = decode_pcd(head + rec.tobytes())
    assert np.allclose(cols["x"], [1, 2, 3]) and list(cols["ring"]) == [5, 6, 7]
    assert "_" not in cols and cols["n"].shape == (3, 3)


def test_errors_are_clear() -> None:
    with pytest.raises(PcdError, match="DATA"):
        decode_pcd(b"VERSION 0.7\nFIELDS x\n")
    with pytest.raises(PcdError, match="binary_compressed"):
        decode_pcd(b"FIELDS x\nSIZE 4\nTYPE F\nCOUNT 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA binary_compressed\n")
    with pytest.raises(PcdError, match="bytes"):
        decode_pcd(b"FIELDS x\nSIZE 4\nTYPE F\nCOUNT 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA binary\n\0\0\0\0")


def test_reads_the_shared_avia_scans(shared_data: Path) -> None:
    d = shared_data / "avia_hku_mb" / "scans"
    if not d.is_dir():
        pytest.skip("avia_hku_mb scans absent")
    p, i = load_xyz(d / "000000.pcd")
    assert p.shape == (4027, 3) and np.isfinite(p).all()
    assert np.abs(p).max() < 500
