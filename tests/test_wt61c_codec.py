"""drivers/wt61c.py: known frames, resync, junk accounting, stamping, the real JY61 capture, fuzzing."""

from __future__ import annotations

import math
import random
import struct
from pathlib import Path
from typing import List, Sequence, Tuple

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import wt61c as c
from runtime.messages import ImuSample

G = 9.80665


def frame(ftype: int, x: int, y: int, z: int, t: int = 0) -> bytes:
    """Independent reference encoder (struct + sum), not the module's own."""
    head = bytes([0x55, ftype]) + struct.pack("<4h", x, y, z, t)
    return head + bytes([sum(head) & 0xFF])


def triple(a: Sequence[int], g: Sequence[int], r: Sequence[int], t: int = 0) -> bytes:
    return frame(0x51, *a, t) + frame(0x52, *g, t) + frame(0x53, *r, t)


def decode_all(data: bytes, recv: float = 1.0, baud: int = 115200) -> Tuple[List[ImuSample], c.Wt61cDecoder]:
    d = c.Wt61cDecoder(baud=baud)
    return d.feed(data, recv), d


# -- known values -------------------------------------------------------------------------------


def test_known_frame_bytes() -> None:
    # 55 51 00 00 00 00 00 08 00 00 -> acc z = 2048 LSB = 1 g; checksum by hand: 0x55+0x51+0x08 = 0xAE
    f = bytes.fromhex("55 51 00 00 00 00 00 08 00 00 ae")
    assert c.checksum(f) == 0xAE
    assert c.encode_frame(0x51, 0, 0, 2048, 0) == f
    p = c.FrameParser()
    assert p.feed(f) == [(0x51, 0, 0, 2048, 0, 11)]


@pytest.mark.parametrize(
    "raw, acc_ms2, gyro_rads, ang_rad",
    [
        (0, 0.0, 0.0, 0.0),
        (2048, G, math.radians(125.0), math.pi / 16),  # 2048/32768 of full scale
        (-2048, -G, -math.radians(125.0), -math.pi / 16),
        (-1, -16 * G / 32768, -math.radians(2000) / 32768, -math.pi / 32768),
        (32767, 16 * G * 32767 / 32768, math.radians(2000) * 32767 / 32768, math.pi * 32767 / 32768),
        (-32768, -16 * G, -math.radians(2000.0), -math.pi),  # negative full scale is exact
    ],
)
def test_scales_each_type(raw: int, acc_ms2: float, gyro_rads: float, ang_rad: float) -> None:
    data = triple((raw, -raw if raw != -32768 else 32767, 0), (0, raw, 0), (0, 0, raw), t=1000)
    samples, d = decode_all(data)
    assert len(samples) == 1
    s = samples[0]
    assert s.accel[0] == pytest.approx(acc_ms2, rel=1e-12, abs=1e-12)
    assert s.gyro[1] == pytest.approx(gyro_rads, rel=1e-12, abs=1e-12)
    assert s.device_rpy is not None and s.device_rpy[2] == pytest.approx(ang_rad, rel=1e-12, abs=1e-12)
    assert s.temperature == pytest.approx(1000 / 340 + 36.53)
    assert s.frame_id == "imu_link" and s.device == "wt61c"
    assert d.counters()["checksum_failures"] == 0


def test_negative_temperature_and_rest_reads_plus_g_up() -> None:
    # A device lying flat at rest: +1 g on z (REP-145 specific force), temperature below zero.
    t_raw = round((-5.0 - 36.53) * 340)
    samples, _ = decode_all(triple((0, 0, 2048), (0, 0, 0), (0, 0, 0), t=t_raw))
    assert samples[0].accel == pytest.approx((0.0, 0.0, G))
    assert samples[0].temperature == pytest.approx(-5.0, abs=0.01)


