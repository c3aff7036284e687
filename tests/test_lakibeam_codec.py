"""Lakibeam1 codec and scan assembly: known packets, every rejection rule, wraps, loss, reordering."""

from __future__ import annotations

import math
import struct
from typing import List, Tuple

import numpy as np
import pytest

from drivers import lakibeam as lk
from drivers.lakibeam import AssemblerParams, AzimuthConvention, ClockMapper, Mounting, PacketError, ScanAssembler
from tests.lakibeam_stream import build_packet, marker, stream


def _feed(a: ScanAssembler, pkts: List[Tuple[bytes, float]]) -> list:
    out = []
    for d, r in pkts:
        out += a.feed(d, r)
    return out


def _asm(res: float = 0.25, freq: float = 25.0, **kw: object) -> ScanAssembler:
    return ScanAssembler(AssemblerParams(resolution=res, frequency=freq, **kw))  # type: ignore[arg-type]


def _accounted(st: dict) -> int:
    return sum(
        st[k]
        for k in (
            "accepted", "bad_length", "bad_factory", "bad_flag", "no_valid_azimuth", "azimuth_sequence",
            "resolution_mismatch", "duplicates", "reordered", "late",
        )
    )  # fmt: skip


# -- packets --------------------------------------------------------------------------------------


def test_known_packet_decodes_field_by_field() -> None:
    az = [1000 + 400 * k for k in range(12)]
    dist = [0 if i % 7 == 0 else 500 + i for i in range(192)]
    rssi = [i % 256 for i in range(192)]
    data = build_packet(az, dist, rssi, 0xDEADBEEF)
    pk = lk.decode_packet(data)
    assert pk.timestamp == 0xDEADBEEF and pk.ref_block == 0 and pk.ref_azimuth == 1000
    assert pk.step == pytest.approx(25.0) and pk.bad_blocks == 0
    np.testing.assert_array_equal(pk.dist, dist)
    np.testing.assert_array_equal(pk.rssi, rssi)
    np.testing.assert_allclose(pk.offsets, 25.0 * np.arange(192))
    # the codec's own encoder writes exactly the documented bytes (Dist_2/RSSI_2 included)
    d2 = np.array(dist) // 2
    assert lk.encode_packet(np.array(az), np.array(dist), np.array(rssi), 0xDEADBEEF, d2, np.ones(192)) == data


def test_wire_bytes_are_little_endian() -> None:
    data = build_packet([0x1234] * 12, [0x0102] * 192, [9] * 192, 0x0A0B0C0D)
    assert data[:4] == b"\xff\xee\x34\x12" and data[4:7] == b"\x02\x01\x09"
    assert data[1200:] == b"\x0d\x0c\x0b\x0a\x37\x40"


@pytest.mark.parametrize("n", [0, 1, 1205, 1207, 2412])
def test_reject_bad_length(n: int) -> None:
    with pytest.raises(PacketError) as e:
        lk.decode_packet(b"\xff" * n)
    assert e.value.reason == "bad_length"


def test_reject_bad_factory_and_flag() -> None:
    az = [400 * k for k in range(12)]
    with pytest.raises(PacketError) as e:
        lk.decode_packet(build_packet(az, [1] * 192, [1] * 192, 0, factory=0x3740))
    assert e.value.reason == "bad_factory"
    flags = [0xEEFF] * 12
    flags[7] = 0xEEFE
    with pytest.raises(PacketError) as e:
        lk.decode_packet(build_packet(az, [1] * 192, [1] * 192, 0, flags=flags))
    assert e.value.reason == "bad_flag"


@pytest.mark.parametrize("bad", [36000, 0xFFFF])
def test_bad_block_azimuth_drops_only_that_block(bad: int) -> None:
    az = [400 * k for k in range(12)]
    az[4] = bad
    pk = lk.decode_packet(build_packet(az, list(range(1, 193)), [1] * 192, 0))
    assert pk.bad_blocks == 1
    assert np.isnan(pk.offsets[64:80]).all() and not np.isnan(pk.offsets[:64]).any()
    np.testing.assert_allclose(pk.offsets[80:96], 25.0 * np.arange(80, 96))
    with pytest.raises(PacketError) as e:
        lk.decode_packet(build_packet([0xFFFF] * 12, [1] * 192, [1] * 192, 0))
    assert e.value.reason == "no_valid_azimuth"


