"""drivers.formats.pcap: captures written by the test in every supported format and link type, read back."""

from __future__ import annotations

import io
import struct
from pathlib import Path
from typing import List

import pytest
from hypothesis import given, settings
from hypothesis import strategies as hst

from drivers.formats import pcap
from drivers.formats.pcap import (
    LINKTYPE_ETHERNET,
    LINKTYPE_IPV4,
    LINKTYPE_LINUX_SLL,
    LINKTYPE_LINUX_SLL2,
    LINKTYPE_LOOP,
    LINKTYPE_NULL,
    LINKTYPE_RAW,
    PcapError,
    PcapngWriter,
    PcapStats,
    PcapWriter,
    UdpDatagram,
    ipv4_udp,
    read_udp,
)

PKTS = [
    UdpDatagram(1700000000.123456, "192.168.198.2", 2368, "192.168.198.1", 2368, bytes(range(256)) * 4),
    UdpDatagram(1700000000.125, "192.168.198.2", 2368, "192.168.198.1", 2368, b"\x00" * 1206),
    UdpDatagram(1700000001.5, "192.168.1.12", 56300, "192.168.1.5", 56301, b"x"),
    UdpDatagram(1700000002.0, "10.0.0.1", 1, "10.0.0.2", 65535, b""),
]


def _write(w: pcap._WriterBase, pkts: List[UdpDatagram] = PKTS, **kw: object) -> None:
    for p in pkts:
        w.write_udp(p.ts, p.src_ip, p.src_port, p.dst_ip, p.dst_port, p.payload, **kw)  # type: ignore[arg-type]
    w.close()


def _same(got: List[UdpDatagram], want: List[UdpDatagram], tol: float) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert g[1:] == w[1:]
        assert abs(g.ts - w.ts) <= tol


@pytest.mark.parametrize("nanosecond", [False, True])
@pytest.mark.parametrize("big_endian", [False, True])
def test_classic_pcap_roundtrip(tmp_path: Path, nanosecond: bool, big_endian: bool) -> None:
    path = tmp_path / "a.pcap"
    _write(PcapWriter(path, nanosecond=nanosecond, big_endian=big_endian))
    assert pcap.is_capture(path)
    st = PcapStats()
    got = list(read_udp(path, st))
    _same(got, PKTS, 1e-6 if not nanosecond else 1e-6)
    assert st.format == "pcap" and st.frames == 4 and st.udp == 4 and not st.truncated_file


def test_nanosecond_resolution_kept(tmp_path: Path) -> None:
    path = tmp_path / "ns.pcap"
    w = PcapWriter(path, nanosecond=True)
    w.write_udp(1000.000000123, "1.2.3.4", 1, "5.6.7.8", 2, b"a")
    w.close()
    (d,) = read_udp(path)
    assert abs(d.ts - 1000.000000123) < 1e-9


@pytest.mark.parametrize(
    "link", [LINKTYPE_ETHERNET, LINKTYPE_LINUX_SLL, LINKTYPE_LINUX_SLL2, LINKTYPE_NULL, LINKTYPE_LOOP, LINKTYPE_RAW, LINKTYPE_IPV4]
)
def test_link_types(tmp_path: Path, link: int) -> None:
    path = tmp_path / f"l{link}.pcap"
    _write(PcapWriter(path, link=link))
    _same(list(read_udp(path)), PKTS, 1e-6)


def test_null_link_other_byte_order() -> None:
    """BSD loopback stores the family in the capturing host's order; a big-endian host's file works."""
    buf = io.BytesIO()
    w = PcapWriter(buf, link=LINKTYPE_NULL)
    ip = ipv4_udp("127.0.0.1", 5, "127.0.0.1", 6, b"hi")
    w.write_frame(1.0, struct.pack(">I", 2) + ip)
    w.write_frame(2.0, struct.pack(">I", 30) + b"\x60" + b"\0" * 47)  # AF_INET6 on macOS: skipped
    buf.seek(0)
    st = PcapStats()
    got = list(read_udp(buf, st))
    assert [g.payload for g in got] == [b"hi"] and st.not_udp4 == 1


