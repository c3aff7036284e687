"""Mid-360 data packets: known packets of every type built here from the documented layout
(protocols.md §2.2-2.3), every rejection rule, frame assembly under loss/reordering/duplication,
time_type changes, clock mapping, raw splitting, and hypothesis fuzzing of the codec."""

from __future__ import annotations

import math
import struct
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import livox
from drivers.livox import LivoxDecoder, Mount, Notice, PacketError, SeqTracker, decode_packet, parse_header
from runtime.messages import ImuSample, PointCloud

G = 9.80665


# -- packets built by hand from the table in protocols.md §2.2 (not with the module's encoder) -------


def hand_header(length, time_interval, dot_num, udp_cnt, data_type, time_type, crc, ts, version=0, frame_cnt=0):
    return (
        struct.pack("<B", version)
        + struct.pack("<H", length)
        + struct.pack("<H", time_interval)
        + struct.pack("<H", dot_num)
        + struct.pack("<H", udp_cnt)
        + struct.pack("<B", frame_cnt)
        + struct.pack("<B", data_type)
        + struct.pack("<B", time_type)
        + bytes(12)
        + struct.pack("<I", crc)
        + struct.pack("<Q", ts)
    )


def hand_packet(data_type, body, *, udp_cnt=0, ts=10**9, time_interval=4750, time_type=0, crc=False, size=None):
    size = size or {0: 24, 1: 14, 2: 8, 3: 10}[data_type]
    dot_num = len(body) // size
    c = zlib.crc32(struct.pack("<Q", ts) + body) if crc else 0
    return hand_header(36 + len(body), time_interval, dot_num, udp_cnt, data_type, time_type, c, ts) + body


def type1_body(points):
    return b"".join(struct.pack("<iiiBB", *p) for p in points)


def type2_body(points):
    return b"".join(struct.pack("<hhhBB", *p) for p in points)


def type3_body(points):
    return b"".join(struct.pack("<IHHBB", *p) for p in points)


def full_type1(i, ts, n=96, zero_every=0, udp_cnt=None):
    pts = []
    for k in range(n):
        if zero_every and k % zero_every == 0:
            pts.append((0, 0, 0, 0, 0))
        else:
            pts.append((1000 + k, -2000 - i, 300 + k, k % 256, 0))
    return hand_packet(1, type1_body(pts), udp_cnt=i if udp_cnt is None else udp_cnt, ts=ts)


# -- CRCs ---------------------------------------------------------------------------------------------


def test_crc_check_values():
    from drivers.livox_control import crc16_ccitt_false, crc32

    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc32(b"123456789") == 0xCBF43926


def test_header_offsets_match_the_table():
    data = hand_header(36 + 14, 4750, 1, 0xBEEF, 1, 2, 0, 0x0102030405060708, frame_cnt=7) + bytes(14)
    h = parse_header(data)
    assert h == livox.Header(0, 50, 4750, 1, 0xBEEF, 7, 1, 2, 0, 0x0102030405060708)
    assert data[28:36] == bytes([8, 7, 6, 5, 4, 3, 2, 1])  # u64 LE timestamp at offset 28


# -- known packets of every data type -------------------------------------------------------------------


def test_type1_cartesian_mm_known_values():
    pts = [(1234, -5678, 91, 200, 0x05), (0, 0, 0, 0, 0), (-1, 0, 0, 7, 0), (0, 0, 40000, 255, 0xC0)]
    pts += [(10 * k, 20 * k, 30 * k, 1, 0) for k in range(1, 93)]
    assert len(pts) == 96
    data = hand_packet(1, type1_body(pts), ts=5_000_000_000, time_interval=4750)
    assert len(data) == 1380
    p = decode_packet(data)
    assert isinstance(p, livox.PointPacket)
    assert p.zero == 1
    assert p.xyz.dtype == np.float32 and p.xyz.shape == (95, 3)
    np.testing.assert_allclose(p.xyz[0], [1.234, -5.678, 0.091], atol=1e-6)
    np.testing.assert_allclose(p.xyz[1], [-0.001, 0, 0], atol=1e-7)
    np.testing.assert_allclose(p.xyz[2], [0, 0, 40.0], atol=1e-5)
    assert p.reflectivity[:3].tolist() == [200, 7, 255]
    assert p.tag[:3].tolist() == [0x05, 0, 0xC0]
    # per-point time: time_interval spans dot_num - 1 gaps -> 475 µs / 95 = 5 µs per point
    assert p.offsets_ns[0] == 0.0
    assert p.offsets_ns[1] == pytest.approx(2 * 5000.0)  # index 2 (index 1 was the zero point)
    assert p.offsets_ns[-1] == pytest.approx(475_000.0)