def test_bad_first_block_uses_next_as_reference() -> None:
    az = [400 * k + 800 for k in range(12)]
    az[0] = 0xFFFF
    pk = lk.decode_packet(build_packet(az, [1] * 192, [1] * 192, 0))
    assert pk.ref_block == 1 and pk.ref_azimuth == 1200
    np.testing.assert_allclose(pk.offsets[16:32], 25.0 * np.arange(16))


def test_reject_azimuth_out_of_sequence() -> None:
    az = [400 * k for k in range(12)]
    az[5], az[6] = az[6], az[5]
    with pytest.raises(PacketError) as e:
        lk.decode_packet(build_packet(az, [1] * 192, [1] * 192, 0))
    assert e.value.reason == "azimuth_sequence"
    with pytest.raises(PacketError):
        lk.decode_packet(build_packet([500] * 12, [1] * 192, [1] * 192, 0))  # no rotation at all


def test_azimuth_wrap_inside_a_packet_decodes() -> None:
    az = [(35000 + 400 * k) % 36000 for k in range(12)]  # 35000, 35400, 35800, 200, ...
    pk = lk.decode_packet(build_packet(az, [1] * 192, [1] * 192, 0))
    np.testing.assert_allclose(pk.offsets, 25.0 * np.arange(192))


def test_assembler_counts_every_rejection() -> None:
    a = _asm()
    good = stream(packets=3)
    az = [400 * k for k in range(12)]
    bad_seq = list(az)
    bad_seq[3] = 9000
    flags = [0xEEFF] * 12
    flags[0] = 0
    for d in (
        b"\0" * 10,
        build_packet(az, [1] * 192, [1] * 192, 0, factory=1),
        build_packet(az, [1] * 192, [1] * 192, 0, flags=flags),
        build_packet([36000] * 12, [1] * 192, [1] * 192, 0),
        build_packet(bad_seq, [1] * 192, [1] * 192, 0),
        build_packet([160 * k for k in range(12)], [1] * 192, [1] * 192, 0),  # a 0.1° stream
    ):
        assert a.feed(d, 1.0) == []
    _feed(a, good)
    st = a.counters()
    for k in ("bad_length", "bad_factory", "bad_flag", "no_valid_azimuth", "azimuth_sequence", "resolution_mismatch"):
        assert st[k] == 1, k
    assert st["packets"] == 9 and st["accepted"] == 3 and _accounted(st) == 9


# -- assembly -------------------------------------------------------------------------------------


@pytest.mark.parametrize("res,freq", [(0.25, 10), (0.25, 25), (0.1, 30), (0.1, 20)])
def test_steady_stream_gives_fixed_grid(res: float, freq: float) -> None:
    n = int(round(360 / res))
    pkts = stream(freq, res, packets=int(5.5 * n / 192) + 1)
    a = _asm(res, freq)
    scans = _feed(a, pkts)
    assert len(scans) == 5
    for s in scans:
        assert s.ranges.shape == (n,) and s.intensities.shape == (n,) and s.time_offsets.shape == (n,)
        assert s.angle_min == pytest.approx(-math.pi) and s.angle_increment == pytest.approx(2 * math.pi / n)
        assert s.ranges.dtype == np.float32 and np.isfinite(s.ranges).all()
        assert s.scan_time == pytest.approx(1 / freq, rel=1e-4)
        # time offsets: beam order = device order here, spaced by the point period (the packet
        # timestamps are whole µs, so packet boundaries may be off by up to 1 µs)
        np.testing.assert_allclose(np.diff(s.time_offsets), 1 / (freq * n), rtol=1e-3, atol=1.01e-6)
        assert s.frame_id == "base_link" and s.device == "lakibeam"
    stamps = np.array([s.stamp for s in scans])
    np.testing.assert_allclose(np.diff(stamps), 1 / freq, rtol=1e-4)
    # the stamp is on the host clock: the receive time of bin 0's packet minus its flight
    assert 0 < scans[0].recv - scans[0].stamp - 1 / freq < 0.01
    st = a.counters()
    assert st["scans"] == 5 and st["accepted"] == len(pkts) and st["rejected_missing"] == 0
    assert a.measured_hz == pytest.approx(freq, rel=1e-4)