def test_vlan_tags(tmp_path: Path) -> None:
    path = tmp_path / "vlan.pcap"
    _write(PcapWriter(path), vlan=42)
    _same(list(read_udp(path)), PKTS, 1e-6)
    # QinQ: 802.1ad outer tag + 802.1Q inner tag
    buf = io.BytesIO()
    w = PcapWriter(buf)
    ip = ipv4_udp("1.1.1.1", 10, "2.2.2.2", 20, b"qinq")
    w.write_frame(3.0, b"\x02" * 12 + struct.pack(">HHHH", 0x88A8, 5, 0x8100, 7) + b"\x08\x00" + ip)
    buf.seek(0)
    (d,) = read_udp(buf)
    assert d.payload == b"qinq" and d.src_port == 10


def test_pcapng_interfaces_with_own_link_and_resolution(tmp_path: Path) -> None:
    path = tmp_path / "b.pcapng"
    w = PcapngWriter(path, links=(LINKTYPE_ETHERNET, LINKTYPE_LINUX_SLL2, LINKTYPE_RAW), tsresol=(6, 9, 0x80 | 20))
    for i, p in enumerate(PKTS):
        w.write_udp(p.ts, p.src_ip, p.src_port, p.dst_ip, p.dst_port, p.payload, interface=i % 3)
    w.close()
    assert pcap.is_capture(path)
    st = PcapStats()
    got = list(read_udp(path, st))
    _same(got, PKTS, 1e-6)
    assert st.format == "pcapng" and st.link_types == {1: 2, 276: 1, 101: 1}


def test_pcapng_big_endian_and_two_sections(tmp_path: Path) -> None:
    path = tmp_path / "c.pcapng"
    with open(path, "wb") as f:
        _write(PcapngWriter(f, big_endian=True, tsresol=(9,)), PKTS[:2])
        _write(PcapngWriter(f, links=(LINKTYPE_LINUX_SLL,)), PKTS[2:])
    _same(list(read_udp(path)), PKTS, 1e-6)


def test_pcapng_simple_packet_blocks_and_unknown_blocks() -> None:
    buf = io.BytesIO()
    w = PcapngWriter(buf, simple=True)
    w.write_udp(0.0, "1.2.3.4", 1, "5.6.7.8", 2, b"spb1")
    w._block(0x00000BAD, b"\x01\x02\x03")  # a block type this reader does not know
    w.write_udp(0.0, "1.2.3.4", 1, "5.6.7.8", 2, b"spb2")
    w.close()
    buf.seek(0)
    st = PcapStats()
    assert [d.payload for d in read_udp(buf, st)] == [b"spb1", b"spb2"]
    assert st.skipped_blocks == 1


def test_pcapng_tsoffset_option() -> None:
    """An IDB with if_tsoffset (code 14) shifts timestamps by whole seconds."""
    buf = io.BytesIO()
    w = PcapngWriter(buf, links=())
    opts = struct.pack("<HHq", 14, 8, 1000) + struct.pack("<HHB3x", 9, 1, 3) + struct.pack("<HH", 0, 0)
    w._block(1, struct.pack("<HHI", LINKTYPE_RAW, 0, 0) + opts)
    w.links = (LINKTYPE_RAW,)
    w._per_s = [1e3]
    w.write_udp(2.5, "1.2.3.4", 1, "5.6.7.8", 2, b"t")
    w.close()
    buf.seek(0)
    (d,) = read_udp(buf)
    assert d.ts == pytest.approx(1002.5)


def _raw_file(frames: List[bytes]) -> io.BytesIO:
    buf = io.BytesIO()
    w = PcapWriter(buf, link=LINKTYPE_RAW)
    for i, fr in enumerate(frames):
        w.write_frame(float(i), fr)
    buf.seek(0)
    return buf