def test_encode_triple_roundtrip_and_saturation() -> None:
    data = c.encode_triple((1.0, -2.0, 500.0), (0.5, -100.0, 0.0), (3.0, -0.5, 4.0), 30.0)
    s = decode_all(data)[0][0]
    assert s.accel[:2] == pytest.approx((1.0, -2.0), abs=c.ACC_SCALE)
    assert s.accel[2] == pytest.approx(16 * G * 32767 / 32768)  # saturated at +16 g
    assert s.gyro[1] == pytest.approx(-math.radians(2000))  # saturated at -2000 °/s
    assert s.device_rpy is not None
    assert s.device_rpy[2] == pytest.approx(4.0 - 2 * math.pi, abs=c.ANGLE_SCALE)  # wrapped
    assert s.temperature == pytest.approx(30.0, abs=0.01)


# -- resync, junk, triples ----------------------------------------------------------------------


def test_resync_drops_one_byte_on_bad_checksum() -> None:
    good = triple((1, 2, 3), (4, 5, 6), (7, 8, 9))
    # A corrupted frame whose last bytes are the start of a good frame: dropping all 11 bytes would
    # lose the good one, dropping one byte finds it.
    bad = bytes([0x55, 0x51, 1, 2, 3])  # truncated acc frame (6 bytes missing)
    samples, d = decode_all(bad + good)
    assert len(samples) == 1
    assert d.parser.checksum_failures == 1
    assert d.parser.junk_bytes == len(bad)
    assert d.parser.frames_ok == 3


def test_zero_filler_and_junk_are_counted() -> None:
    good = triple((1, 2, 3), (4, 5, 6), (7, 8, 9))
    data = bytes(20) + good + b"\x01\x02\xff" + bytes(7) + good
    samples, d = decode_all(data)
    assert len(samples) == 2
    cnt = d.counters()
    assert cnt["junk_bytes"] == 3 and cnt["zero_filler_bytes"] == 27
    assert cnt["frames_ok"] == 6 and cnt["checksum_failures"] == 0


def test_header_with_invalid_type_is_junk_not_checksum_failure() -> None:
    samples, d = decode_all(b"\x55\x00\x55\x99" + triple((0, 0, 1), (0, 0, 0), (0, 0, 0)))
    assert len(samples) == 1
    assert d.parser.bad_type == 2 and d.parser.checksum_failures == 0 and d.parser.junk_bytes == 4


def test_broken_triple_is_dropped_not_glued() -> None:
    a = frame(0x51, 1, 1, 1)
    g = frame(0x52, 2, 2, 2)
    r = frame(0x53, 3, 3, 3)
    bad_g = bytearray(g)
    bad_g[4] ^= 0x10
    data = r + a + bytes(bad_g) + r + a + g + r + a + r + g + r + a + g + r
    samples, d = decode_all(data)
    # triples: [r] orphan, [a badg r] broken, [a g r] ok, [a r] broken, [g r] broken, [a g r] ok
    assert len(samples) == 2
    assert d.incomplete_triples == 4
    assert all(s.accel[0] == pytest.approx(c.ACC_SCALE) and s.gyro[0] == pytest.approx(2 * c.GYRO_SCALE) for s in samples)


def test_other_frame_types_are_skipped_without_breaking_triples() -> None:
    mag = frame(0x54, 100, -100, 50)
    quat = frame(0x59, 1, 2, 3, 4)
    data = frame(0x51, 1, 1, 1) + mag + frame(0x52, 2, 2, 2) + quat + frame(0x53, 3, 3, 3)
    samples, d = decode_all(data)
    assert len(samples) == 1
    assert d.other_frames == 2
    assert d.parser.by_type == {0x51: 1, 0x52: 1, 0x53: 1, 0x54: 1, 0x59: 1}


def test_reset_forgets_partial_frame_and_triple() -> None:
    d = c.Wt61cDecoder()
    t = triple((1, 1, 1), (2, 2, 2), (3, 3, 3))
    d.feed(t[:27], 0.0)  # acc + gyro + 5 bytes of angle
    d.reset()  # reconnect: the rest of this reading is gone
    assert len(d.feed(t[27:] + t, 1.0)) == 1
    assert d.incomplete_triples == 1


# -- stamping -----------------------------------------------------------------------------------