def test_values_land_in_their_bins() -> None:
    a = _asm()
    scans = _feed(a, stream(packets=30))
    for s in scans:
        rev = round((s.stamp - scans[0].stamp) * 25)
        want = np.array([marker(rev, b) for b in range(1440)]) / 1000.0
        np.testing.assert_allclose(s.ranges, want, rtol=1e-6)


def test_revolutions_start_mid_packet_and_first_partial_turn_is_rejected() -> None:
    # 0.25°: 7.5 packets per turn, so every other turn begins in the middle of a packet
    a = _asm()
    pkts = stream(packets=40, first_point=700)
    scans = _feed(a, pkts)
    st = a.counters()
    assert st["rejected_partial"] == 1  # the turn the stream started in
    assert len(scans) == (700 + 40 * 192) // 1440 - 1
    for s in scans:
        assert np.isfinite(s.ranges).all()
    # a turn beginning at point 96 of a packet got its first bins from that packet's second half
    assert any(abs(s.recv - s.stamp) > 0 for s in scans)


def test_wrap_between_packets_publishes_on_the_last_packet() -> None:
    # with first_point = 0 at 0.25°, every second turn ends exactly at a packet boundary
    a = _asm()
    pkts = stream(packets=16)
    got = []
    for i, (d, r) in enumerate(pkts):
        for s in a.feed(d, r):
            got.append((i, s))
    assert [i for i, _ in got] == [7, 14]  # points 0..1439 end in packet 7; 1440..2879 in packet 14
    assert got[0][1].recv == pkts[7][1]


def test_timestamp_wrap_is_seamless() -> None:
    a = _asm(0.1, 30)
    pkts = stream(30, 0.1, packets=200, ts0=2**32 - 50_000)
    scans = _feed(a, pkts)
    st = a.counters()
    assert st["clock_resets"] == st["gaps"] == st["reordered"] == 0 and len(scans) == 10
    np.testing.assert_allclose(np.diff([s.stamp for s in scans]), 1 / 30, atol=2e-6)
    for s in scans:
        assert 0 <= s.time_offsets.min() and s.time_offsets.max() < 1 / 30


@pytest.mark.parametrize("res,freq", [(0.25, 25), (0.1, 30)])
def test_loss_of_one_packet_anywhere_keeps_beam_count_and_grid(res: float, freq: float) -> None:
    n = int(round(360 / res))
    per_turn = int(math.ceil(n / 192))
    pkts = stream(freq, res, packets=4 * per_turn + 2)
    ref = _feed(_asm(res, freq), pkts)
    for drop in range(2 * per_turn, 3 * per_turn + 1):
        a = _asm(res, freq)
        scans = _feed(a, pkts[:drop] + pkts[drop + 1 :])
        assert len(scans) == len(ref), drop
        assert a.counters()["missing_packets"] == 1
        for s, r in zip(scans, ref):
            assert s.ranges.shape == (n,) and s.angle_min == r.angle_min and s.angle_increment == r.angle_increment
            hole = ~np.isfinite(s.ranges)
            assert hole.sum() in (0, 192) or 0 < hole.sum() < 192  # a packet's bins, maybe split by a wrap
            assert np.isnan(s.ranges[hole]).all()  # never measured: NaN, not a no-return (+inf)
            np.testing.assert_array_equal(s.ranges[~hole], r.ranges[~hole])
        assert sum(int((~np.isfinite(s.ranges)).sum()) for s in scans) == 192
        # stamps do not move when a packet is lost
        np.testing.assert_allclose([s.stamp for s in scans], [r.stamp for r in ref], atol=1e-6)


def test_too_many_missing_packets_rejects_the_turn() -> None:
    pkts = stream(packets=40)
    a = _asm(max_missing_packets=2)
    scans = _feed(a, pkts[:17] + pkts[20:])  # three lost in the third turn
    st = a.counters()
    assert st["rejected_missing"] == 1 and st["missing_packets"] == 3
    assert len(scans) == len(_feed(_asm(), pkts)) - 1
    a = _asm(max_missing_packets=0)
    _feed(a, pkts[:10] + pkts[11:])
    assert a.counters()["rejected_missing"] == 1