def test_type2_cartesian_cm_known_values():
    pts = [(123, -45, 6, 10, 1), (0, 0, 0, 0, 0), (-32768, 32767, 0, 255, 0)] + [(1, 1, 1, 0, 0)] * 93
    data = hand_packet(2, type2_body(pts))
    assert len(data) == 804
    p = decode_packet(data)
    assert p.zero == 1
    np.testing.assert_allclose(p.xyz[0], [1.23, -0.45, 0.06], atol=1e-6)
    np.testing.assert_allclose(p.xyz[1], [-327.68, 327.67, 0.0], atol=1e-3)
    assert p.reflectivity[0] == 10 and p.tag[0] == 1


def test_type3_spherical_to_cartesian_known_values():
    s2 = math.sqrt(0.5)
    cases = [
        ((1000, 9000, 0), (1.0, 0.0, 0.0)),  # zenith 90°, azimuth 0 -> +x
        ((2000, 9000, 9000), (0.0, 2.0, 0.0)),  # azimuth 90° -> +y
        ((3000, 0, 12345), (0.0, 0.0, 3.0)),  # zenith 0 -> straight up whatever the azimuth
        ((1000, 4500, 4500), (0.5, 0.5, s2)),
        ((1000, 9700, 18000), (-math.sin(math.radians(97)), 0.0, math.cos(math.radians(97)))),  # 7° below
        ((4000, 3800, 27000), (0.0, -4 * math.sin(math.radians(38)), 4 * math.cos(math.radians(38)))),
    ]
    pts = [(d, t, ph, 50, 0) for (d, t, ph), _ in cases] + [(0, 9000, 0, 0, 0)]
    pts += [(1, 9000, 0, 0, 0)] * (96 - len(pts))
    data = hand_packet(3, type3_body(pts))
    assert len(data) == 996
    p = decode_packet(data)
    assert p.zero == 1  # depth 0 = no return
    for i, (_, want) in enumerate(cases):
        np.testing.assert_allclose(p.xyz[i], want, atol=2e-6)


def test_imu_packet_units_and_crc():
    body = struct.pack("<6f", 0.1, -0.2, 0.3, 0.0, 0.5, 1.0)
    data = hand_packet(0, body, crc=True, ts=123)
    assert len(data) == 60
    assert struct.unpack_from("<I", data, 24)[0] != 0
    p = decode_packet(data)
    assert isinstance(p, livox.ImuPacket)
    np.testing.assert_allclose(p.gyro, (0.1, -0.2, 0.3), rtol=1e-6)
    np.testing.assert_allclose(p.accel, (0.0, 0.5 * G, G), rtol=1e-6)
    bad = bytearray(data)
    bad[40] ^= 0x01  # a gyro bit: CRC-32 over bytes 28..end must catch it
    with pytest.raises(PacketError) as e:
        decode_packet(bytes(bad))
    assert e.value.reason == "crc"


def test_crc_zero_means_unchecked_but_nonzero_is_checked():
    data = full_type1(0, 10**9)
    assert struct.unpack_from("<I", data, 24)[0] == 0
    corrupted = bytearray(data)
    corrupted[100] ^= 0xFF
    decode_packet(bytes(corrupted))  # crc field 0: accepted
    with_crc = bytearray(corrupted)
    with_crc[24:28] = struct.pack("<I", zlib.crc32(bytes(data[28:])))  # CRC of the uncorrupted bytes
    with pytest.raises(PacketError, match="crc"):
        decode_packet(bytes(with_crc))
    good = bytearray(data)
    good[24:28] = struct.pack("<I", zlib.crc32(bytes(data[28:])))
    decode_packet(bytes(good))