def test_stamp_is_last_byte_time_minus_transmission_time() -> None:
    bt = 10 / 115200
    t = triple((1, 1, 1), (2, 2, 2), (3, 3, 3))
    d = c.Wt61cDecoder(baud=115200)
    (s,) = d.feed(t, 5.0)
    assert s.recv == 5.0
    assert s.stamp == pytest.approx(5.0 - 33 * bt)
    # Three readings in one read (a busy loop): each earlier one ended earlier on the line.
    ss = d.feed(t + bytes(4) + t + t, 6.0)
    assert [x.recv for x in ss] == [6.0] * 3
    assert ss[2].stamp == pytest.approx(6.0 - 33 * bt)
    assert ss[1].stamp == pytest.approx(6.0 - 33 * bt - 33 * bt)
    assert ss[0].stamp == pytest.approx(6.0 - 33 * bt - 70 * bt)
    # 9600 baud: 12× longer on the line.
    d9 = c.Wt61cDecoder(baud=9600)
    assert d9.feed(t, 1.0)[0].stamp == pytest.approx(1.0 - 33 * 10 / 9600)


def test_stamps_never_go_backwards() -> None:
    d = c.Wt61cDecoder()
    t = triple((1, 1, 1), (2, 2, 2), (3, 3, 3))
    out = d.feed(t * 50, 1.0)  # a big backlog read at 1.0 ...
    out += d.feed(t, 0.9)  # ... then a read whose clock reading is earlier (cannot be: clamp)
    st_ = [s.stamp for s in out]
    assert all(b >= a for a, b in zip(st_, st_[1:]))


# -- commands -----------------------------------------------------------------------------------


def test_command_encoders() -> None:
    assert c.CMD_ACC_CALIBRATION == bytes.fromhex("ffaa67")
    assert c.CMD_ZERO_YAW == bytes.fromhex("ffaa52")
    assert c.mount_command("horizontal") == bytes.fromhex("ffaa65")
    assert c.mount_command("vertical") == bytes.fromhex("ffaa66")
    assert c.baud_command(115200) == bytes.fromhex("ffaa63")
    assert c.baud_command(9600) == bytes.fromhex("ffaa64")
    with pytest.raises(ValueError):
        c.baud_command(57600)
    with pytest.raises(ValueError):
        c.mount_command("sideways")
    assert c.unlock_command() == bytes.fromhex("ffaa6988b5")
    assert c.save_command() == bytes.fromhex("ffaa000000")
    assert c.register_write(c.REG_CALSW, c.CALSW_ZERO_YAW) == bytes.fromhex("ffaa010400")
    assert c.register_read(0x34) == bytes.fromhex("ffaa273400")


# -- the real capture ---------------------------------------------------------------------------


def test_real_jy61_capture(shared_data: Path) -> None:
    path = shared_data / "imu" / "jy61_record_part1.bin"
    if not path.exists():
        pytest.skip("JY61 capture not present")
    data = path.read_bytes()
    samples, d = decode_all(data)
    cnt = d.counters()
    assert len(samples) == 3324
    assert cnt["checksum_failures"] == 0
    assert cnt["bad_type"] == 0
    assert cnt["frames_ok"] * 11 + cnt["junk_bytes"] + cnt["zero_filler_bytes"] + d.parser.pending == len(data)
    assert cnt["junk_bytes"] == 0 and cnt["zero_filler_bytes"] > 0  # only the demo's 0x00 filler between frames
    # Physical plausibility of every sample (no false frame slipped through).
    norms = [math.sqrt(sum(a * a for a in s.accel)) for s in samples]
    assert 1.0 < sum(norms) / len(norms) / G < 1.1  # README: mean |a| ≈ 1.05 g
    assert all(abs(g) <= math.radians(2000) for s in samples for g in s.gyro)
    assert max(abs(g) for s in samples for g in s.gyro) > math.radians(1990)  # reaches the limit
    assert all(36.0 < s.temperature < 39.0 for s in samples)  # about 37.5 °C
    # Chunked at random read sizes, the result is identical.
    rng = random.Random(7)
    d2 = c.Wt61cDecoder()
    i = 0
    s2 = []
    while i < len(data):
        k = rng.randint(1, 300)
        s2 += d2.feed(data[i : i + k], 1.0)
        i += k
    assert [(s.accel, s.gyro, s.device_rpy) for s in s2] == [(s.accel, s.gyro, s.device_rpy) for s in samples]