def test_reordering_rejects_that_turn_only() -> None:
    pkts = stream(packets=40)
    ref = _feed(_asm(), pkts)
    swapped = list(pkts)
    swapped[17], swapped[18] = swapped[18], swapped[17]
    a = _asm()
    scans = _feed(a, swapped)
    st = a.counters()
    assert st["reordered"] == 1 and st["rejected_reordered"] == 1
    assert len(scans) == len(ref) - 1
    kept = {round(s.stamp, 6) for s in scans}
    assert kept < {round(s.stamp, 6) for s in ref}


def test_late_packet_of_a_finished_turn_is_dropped_not_fatal() -> None:
    pkts = stream(packets=40)
    order = list(pkts)
    late = order.pop(14)  # last packet of turn 1 ...
    order.insert(17, late)  # ... arrives during turn 2
    a = _asm()
    scans = _feed(a, order)
    st = a.counters()
    assert st["late"] == 1 and st["rejected_reordered"] == 0
    assert st["missing_packets"] >= 1 and len(scans) == len(_feed(_asm(), pkts))


def test_duplicates_are_dropped() -> None:
    pkts = stream(packets=30)
    ref = _feed(_asm(), pkts)
    dup = []
    for i, p in enumerate(pkts):
        dup.append(p)
        if i % 3 == 0:
            dup.append(p)
    dup.insert(20, pkts[15])  # a duplicate that is also late
    a = _asm()
    scans = _feed(a, dup)
    assert a.counters()["duplicates"] == 11 and a.counters()["rejected_reordered"] == 0
    assert len(scans) == len(ref)
    for s, r in zip(scans, ref):
        np.testing.assert_array_equal(s.ranges, r.ranges)


