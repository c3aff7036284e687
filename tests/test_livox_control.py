"""Mid-360 control frames (protocols.md §2.4-2.6): CRCs, frames built by hand from the table, round
trips, key/value lists, return codes, and the sans-IO client's matching, timeout and retry."""

from __future__ import annotations

import struct
import zlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import livox_control as lc
from drivers.livox_control import ACK, REQ, ControlClient, ControlError, ControlFrame, build_frame, parse_frame


def crc16_bitwise(data: bytes) -> int:
    """CRC-16/CCITT-FALSE written out bit by bit from its parameters (poly 0x1021, init 0xFFFF)."""
    crc = 0xFFFF
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def test_crc_check_values():
    assert lc.crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc16_bitwise(b"123456789") == 0x29B1
    assert lc.crc32(b"123456789") == 0xCBF43926


@given(st.binary(max_size=64))
@settings(max_examples=100, deadline=None)
def test_crc16_matches_bitwise_definition(data):
    assert lc.crc16_ccitt_false(data) == crc16_bitwise(data)


def hand_frame(cmd_id, seq, cmd_type, sender, data=b""):
    head = struct.pack("<BBHIHBB", 0xAA, 0, 24 + len(data), seq, cmd_id, cmd_type, sender) + bytes(6)
    assert len(head) == 18
    c32 = zlib.crc32(data) if data else 0
    return head + struct.pack("<H", crc16_bitwise(head)) + struct.pack("<I", c32) + data


def test_discovery_request_bytes_match_the_table():
    frame = build_frame(ControlFrame(cmd_id=0x0000, seq=1, cmd_type=REQ, sender_type=0))
    assert frame == hand_frame(0, 1, 0, 0)
    assert len(frame) == 24 and frame[0] == 0xAA and frame[20:24] == b"\0\0\0\0"  # crc32 0 without data


def test_parameter_write_bytes_and_round_trip():
    entries = lc.configure_entries("192.168.1.5", state_port=56201, point_port=56301, imu_port=56401)
    data = lc.encode_kv(entries)
    # key_num 3, rsvd 0, then key 0x0005 len 8: c0 a8 01 05, 56201, 56200 ...
    assert data[:4] == struct.pack("<HH", 3, 0)
    assert data[4:16] == struct.pack("<HH", 0x0005, 8) + bytes([192, 168, 1, 5]) + struct.pack("<HH", 56201, 56200)
    frame = build_frame(ControlFrame(cmd_id=0x0100, seq=77, data=data))
    assert frame == hand_frame(0x0100, 77, 0, 0, data)
    f = parse_frame(frame)
    assert (f.cmd_id, f.seq, f.cmd_type, f.sender_type) == (0x0100, 77, REQ, 0)
    assert lc.decode_kv(f.data) == entries
    assert lc.entries_text(lc.decode_kv(f.data))["point_data_host_ipcfg"] == {
        "host_ip": "192.168.1.5",
        "host_port": 56301,
        "lidar_port": 56300,
    }


def test_acks_and_return_codes():
    ack = parse_frame(hand_frame(0x0100, 5, ACK, 1, struct.pack("<BH", 0x03, 0x0000)))
    assert ack.is_ack and ack.sender_type == 1
    ret, key = lc.decode_config_ack(ack.data)
    assert (ret, key) == (3, 0)
    err = lc.ControlRejected(0x0100, ret, key)
    assert "value out of range" in str(err) and "pcl_data_type" in str(err) and "0x03" in str(err)
    assert lc.ret_code_text(0x21) == "0x21 (parameter needs a reboot to take effect)"
    assert "unknown" in lc.ret_code_text(0x99)


def test_discovery_ack_layout():
    data = struct.pack("<BB16s4sH", 0, 9, b"47MDL9A0020123", bytes([192, 168, 1, 123]), 56100)
    info = lc.decode_discovery_ack(data)
    assert info == lc.DiscoveryInfo(0, 9, "47MDL9A0020123", "192.168.1.123", 56100)
    assert info.type_name == "Mid-360"
    assert lc.encode_discovery_ack(9, "47MDL9A0020123", "192.168.1.123", 56100) == data
    with pytest.raises(ControlError):
        lc.decode_discovery_ack(data[:-1])


def test_inquire_round_trip():
    keys = [lc.KEY_SN, lc.KEY_CUR_WORK_STATE, lc.KEY_PCL_DATA_TYPE]
    req = lc.encode_inquire(keys)
    assert req == struct.pack("<HHHHH", 3, 0, 0x8000, 0x8006, 0x0000)
    assert lc.decode_inquire(req) == keys
    ack = lc.encode_inquire_ack(0, [(0x8000, b"SN123\0\0\0"), (0x8006, b"\x01"), (0x0000, b"\x01")])
    assert ack[:3] == struct.pack("<BH", 0, 3)
    ret, entries = lc.decode_inquire_ack(ack)
    assert ret == 0
    assert lc.entries_text(entries) == {"sn": "SN123", "cur_work_state": "normal", "pcl_data_type": 1}


@pytest.mark.parametrize(
    "mutate,reason",
    [
        (lambda d: d[:23], "short"),
        (lambda d: b"\xab" + d[1:], "sof"),
        (lambda d: d[:1] + b"\x01" + d[2:], "version"),
        (lambda d: d + b"\0", "length"),
        (lambda d: d[:2] + struct.pack("<H", 1401) + d[4:], "length"),
        (lambda d: d[:8] + b"\x01" + d[9:], "crc16"),  # cmd_id changed, header CRC stale
        (lambda d: d[:-1] + bytes([d[-1] ^ 1]), "crc32"),
        (lambda d: d[:20] + b"\x01\0\0\0" + d[24:], "crc32"),
    ],
)
def test_frame_rejections(mutate, reason):
    good = build_frame(ControlFrame(cmd_id=0x0100, seq=3, data=b"\x01\x00\x00\x00\x00\x00\x01\x00\x01"))
    with pytest.raises(ControlError) as e:
        parse_frame(mutate(good))
    assert e.value.reason == reason


