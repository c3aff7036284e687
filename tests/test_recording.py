"""Recording container: round trip, crash tolerance (cut at any byte), corruption detection."""

from __future__ import annotations

import random

import pytest

from runtime.messages import RawInput
from drivers.formats.recording import RecordingError, RecordingWriter, open_recording


def _records(n):
    rng = random.Random(3)
    return [
        RawInput(recv=1000.0 + i * 0.001, device=("imu" if i % 3 else "lidar"),
                 data=bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))),
                 source=("" if i % 3 else "127.0.0.2:2368"))
        for i in range(n)
    ]


def _write(path, recs, chunk_bytes=2048):
    with RecordingWriter(path, {"config": "profile = 'x'\n", "devices": {"imu": "wt61c"}},
                         chunk_bytes=chunk_bytes, fsync=False) as w:
        for r in recs:
            if w.add(r):
                w.flush()
    return w


def test_round_trip(tmp_path):
    recs = _records(500)
    w = _write(tmp_path / "a.scoutrec", recs)
    assert w.chunks > 5
    rec = open_recording(tmp_path / "a.scoutrec")
    assert rec.header["devices"] == {"imu": "wt61c"}
    back = list(rec.records())
    assert back == recs
    assert rec.report.complete and rec.report.records == 500


def test_cut_at_random_byte_reads_up_to_last_complete_chunk(tmp_path):
    recs = _records(400)
    full = tmp_path / "full.scoutrec"
    _write(full, recs)
    data = full.read_bytes()
    rng = random.Random(11)
    for cut in [rng.randrange(30, len(data)) for _ in range(40)] + [len(data) - 1]:
        p = tmp_path / "cut.scoutrec"
        p.write_bytes(data[:cut])
        try:
            rec = open_recording(p)
        except RecordingError:
            assert cut < 100  # only a cut inside the header may be refused
            continue
        got = list(rec.records())
        assert got == recs[: len(got)]  # a prefix, nothing invented
        assert rec.report.bytes_ok <= cut
        if cut < len(data):
            assert not rec.report.complete or rec.report.bytes_ok == cut


def test_corrupt_chunk_stops_reading_there(tmp_path):
    p = tmp_path / "c.scoutrec"
    _write(p, _records(300))
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))
    rec = open_recording(p)
    got = list(rec.records())
    assert 0 < len(got) < 300
    assert not rec.report.complete and "CRC" in rec.report.problem


def test_not_a_recording(tmp_path):
    p = tmp_path / "x.bin"
    p.write_bytes(b"hello world, not a recording")
    with pytest.raises(RecordingError):
        open_recording(p)