# -- properties ---------------------------------------------------------------------------------

int16 = st.integers(-32768, 32767)
frames_st = st.lists(
    st.tuples(st.sampled_from([0x51, 0x52, 0x53, 0x50, 0x54, 0x59, 0x5F]), int16, int16, int16, int16),
    max_size=20,
)


def _chunks(data: bytes, cuts: List[int]) -> List[bytes]:
    pts = sorted({min(max(0, x), len(data)) for x in cuts})
    out, prev = [], 0
    for p in pts + [len(data)]:
        out.append(data[prev:p])
        prev = p
    return out


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600), st.lists(st.integers(0, 600), max_size=30))
def test_any_bytes_any_chunking_never_raises_and_accounts_every_byte(data: bytes, cuts: List[int]) -> None:
    d = c.Wt61cDecoder()
    for i, ch in enumerate(_chunks(data, cuts)):
        d.feed(ch, float(i))
    p = d.parser
    assert p.frames_ok * 11 + p.junk_bytes + p.pending == len(data)
    assert p.pending <= 10


@settings(max_examples=200, deadline=None)
@given(
    frames_st,
    st.lists(st.binary(max_size=40).map(lambda b: b.replace(b"\x55", b"\x54")), min_size=21, max_size=21),
    st.lists(st.integers(0, 1500), max_size=40),
)
def test_valid_frames_anywhere_in_junk_are_all_found(frames: list, junk: List[bytes], cuts: List[int]) -> None:
    # Junk without 0x55 can never start a frame: the output must be exactly the frames put in.
    data = bytearray(junk[0])
    for k, f in enumerate(frames):
        data += frame(*f) + junk[k + 1]
    p = c.FrameParser()
    got = []
    for ch in _chunks(bytes(data), cuts):
        got += p.feed(ch)
    assert [g[:5] for g in got] == [tuple(f) for f in frames]
    assert p.checksum_failures == 0


@settings(max_examples=200, deadline=None)
@given(frames_st, st.lists(st.binary(max_size=40), min_size=21, max_size=21))
def test_frames_survive_junk_with_false_headers(frames: list, junk: List[bytes]) -> None:
    # Arbitrary junk (0x55 included) may produce extra frames of its own, but cannot swallow a real
    # frame unless a false header sits within the 10 bytes before it; keep that gap clean.
    data = bytearray()
    for k, f in enumerate(frames):
        j = junk[k]
        data += j[:-10] + j[-10:].replace(b"\x55", b"\x54")
        data += frame(*f)
    got = [g[:5] for g in c.FrameParser().feed(bytes(data))]
    it = iter(got)
    assert all(any(g == tuple(f) for g in it) for f in frames)  # frames appear in order


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=400), frames_st, st.lists(st.integers(0, 800), max_size=40))
def test_chunking_does_not_change_output(noise: bytes, frames: list, cuts: List[int]) -> None:
    data = noise[: len(noise) // 2] + b"".join(frame(*f) for f in frames) + noise[len(noise) // 2 :]
    whole = c.Wt61cDecoder()
    a = whole.feed(data, 1.0)
    parts = c.Wt61cDecoder()
    b = []
    for ch in _chunks(data, cuts):
        b += parts.feed(ch, 1.0)
    assert [(s.accel, s.gyro, s.device_rpy, s.temperature) for s in a] == [
        (s.accel, s.gyro, s.device_rpy, s.temperature) for s in b
    ]
    assert whole.counters() == parts.counters()


def test_worst_case_input_keeps_the_buffer_bounded() -> None:
    # All 0x55 with valid type bytes: every byte is a candidate start with a bad checksum.
    data = bytes([0x55, 0x51]) * 20000
    p = c.FrameParser()
    for i in range(0, len(data), 4096):
        p.feed(data[i : i + 4096])
    assert p.frames_ok == 0
    assert p.pending <= 10
    assert p.junk_bytes + p.pending == len(data)