@pytest.mark.parametrize(
    "mutate,reason",
    [
        (lambda d: d[:35], "short"),
        (lambda d: b"\x01" + d[1:], "version"),
        (lambda d: d + b"\x00", "length"),
        (lambda d: d[:-1], "length"),
        (lambda d: d[:10] + b"\x07" + d[11:], "data_type"),
        (lambda d: d[:10] + b"\x11" + d[11:], "data_type"),  # dual echo is not a Mid-360 format here
        (lambda d: d[:5] + struct.pack("<H", 95) + d[7:], "dot_num"),
        (lambda d: d[:10] + b"\x02" + d[11:], "dot_num"),  # type 2 needs 8-byte samples
    ],
)
def test_every_rejection_rule(mutate, reason):
    data = full_type1(0, 10**9)
    with pytest.raises(PacketError) as e:
        parse_header(mutate(data))
    assert e.value.reason == reason
    dec = LivoxDecoder()
    assert dec.feed(mutate(data), 1.0) == []
    assert dec.counters()[f"bad_{reason}"] == 1
    assert dec.counters()["packets"] == 0


# -- frame assembly -------------------------------------------------------------------------------------

STEP = 480_000  # ns between packets at 200 k points/s
T0 = 7_000_000_000  # 7 s after power-on: frame grid index 70


def stream(n, start=T0, lose=(), order=None, dup=()):
    """(datagram, recv) pairs of n packets 480 µs apart; recv = sensor time + 2 ms on a host clock at 500 s."""
    idx = [i for i in range(n) if i not in lose]
    if order is not None:
        idx = order(idx)
    out = []
    for i in idx:
        ts = start + i * STEP
        d = full_type1(i, ts)
        out.append((d, 500.0 + ts * 1e-9 + 0.002))
        if i in dup:
            out.append((d, 500.0 + ts * 1e-9 + 0.0021))
    return out


def run(dec, pairs):
    out = []
    for d, r in pairs:
        out += dec.feed(d, r)
    return out + dec.flush()


def clouds(msgs):
    return [m for m in msgs if isinstance(m, PointCloud)]