def test_fragments_non_udp_and_bad_headers_are_counted() -> None:
    good = ipv4_udp("1.1.1.1", 1, "2.2.2.2", 2, b"ok")
    mf = bytearray(good)
    mf[6] |= 0x20  # more fragments
    off = bytearray(good)
    off[7] = 0x10  # fragment offset != 0
    tcp = bytearray(good)
    tcp[9] = 6
    badver = bytearray(good)
    badver[0] = 0x65
    shortudp = bytearray(good)
    shortudp[24:26] = b"\x00\x04"  # UDP length < 8
    cut = good[:-1]  # payload cut by snaplen
    st = PcapStats()
    got = list(read_udp(_raw_file([good, bytes(mf), bytes(off), bytes(tcp), bytes(badver), bytes(shortudp), cut]), st))
    assert [d.payload for d in got] == [b"ok"]
    assert st.fragments == 2 and st.not_udp4 == 2 and st.bad_ip == 1 and st.truncated_frames == 1
    assert st.frames == 7


def test_ethernet_non_ipv4_and_unknown_link() -> None:
    buf = io.BytesIO()
    w = PcapWriter(buf)
    w.write_frame(0.0, b"\x02" * 12 + b"\x86\xdd" + b"\x60" + b"\0" * 60)  # IPv6
    w.write_frame(0.0, b"\x02" * 12 + b"\x08\x06" + b"\0" * 28)  # ARP
    buf.seek(0)
    st = PcapStats()
    assert list(read_udp(buf, st)) == [] and st.not_udp4 == 2
    buf = io.BytesIO()
    w = PcapWriter(buf, link=147)  # a user DLT
    w.write_frame(0.0, b"\0" * 40)
    buf.seek(0)
    st = PcapStats()
    assert list(read_udp(buf, st)) == [] and st.unsupported_link == 1


def test_truncated_file_keeps_what_was_complete(tmp_path: Path) -> None:
    for cls in (PcapWriter, PcapngWriter):
        path = tmp_path / f"t.{cls.__name__}"
        _write(cls(path))
        data = path.read_bytes()
        path.write_bytes(data[:-10])
        st = PcapStats()
        got = list(read_udp(path, st))
        assert [g.payload for g in got] == [p.payload for p in PKTS[:-1]]
        assert st.truncated_file


def test_not_a_capture_raises(tmp_path: Path) -> None:
    path = tmp_path / "junk.bin"
    path.write_bytes(b"\xff\xee" * 700)
    assert not pcap.is_capture(path)
    with pytest.raises(PcapError):
        list(read_udp(path))


def test_corrupt_record_length_ends_cleanly() -> None:
    buf = io.BytesIO()
    w = PcapWriter(buf, link=LINKTYPE_RAW)
    w.write_frame(0.0, ipv4_udp("1.1.1.1", 1, "2.2.2.2", 2, b"a"))
    buf.write(struct.pack("<IIII", 0, 0, 0xFFFFFFF0, 0))
    buf.seek(0)
    st = PcapStats()
    assert [d.payload for d in read_udp(buf, st)] == [b"a"] and st.corrupt


@settings(max_examples=300, deadline=None)
@given(hst.binary(max_size=400))
def test_fuzz_frames_never_raise(frame: bytes) -> None:
    st = PcapStats()
    for link in (LINKTYPE_ETHERNET, LINKTYPE_LINUX_SLL, LINKTYPE_LINUX_SLL2, LINKTYPE_NULL, LINKTYPE_RAW, 999):
        pcap.udp_from_frame(0.0, link, frame, st)


@settings(max_examples=200, deadline=None)
@given(hst.sampled_from(["pcap", "pcapng"]), hst.binary(max_size=300), hst.integers(0, 400))
def test_fuzz_corrupted_files_never_raise_unexpectedly(kind: str, junk: bytes, at: int) -> None:
    buf = io.BytesIO()
    _write(PcapWriter(buf) if kind == "pcap" else PcapngWriter(buf), PKTS[:3])
    data = bytearray(buf.getvalue())
    at = min(at, len(data))
    data[at : at + len(junk)] = junk
    try:
        list(read_udp(io.BytesIO(bytes(data))))
    except PcapError:
        pass