def test_kv_rejections():
    good = lc.encode_kv([(1, b"\x00"), (0x1C, b"\x01")])
    assert lc.decode_kv(good) == [(1, b"\x00"), (0x1C, b"\x01")]
    for bad in (good[:-1], good + b"\0", good[:3], struct.pack("<HH", 5, 0) + good[4:]):
        with pytest.raises(ControlError):
            lc.decode_kv(bad)


@given(
    cmd=st.integers(0, 0xFFFF),
    seq=st.integers(0, 0xFFFFFFFF),
    typ=st.integers(0, 1),
    sender=st.integers(0, 1),
    data=st.binary(max_size=1376),
)
@settings(max_examples=200, deadline=None)
def test_frame_round_trip(cmd, seq, typ, sender, data):
    f = ControlFrame(cmd_id=cmd, seq=seq, cmd_type=typ, sender_type=sender, data=data)
    assert parse_frame(build_frame(f)) == f


@given(st.binary(max_size=1500))
@settings(max_examples=300, deadline=None)
def test_fuzz_parsers_raise_only_control_error(data):
    for fn in (parse_frame, lc.decode_kv, lc.decode_inquire, lc.decode_inquire_ack, lc.decode_config_ack, lc.decode_discovery_ack):
        try:
            fn(data)
        except ControlError:
            pass
    client = ControlClient()
    events = client.feed(data, 0.0)
    assert all(isinstance(e, lc.Unsolicited) for e in events)


def test_frame_too_long_refused():
    with pytest.raises(ValueError):
        build_frame(ControlFrame(cmd_id=0x100, seq=1, data=bytes(1377)))


# -- sans-IO client ---------------------------------------------------------------------------------------

DEV = ("192.168.1.12", 56100)


def ack_for(frame_bytes, data=b"\x00\x00\x00", cmd_id=None, seq=None):
    req = parse_frame(frame_bytes)
    return build_frame(
        ControlFrame(
            cmd_id=req.cmd_id if cmd_id is None else cmd_id,
            seq=req.seq if seq is None else seq,
            cmd_type=ACK,
            sender_type=1,
            data=data,
        )
    )


def test_client_matches_ack_by_seq_and_cmd_id():
    c = ControlClient(timeout=1.0, retries=2)
    t1, s1 = c.request(0x0100, lc.encode_kv([(0x1A, b"\x01")]), DEV, now=0.0)
    t2, s2 = c.request(0x0101, lc.encode_inquire([0x8006]), DEV, now=0.0)
    sends = [s1, s2]
    assert [type(e) for e in sends] == [lc.Transmit, lc.Transmit]
    assert parse_frame(sends[0].data).seq == 1 and parse_frame(sends[1].data).seq == 2
    # an ACK with request 1's seq but request 2's cmd_id matches nothing
    assert isinstance(c.feed(ack_for(sends[0].data, cmd_id=0x0101), 0.1)[0], lc.Unsolicited)
    done = c.feed(ack_for(sends[1].data, data=lc.encode_inquire_ack(0, [(0x8006, b"\x01")])), 0.2)
    done += c.feed(ack_for(sends[0].data), 0.3)
    assert [(type(e), e.token) for e in done] == [(lc.Completed, t2), (lc.Completed, t1)]
    assert c.pending == 0
    # a second copy of an ACK is unsolicited, never completes anything twice
    assert isinstance(c.feed(ack_for(sends[0].data), 0.4)[0], lc.Unsolicited)
    assert c.counters()["acks"] == 2 and c.counters()["unsolicited"] == 2


def test_client_timeout_retry_then_failure():
    c = ControlClient(timeout=1.0, retries=2)
    tok, send = c.request(0x0100, b"\x00\x00\x00\x00", DEV, now=10.0)
    first = send.data
    assert c.poll(10.9) == []
    (re1,) = c.poll(11.0)
    assert isinstance(re1, lc.Transmit) and re1.data == first  # same seq: a late ACK to try 1 counts
    assert c.next_deadline() == pytest.approx(12.0)
    assert isinstance(c.poll(12.0)[0], lc.Transmit)
    (fail,) = c.poll(13.0)
    assert isinstance(fail, lc.Failed) and fail.token == tok and fail.attempts == 3
    assert "no ACK after 3 attempt(s)" in fail.reason
    assert c.counters()["retries"] == 2 and c.counters()["timeouts"] == 1
    assert c.next_deadline() is None


def test_client_late_ack_after_retry_completes():
    c = ControlClient(timeout=1.0, retries=2)
    tok, send = c.request(0x0100, b"\x00\x00\x00\x00", DEV, now=0.0)
    req = send.data
    c.poll(1.0)
    (done,) = c.feed(ack_for(req), 1.2)
    assert isinstance(done, lc.Completed) and done.token == tok and done.attempts == 2


def test_client_counts_bad_frames_and_seq_wraps():
    c = ControlClient()
    assert c.feed(b"\xaa" * 30, 0.0) == [] and c.feed(b"", 0.0) == []
    assert c.counters()["bad_version"] == 1 and c.counters()["bad_short"] == 1  # 0xAA 0xAA...: version 0xAA
    c.seq = 65534
    assert [c.next_seq() for _ in range(3)] == [65535, 1, 2]