def test_frames_are_cut_by_timestamp_on_the_period_grid():
    dec = LivoxDecoder("lidar", frame_period=0.1)
    n = 700  # 336 ms of packets starting exactly on a frame boundary
    fr = clouds(run(dec, stream(n)))
    # packets whose first point lies in [k P, (k+1) P): i * 0.48 ms in [0, 100) ms -> i = 0..208, ...
    counts = [m.xyz.shape[0] // 96 for m in fr]
    assert counts == [209, 208, 208, 75]
    for m in fr:
        assert m.device == "lidar" and m.frame_id == "base_link"
        assert m.xyz.dtype == np.float32 and m.time_offsets.dtype == np.float32
        assert m.reflectivity.dtype == np.uint8 and m.tag.dtype == np.uint8
        assert m.time_offsets[0] == 0.0
        assert np.all(np.diff(m.time_offsets) >= 0)
        assert m.time_offsets[-1] <= 0.1 + 475e-6 + 1e-6
    # frame stamps are the first point of each frame on the host clock, 100 ms apart
    stamps = [m.stamp for m in fr]
    np.testing.assert_allclose(np.diff(stamps)[:2], [0.1, 0.1], atol=STEP * 1e-9)
    # recv is 2 ms after the first point, 1.525 ms after the last one (the packet leaves after it)
    assert stamps[0] == pytest.approx(500.0 + T0 * 1e-9 + 0.002 - 0.000475, abs=1e-6)
    assert dec.counters()["lost"] == 0 and dec.counters()["frames"] == 4
    assert dec.counters()["points"] == n * 96


def test_loss_shortens_frames_but_keeps_the_grid():
    full = clouds(run(LivoxDecoder(), stream(700)))
    dec = LivoxDecoder()
    lossy = clouds(run(dec, stream(700, lose={5, 6, 7, 300, 699 - 1})))
    assert len(lossy) == len(full)
    assert [round(a.stamp, 6) for a in lossy] == [round(b.stamp, 6) for b in full]
    assert dec.counters()["lost"] == 5
    assert sum(m.xyz.shape[0] for m in lossy) == (700 - 5) * 96


def test_reordering_is_detected_and_points_stay_in_time_order():
    def swap_pairs(idx):
        idx = list(idx)
        for k in range(10, len(idx) - 1, 50):
            idx[k], idx[k + 1] = idx[k + 1], idx[k]
        return idx

    dec = LivoxDecoder()
    fr = clouds(run(dec, stream(700, order=swap_pairs)))
    assert dec.counters()["reordered"] == len(range(10, 699, 50))
    assert dec.counters()["lost"] == 0  # a late packet refunds the loss its gap was counted as
    assert dec.counters()["late"] == 0
    assert sum(m.xyz.shape[0] for m in fr) == 700 * 96
    for m in fr:
        assert np.all(np.diff(m.time_offsets) >= 0)


def test_reordering_across_a_frame_boundary_within_the_window():
    # packet 208 (first of frame 71) arrives before 207 (last of frame 70)
    def swap(idx):
        idx = list(idx)
        k = idx.index(208)
        idx[k - 1], idx[k] = idx[k], idx[k - 1]
        return idx

    dec = LivoxDecoder(reorder_window=0.002)
    fr = clouds(run(dec, stream(500, order=swap)))
    assert dec.counters()["late"] == 0 and dec.counters()["reordered"] == 1
    assert fr[0].xyz.shape[0] == 209 * 96


def test_a_packet_later_than_the_window_is_dropped_and_counted():
    def delay(idx):
        idx = list(idx)
        idx.remove(100)
        idx.insert(idx.index(250), 100)  # 150 packets (72 ms) late: its frame has been published
        return idx

    dec = LivoxDecoder(reorder_window=0.002)
    fr = clouds(run(dec, stream(500, order=delay)))
    assert dec.counters()["late"] == 1
    assert dec.counters()["reordered"] == 1 and dec.counters()["lost"] == 0
    assert sum(m.xyz.shape[0] for m in fr) == 499 * 96


def test_duplicates_are_dropped():
    dec = LivoxDecoder()
    fr = clouds(run(dec, stream(300, dup={3, 150})))
    assert dec.counters()["duplicates"] == 2
    assert sum(m.xyz.shape[0] for m in fr) == 300 * 96


def test_udp_cnt_wraps_without_loss():
    dec = LivoxDecoder()
    pairs = []
    for i in range(40):
        ts = T0 + i * STEP
        pairs.append((full_type1(i, ts, udp_cnt=(65520 + i) & 0xFFFF), 500 + ts * 1e-9))
    run(dec, pairs)
    assert dec.counters()["lost"] == 0 and dec.counters()["reordered"] == 0 and dec.counters()["resyncs"] == 0


def test_zero_points_dropped_and_counted():
    dec = LivoxDecoder()
    pairs = [(full_type1(i, T0 + i * STEP, zero_every=4), 500 + i * 0.00048) for i in range(10)]
    fr = clouds(run(dec, pairs))
    assert dec.counters()["zero_points"] == 10 * 24
    assert sum(m.xyz.shape[0] for m in fr) == 10 * 72
    assert not np.any(np.all(fr[0].xyz == 0, axis=1))


def test_mount_transform_to_base_link():
    pts = [(1000, 0, 0, 9, 0)] + [(0, 2000, 0, 9, 0)] * 95
    data = hand_packet(1, type1_body(pts), ts=T0)
    dec = LivoxDecoder(mount=Mount(xyz=(0.1, 0.0, 0.5), rpy=(0.0, 0.0, math.pi / 2)))
    (m,) = clouds(dec.feed(data, 500.0) + dec.flush())
    np.testing.assert_allclose(m.xyz[0], [0.1, 1.0, 0.5], atol=1e-6)  # sensor +x -> base +y
    np.testing.assert_allclose(m.xyz[1], [0.1 - 2.0, 0.0, 0.5], atol=1e-6)  # sensor +y -> base -x
    # upside-down mount: roll pi
    dec = LivoxDecoder(mount=Mount(rpy=(math.pi, 0.0, 0.0)))
    (m,) = clouds(dec.feed(data, 500.0) + dec.flush())
    np.testing.assert_allclose(m.xyz[1], [0.0, -2.0, 0.0], atol=1e-6)


def test_imu_samples_rotated_and_stamped():
    dec = LivoxDecoder("mid", mount=Mount(rpy=(0.0, 0.0, math.pi / 2)), imu_frame_id="base_link", clock_warmup=0)
    body = struct.pack("<6f", 0.0, 0.0, 0.5, 1.0, 0.0, 1.0)
    msgs = []
    for i in range(3):
        msgs += dec.feed(hand_packet(0, body, udp_cnt=i, ts=T0 + i * 5_000_000, crc=True), 600.0 + i * 0.005 + 0.001)
    imu = [m for m in msgs if isinstance(m, ImuSample)]
    assert len(imu) == 3
    np.testing.assert_allclose(imu[0].accel, (0.0, G, G), atol=1e-5)  # sensor +x -> base +y
    np.testing.assert_allclose(imu[0].gyro, (0.0, 0.0, 0.5), atol=1e-7)
    assert imu[0].device == "mid" and imu[0].frame_id == "base_link"
    np.testing.assert_allclose([m.stamp for m in imu], [600.001, 600.006, 600.011], atol=1e-9)
    assert dec.counters()["imu_packets"] == 3


def test_time_type_change_restarts_mapping_without_a_jump():
    dec = LivoxDecoder()
    pairs = []
    recv = 800.0
    # 0.3 s free-running (time since power-on), then PTP time: timestamps jump to ~1.7e9 s
    for i in range(625):
        ts = T0 + i * STEP
        pairs.append((full_type1(i, ts), recv))
        recv += 0.00048
    ptp0 = 1_765_000_000_000_000_000
    for j in range(625):
        i = 625 + j
        d = hand_packet(1, type1_body([(1000, 0, 0, 1, 0)] * 96), udp_cnt=i, ts=ptp0 + j * STEP, time_type=1)
        pairs.append((d, recv))
        recv += 0.00048
    msgs = run(dec, pairs)
    notes = [m for m in msgs if isinstance(m, Notice)]
    assert [n.kind for n in notes] == ["time_type"]
    assert "PTP" in notes[0].detail
    fr = clouds(msgs)
    stamps = np.array([m.stamp for m in fr])
    assert np.all(np.diff(stamps) > 0) and np.all(np.diff(stamps) < 0.15)  # no jump in host time
    assert np.all(stamps <= np.array([m.recv for m in fr]))
    assert dec.counters()["time_type_changes"] == 1 and dec.counters()["time_type"] == 1
    assert dec.counters()["late"] == 0 and dec.counters()["lost"] == 0


def test_time_type_switch_with_interleaved_point_and_imu_streams():
    """Points and IMU come through different sockets: around the switch the host sees points on the
    new time base while IMU packets still carry the old one (and the other way round)."""
    dec = LivoxDecoder()
    ptp0 = 1_765_000_000_000_000_000
    switch = 0.25  # s after T0
    msgs = []
    recv0 = 300.0
    pkt_i = imu_i = 0
    # each 4 ms burst: the point packets of the burst first, then its IMU packet (as a host reading
    # one socket after the other would see them)
    for burst in range(125):
        t_end = (burst + 1) * 0.004
        while pkt_i * 0.00048 < t_end:
            t = pkt_i * 0.00048
            ptp = t >= switch
            ts = (ptp0 + int(t * 1e9)) if ptp else (T0 + int(t * 1e9))
            d = hand_packet(1, type1_body([(1000, 0, 0, 1, 0)] * 96), udp_cnt=pkt_i, ts=ts, time_type=int(ptp))
            msgs += dec.feed(d, recv0 + t_end + 0.0005)
            pkt_i += 1
        while imu_i * 0.005 < t_end:
            t = imu_i * 0.005
            ptp = t >= switch
            ts = (ptp0 + int(t * 1e9)) if ptp else (T0 + int(t * 1e9))
            body = struct.pack("<6f", 0, 0, 0, 0, 0, 1)
            msgs += dec.feed(hand_packet(0, body, udp_cnt=imu_i, ts=ts, time_type=int(ptp), crc=True), recv0 + t_end + 0.0005)
            imu_i += 1
    msgs += dec.flush()
    assert dec.counters()["time_type_changes"] == 1 and dec.counters()["imu_time_type_changes"] == 1
    assert dec.counters()["late"] == 0 and dec.counters()["time_jumps"] == 0
    imu_msgs = [m for m in msgs if isinstance(m, ImuSample)]
    imu = np.array([m.stamp for m in imu_msgs])
    # IMU samples wait while a new time base's mapping settles (32 packets of either stream)
    assert 0 < dec.counters()["imu_warmup"] <= 6 and dec.counters()["imu_nonmonotonic"] == 0
    assert len(imu) == 100 - dec.counters()["imu_warmup"]
    assert np.all(np.diff(imu) > 0.004) and np.all(np.diff(imu) < 0.005 * (1 + dec.counters()["imu_warmup"]) + 0.001)
    fr = clouds(msgs)
    stamps = np.array([m.stamp for m in fr])
    assert np.all(np.diff(stamps) > 0) and np.all(np.diff(stamps) <= 0.1 + 1e-3)
    # with two time bases mapped separately the stamps stay on the host clock's axis
    sensor_t = np.array([(m.stamp) for m in imu_msgs])
    assert np.all(sensor_t <= np.array([m.recv for m in imu_msgs]))
    assert np.all(np.array([m.recv for m in imu_msgs]) - imu < 0.0046)  # never more late than a burst
    assert sum(m.xyz.shape[0] for m in fr) == pkt_i * 96


def test_sensor_time_stepping_back_restarts_instead_of_dropping():
    dec = LivoxDecoder()
    pairs = [(full_type1(i, T0 + i * STEP), 900 + i * 0.00048) for i in range(300)]
    # counter continues, time goes back 3 s (clock step)
    pairs += [(full_type1(300 + i, T0 - 3 * 10**9 + i * STEP), 900.144 + i * 0.00048) for i in range(300)]
    msgs = run(dec, pairs)
    assert dec.counters()["time_jumps"] == 1
    assert dec.counters()["late"] == 0
    assert sum(m.xyz.shape[0] for m in clouds(msgs)) == 600 * 96
    assert [n.kind for n in msgs if isinstance(n, Notice)] == ["time_jump"]


def test_counter_restart_resyncs():
    dec = LivoxDecoder()
    pairs = [(full_type1(i, T0 + i * STEP, udp_cnt=30000 + i), 900 + i * 0.00048) for i in range(100)]
    pairs += [(full_type1(i, T0 + (100 + i) * STEP, udp_cnt=i), 900.048 + i * 0.00048) for i in range(100)]
    run(dec, pairs)
    assert dec.counters()["resyncs"] == 1
    assert dec.counters()["point_packets"] == 200


def test_a_quick_reboot_restarts_the_clock_mapping_even_when_no_time_step_shows():
    """Up 1.2 s, off 5 s, back: the new power-on clock (from 0) soon passes the old one's last value,
    so no step back is seen; only the counter restart tells. Stamps must follow the new offset."""
    dec = LivoxDecoder()
    host0 = 900.0
    before = [(full_type1(i, 10**8 + i * STEP, udp_cnt=30000 + i), host0 + 0.1 + i * STEP * 1e-9 + 0.002) for i in range(2000)]
    # powered on again at host0 + 6.3: sensor time 1.3 s at host0 + 7.6 (later than the old 1.06 s)
    after = [(full_type1(i, 13 * 10**8 + i * STEP, udp_cnt=i), host0 + 7.6 + i * STEP * 1e-9 + 0.002) for i in range(1000)]
    msgs = run(dec, before + after)
    assert dec.counters()["resyncs"] == 1 and dec.counters()["time_jumps"] == 0
    late = [m for m in clouds(msgs) if m.recv > host0 + 7.7]  # (the frame pending at the restart is old)
    assert len(late) >= 3, "frames after the reboot"
    lags = [m.recv - m.stamp for m in late]
    assert min(lags) >= 0.0 and max(lags) < 0.25, lags  # not the 6.3 s the old offset would give
    assert any(isinstance(n, Notice) and n.kind == "resync" and "mapping restarted" in n.detail for n in msgs)


def test_poll_closes_the_last_frame_when_the_stream_stops():
    dec = LivoxDecoder(frame_period=0.1)
    msgs = []
    for i in range(10):
        msgs += dec.feed(full_type1(i, T0 + i * STEP), 50.0 + i * 0.00048)
    assert not clouds(msgs)
    assert not clouds(dec.poll(50.3))  # a loop stall of 0.3 s: the rest of the frame may be queued in the socket
    (m,) = clouds(dec.poll(50.6))
    assert m.xyz.shape[0] == 960 and m.recv == pytest.approx(50.6)


def test_mixed_data_types_in_one_frame():
    dec = LivoxDecoder()
    a = hand_packet(1, type1_body([(1000, 0, 0, 1, 0)] * 96), udp_cnt=0, ts=T0)
    b = hand_packet(2, type2_body([(0, 100, 0, 2, 0)] * 96), udp_cnt=1, ts=T0 + STEP)
    c = hand_packet(3, type3_body([(3000, 0, 0, 3, 0)] * 96), udp_cnt=2, ts=T0 + 2 * STEP)
    msgs = []
    for i, d in enumerate((c, a, b)):
        msgs += dec.feed(d, 10.0 + i * 0.001)
    (m,) = clouds(msgs + dec.flush())
    assert m.xyz.shape == (288, 3)
    assert m.reflectivity[[0, 96, 192]].tolist() == [1, 2, 3]  # sorted back into time order
    np.testing.assert_allclose(m.xyz[[0, 96, 192]], [[1, 0, 0], [0, 1, 0], [0, 0, 3]], atol=1e-6)


def test_timestamps_beyond_int64_are_handled():
    """u64 ns timestamps with the top bit set (found by the fuzzer): no overflow anywhere."""
    top = 2**64 - 10 * STEP
    dec = LivoxDecoder()
    msgs = []
    for i in range(5):
        msgs += dec.feed(full_type1(i, top + i * STEP), 10.0 + i * 0.00048)
    (m,) = clouds(msgs + dec.flush())
    assert m.xyz.shape[0] == 480
    np.testing.assert_allclose(m.time_offsets[[0, 96, 479]], [0.0, 480e-6, 4 * 480e-6 + 475e-6], atol=1e-7)


# -- clock mapping --------------------------------------------------------------------------------------


def test_imu_waits_for_the_clock_mapping_to_settle_and_never_steps_back():
    dec = LivoxDecoder(clock_warmup=4)
    body = struct.pack("<6f", 0, 0, 0, 0, 0, 1)
    # the first packets come with 8 ms of extra latency, then 0.1 ms: the offset falls by ~8 ms
    lat = [0.008, 0.008, 0.008, 0.0001, 0.0001, 0.0001, 0.0001, 0.0001]
    msgs = []
    for i, l in enumerate(lat):
        msgs += dec.feed(hand_packet(0, body, udp_cnt=i, ts=T0 + i * 5_000_000, crc=True), 10.0 + i * 0.005 + l)
    stamps = [m.stamp for m in msgs if isinstance(m, ImuSample)]
    assert dec.counters()["imu_warmup"] == 3 and len(stamps) == 5
    assert np.all(np.diff(stamps) > 0)
    # 40 s of packets 8 ms late let the offset creep up by the drift allowance (2e-4 s/s -> 8 ms);
    # then one prompt packet drops it by ~8 ms, more than the 5 ms spacing: that sample would step
    # back in time, so it is dropped instead of published out of order
    i = 8
    for _ in range(8000):
        dec.feed(hand_packet(0, body, udp_cnt=i, ts=T0 + i * 5_000_000, crc=True), 10.0 + i * 0.005 + 0.008)
        i += 1
    out = dec.feed(hand_packet(0, body, udp_cnt=i, ts=T0 + i * 5_000_000, crc=True), 10.0 + i * 0.005 + 0.0001)
    assert [m for m in out if isinstance(m, ImuSample)] == []
    assert dec.counters()["imu_nonmonotonic"] == 1


def test_clock_mapper_takes_minimum_latency_and_ignores_stall_bursts():
    cm = livox.ClockMapper(drift=1e-4)
    for i in range(1000):
        t = i * 0.001
        lat = 0.0005 + (0.002 if i % 7 else 0.0)
        cm.update(t, 100.0 + t + lat)
    assert cm.offset == pytest.approx(100.0005, abs=1e-6)  # may creep by drift x 7 ms between minima
    # a 0.5 s stall: queued packets arrive in a burst with large apparent latency
    for i in range(1000, 1500):
        cm.update(i * 0.001, 100.0 + 1.5 + 0.5 + (i - 1000) * 1e-6)
    assert cm.offset - 100.0005 <= 1e-4 * 1.0 + 2e-6  # drift allowance over ~1 s, not the 0.5 s burst latency
    cm.reset()
    assert cm.offset is None and cm.resets == 1


# -- sequence tracker -----------------------------------------------------------------------------------


@given(
    n=st.integers(10, 400),
    start=st.integers(0, 65535),
    lost=st.sets(st.integers(1, 399), max_size=40),
    swaps=st.lists(st.integers(1, 398), max_size=20),
)
@settings(max_examples=150, deadline=None)
def test_seq_tracker_counts_true_loss_under_reordering(n, start, lost, swaps):
    seq = [k for k in range(n) if k not in lost]
    for s in swaps:
        if s + 1 < len(seq):
            seq[s], seq[s + 1] = seq[s + 1], seq[s]
    tr = SeqTracker()
    for k in seq:
        tr.update((start + k) & 0xFFFF)
    # loss is what lies between the first counter received and the newest one and never arrived;
    # packets older than the first one received are reordering, not loss
    assert tr.lost == len([k for k in lost if seq[0] < k < max(seq)])
    assert tr.duplicates == 0 and tr.resyncs == 0
    assert tr.reordered == len([k for i, k in enumerate(seq) if k < max(seq[: i + 1])])


# -- raw splitting --------------------------------------------------------------------------------------


def test_split_raw_recovers_packets_between_garbage():
    a = full_type1(0, T0)
    b = hand_packet(0, struct.pack("<6f", 0, 0, 0, 0, 0, 1), crc=True)
    c = hand_packet(3, type3_body([(1000, 9000, 0, 1, 0)] * 96), udp_cnt=1)
    blob = b"\x00\x05junk" + a + b"\xff" * 37 + b + c + b"\x00" * 20
    parts = list(livox.split_raw(blob))
    payloads = [p for _, p, _ in parts if p is not None]
    assert payloads == [a, b, c]
    skipped = sum(s for _, _, s in parts)
    assert skipped == len(blob) - len(a) - len(b) - len(c)


# -- fuzzing --------------------------------------------------------------------------------------------


@given(st.binary(max_size=1500))
@settings(max_examples=300, deadline=None)
def test_fuzz_random_bytes_never_raise(data):
    dec = LivoxDecoder()
    dec.feed(data, 1.0)
    dec.poll(5.0)
    dec.flush()
    try:
        decode_packet(data)
    except PacketError:
        pass
    list(livox.split_raw(data))


_VALID = [
    full_type1(0, T0),
    hand_packet(2, type2_body([(1, 2, 3, 4, 5)] * 96), udp_cnt=1, ts=T0 + STEP),
    hand_packet(3, type3_body([(1000, 9000, 100, 4, 5)] * 96), udp_cnt=2, ts=T0 + 2 * STEP),
    hand_packet(0, struct.pack("<6f", 0.1, 0.2, 0.3, 0.0, 0.0, 1.0), udp_cnt=0, ts=T0, crc=True),
]


@given(
    st.lists(
        st.tuples(st.integers(0, 3), st.integers(0, 1500), st.integers(0, 255), st.floats(0, 10)),
        max_size=60,
    )
)
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_fuzz_mutated_packets_stream(ops):
    """Byte flips, truncation and arbitrary timestamps/counters: never raises, counters add up."""
    dec = LivoxDecoder(frame_period=0.05)
    fed = ok = 0
    recv = 0.0
    for which, pos, val, dt in ops:
        d = bytearray(_VALID[which])
        if pos < len(d):
            d[pos] = val
        else:
            d = d[: pos % (len(d) + 1)]
        recv += dt
        fed += 1
        before = dec.counters()["packets"]
        msgs = dec.feed(bytes(d), recv)
        ok += dec.counters()["packets"] - before
        for m in msgs:
            if isinstance(m, PointCloud):
                assert m.xyz.shape[0] == m.reflectivity.shape[0] == m.time_offsets.shape[0]
                assert np.all(np.isfinite(m.xyz))
    dec.flush()
    c = dec.counters()
    rejected = sum(v for k, v in c.items() if k.startswith("bad_"))
    assert rejected + c["packets"] == fed and c["packets"] == ok
    assert dec.pending_frames == 0