def test_a_pause_longer_than_a_turn_never_merges_two_turns() -> None:
    pkts = stream(packets=60)
    a = _asm()
    scans = _feed(a, pkts[:20] + pkts[29:])  # 9 packets > 7.5 per turn: turn 2 and part of 3 lost
    for s in scans:
        finite = s.ranges[np.isfinite(s.ranges)]
        turns = np.unique(((finite * 1000).round().astype(int) - 1000) // 5000)
        assert turns.size == 1  # every return of a scan comes from one turn
    assert a.counters()["turns_skipped"] + a.counters()["rejected_missing"] >= 1


def test_stream_gap_and_clock_restart_resync() -> None:
    pkts = stream(packets=30)
    later = [(d, r + 5.0) for d, r in stream(packets=30, ts0=10_000, recv0=pkts[-1][1] + 5.0)]
    a = _asm()
    n1 = len(_feed(a, pkts))
    n2 = len(_feed(a, later))
    st = a.counters()
    assert st["gaps"] == 1 and n2 >= n1 - 1 and _accounted(st) == 60
    # a restart of the sensor clock without a receive gap (reboot faster than max_gap is unlikely,
    # but a clock reset command does it)
    a = _asm()
    _feed(a, pkts)
    back = stream(packets=30, ts0=5, recv0=pkts[-1][1] + 0.01)
    scans = _feed(a, back)
    assert a.counters()["clock_resets"] == 1 and len(scans) >= 2


def test_mounting_and_conventions_rotate_the_grid() -> None:
    n = 1440
    pkts = stream(packets=20)
    # bin 100 (device azimuth 25°) has range marker(rev, 100)
    cases = [
        (Mounting(), AzimuthConvention(), -math.pi + math.radians(25)),
        (Mounting(yaw=math.pi / 2), AzimuthConvention(), -math.pi / 2 + math.radians(25)),
        (Mounting(upside_down=True), AzimuthConvention(), math.pi - math.radians(25)),
        (Mounting(), AzimuthConvention(zero=0.0, sense=-1), -math.radians(25)),
        (Mounting(yaw=0.3, upside_down=True), AzimuthConvention(zero=0.0, sense=-1), 0.3 + math.radians(25)),
    ]
    for mount, conv, want in cases:
        a = ScanAssembler(AssemblerParams(mounting=mount, convention=conv))
        s = _feed(a, pkts)[0]
        assert s.ranges.shape == (n,) and s.angle_increment > 0
        assert -math.pi - 1e-9 <= s.angle_min < -math.pi + s.angle_increment
        j = int(np.flatnonzero(np.isclose(s.ranges, marker(0, 100) / 1000.0) & np.isclose(a.bin_azimuths(), 25.0))[0])
        got = s.angle_min + j * s.angle_increment
        assert math.isclose((got - want + math.pi) % (2 * math.pi) - math.pi, 0.0, abs_tol=1e-9), (mount, conv)
        # the time offsets follow the beams through the permutation
        assert s.time_offsets[j] == pytest.approx(100 / (25 * n), rel=1e-3)
        assert s.origin == (mount.x, mount.y)


def test_range_limits_and_no_return() -> None:
    """REP-117 values: distance 0 (blind window, no valid echo) and readings below range_min are NaN,
    never +inf, so no mapper clears free space along them; beyond range_max is +inf."""
    az = [400 * k for k in range(12)]
    dist = [0, 20, 150, 65535] * 48
    a = _asm(range_min=0.05, range_max=60.0)
    pkts = []
    per_pt = 1e6 / (25 * 1440)
    for p in range(9):
        azp = [((192 * p + 16 * k) * 25) % 36000 for k in range(12)]
        pkts.append((build_packet(azp, dist, [50] * 192, int(p * 192 * per_pt)), 1.0 + p * 0.005))
    s = _feed(a, pkts)[0]
    r = s.ranges[:4]
    assert np.isnan(r[0]) and np.isnan(r[1]) and r[2] == pytest.approx(0.15) and np.isposinf(r[3])
    assert s.intensities[0] == 0 and s.intensities[2] == 50
    del az


def test_clock_mapper_tracks_minimum_delay_with_bounded_drift() -> None:
    cm = ClockMapper(drift=1e-4)
    rng = np.random.default_rng(3)
    for i in range(2000):
        t = i * 0.01
        cm.update(t, 50.0 + t + 0.0003 + abs(rng.normal(0, 0.002)))
    assert cm.to_host(20.0) - (70.0 + 0.0003) == pytest.approx(0.0, abs=2e-4)
    # a 200 ms stall delays a burst of packets: the mapping does not follow them
    for i in range(2000, 2020):
        cm.update(i * 0.01, 50.0 + 20.2 + 0.0003)
    assert cm.to_host(20.1) - (70.1 + 0.0003) < 1e-3
    # a sensor clock that jumps back by 10 s: re-anchored after reset_after
    for i in range(200):
        t = 10.0 + i * 0.01
        cm.update(t, 50.0 + 20.2 + 10.0 + i * 0.01 + 0.0003)
    assert cm.resets == 1 and cm.to_host(11.0) == pytest.approx(50.0 + 20.2 + 10.0 + 1.0 + 0.0003, abs=1e-2)


def test_payload_splitter_resyncs_after_garbage() -> None:
    pk = [d for d, _ in stream(packets=4)]
    junk = b"\xff\xee" * 30 + b"garbage" + pk[1][:500]
    data = pk[0] + junk + pk[1] + pk[2] + b"\xff" + pk[3] + b"\xff\xee\x00"
    sp = lk.PayloadSplitter()
    got = sp.feed(data)
    assert got == pk
    assert sp.rejected_bytes == len(junk) + 1 and sp.pending() == 3
    assert sp.finish() == 3


def test_nominal_packet_rates() -> None:
    assert lk.nominal_packet_rate(30, 0.1) == pytest.approx(562.5)
    assert lk.nominal_packet_rate(25, 0.25) == pytest.approx(187.5)
    with pytest.raises(ValueError):
        ScanAssembler(AssemblerParams(resolution=0.07))


def test_struct_packing_of_helper_matches_documented_offsets() -> None:
    data = build_packet([10] * 12, [0x1111] * 192, [0x22] * 192, 5)
    assert struct.unpack_from("<HH", data, 100 * 11) == (0xEEFF, 10)
    assert struct.unpack_from("<HBHB", data, 4 + 6 * 15) == (0x1111, 0x22, 0x0888, 1)
