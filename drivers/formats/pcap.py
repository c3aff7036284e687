"""Read UDP datagrams out of pcap / pcapng captures, and write such captures (tests, recording).

``scout decode`` and ``scout replay`` take Wireshark/tcpdump captures of the sensors' UDP traffic, so
this reader handles what such tools actually write:

* **Classic pcap** (libpcap format): magic ``0xA1B2C3D4`` (µs timestamps) or ``0xA1B23C4D`` (ns), in
  either byte order (the writer's native order; the magic read back tells which). The 32-bit link-type
  field may carry FCS bits in its top nibble (pcap spec "LinkType and additional information"): only the
  low 16 bits are the link type.
* **pcapng**: blocks ``type u32, total length u32, body, total length u32``, 32-bit aligned. Section
  Header Block (0x0A0D0D0A, byte-order magic 0x1A2B3C4D: each section has its own byte order and its own
  interfaces), Interface Description Block (1: link type, snaplen, options ``if_tsresol`` (code 9: MSB
  clear = 10^-n s, set = 2^-n s; default 10^-6) and ``if_tsoffset`` (code 14, seconds added)), Enhanced
  Packet Block (6), Simple Packet Block (3: interface 0, no timestamp; it gets the last timestamp seen)
  and the obsolete Packet Block (2). Other blocks (name resolution, statistics, custom) are skipped.
* **Link types**: 1 Ethernet (with any number of 802.1Q / 802.1ad VLAN tags), 113 Linux "cooked" SLL
  (16-byte header, protocol at offset 14), 276 SLL2 (20-byte header, protocol at offset 0), 0 BSD
  loopback/NULL (4-byte address family in the *capturing host's* byte order, so both are tried; AF_INET
  = 2), 108 OpenBSD LOOP (family in network order), 101/228 raw IPv4 (12 and 14, used by some BSDs for
  DLT_RAW, too).
* **IPv4 + UDP** only. Fragments (MF set or a non-zero fragment offset) are skipped and counted: a
  sensor datagram is never fragmented on a 1500-byte MTU, and reassembly is not worth its state. IPv6,
  ARP, TCP and the like are counted as ``not_udp4``.

Sources: the pcap and pcapng formats as specified by the IETF OPSAWG drafts
(draft-ietf-opsawg-pcap, draft-ietf-opsawg-pcapng) and the tcpdump.org link-layer header type list;
no code from elsewhere.

The reader yields :class:`UdpDatagram` ``(ts, src_ip, src_port, dst_ip, dst_port, payload)`` with
``ts`` in seconds (float, capture clock) and keeps counters in :class:`PcapStats`. A truncated or
corrupted file ends the iteration with ``stats.truncated_file`` / ``stats.corrupt`` set instead of
raising; a file that is not a capture at all raises :class:`PcapError`.

The writers (:class:`PcapWriter`, :class:`PcapngWriter`) produce Ethernet/IPv4/UDP frames (or the
other link types, for tests) with correct IPv4 header checksums; UDP checksums are left 0 (allowed
for IPv4), which is also what many NICs' capture shows with checksum offload.
"""

from __future__ import annotations

import os
import socket
import struct
from dataclasses import dataclass, field
from typing import BinaryIO, Dict, Iterator, List, NamedTuple, Optional, Tuple, Union

PCAP_MAGIC_US = 0xA1B2C3D4
PCAP_MAGIC_NS = 0xA1B23C4D
PCAPNG_SHB = 0x0A0D0D0A
PCAPNG_BOM = 0x1A2B3C4D

LINKTYPE_NULL = 0
LINKTYPE_ETHERNET = 1
LINKTYPE_RAW = 101
LINKTYPE_LOOP = 108
LINKTYPE_LINUX_SLL = 113
LINKTYPE_IPV4 = 228
LINKTYPE_LINUX_SLL2 = 276
_RAW_ALIASES = (12, 14, LINKTYPE_RAW, LINKTYPE_IPV4)

ETH_IPV4 = 0x0800
ETH_VLAN = (0x8100, 0x88A8, 0x9100)

PathOrFile = Union[str, "os.PathLike[str]", BinaryIO]


class PcapError(ValueError):
    """The input is not a pcap/pcapng capture (or uses a format version this reader does not know)."""


class UdpDatagram(NamedTuple):
    """One UDP payload from a capture; ``ts`` in seconds of the capture clock."""

    ts: float
    src_ip: str
    src_port: int
    dst_ip: str
    dst_port: int
    payload: bytes


@dataclass
class PcapStats:
    """What the reader saw and skipped, for decode summaries (every skip has a reason)."""

    format: str = ""
    frames: int = 0
    udp: int = 0
    not_udp4: int = 0
    fragments: int = 0
    truncated_frames: int = 0
    bad_ip: int = 0
    unsupported_link: int = 0
    skipped_blocks: int = 0
    truncated_file: bool = False
    corrupt: str = ""
    link_types: Dict[int, int] = field(default_factory=dict)

    def as_dict(self) -> Dict[str, object]:
        return {
            "format": self.format,
            "frames": self.frames,
            "udp": self.udp,
            "not_udp4": self.not_udp4,
            "fragments": self.fragments,
            "truncated_frames": self.truncated_frames,
            "bad_ip": self.bad_ip,
            "unsupported_link": self.unsupported_link,
            "skipped_blocks": self.skipped_blocks,
            "truncated_file": self.truncated_file,
            "corrupt": self.corrupt,
            "link_types": {str(k): v for k, v in sorted(self.link_types.items())},
        }


# ------------------------------------------------------------------------------------------------
# frame level: (timestamp, link type, bytes)
# ------------------------------------------------------------------------------------------------


def sniff(head: bytes) -> Optional[str]:
    """``"pcap"``, ``"pcapng"`` or None from the first 4 bytes of a file."""
    if len(head) < 4:
        return None
    (le,) = struct.unpack("<I", head[:4])
    (be,) = struct.unpack(">I", head[:4])
    if le in (PCAP_MAGIC_US, PCAP_MAGIC_NS) or be in (PCAP_MAGIC_US, PCAP_MAGIC_NS):
        return "pcap"
    if le == PCAPNG_SHB:
        return "pcapng"
    return None


def is_capture(path: PathOrFile) -> bool:
    """True when the file starts with a pcap or pcapng magic number."""
    if isinstance(path, (str, os.PathLike)):
        with open(path, "rb") as f:
            return sniff(f.read(4)) is not None
    pos = path.tell()
    try:
        return sniff(path.read(4)) is not None
    finally:
        path.seek(pos)


def iter_frames(f: BinaryIO, stats: Optional[PcapStats] = None) -> Iterator[Tuple[float, int, bytes]]:
    """Every captured frame as ``(ts_seconds, link_type, frame_bytes)``."""
    st = stats if stats is not None else PcapStats()
    head = f.read(4)
    kind = sniff(head)
    if kind == "pcap":
        st.format = "pcap"
        yield from _iter_pcap(f, head, st)
    elif kind == "pcapng":
        st.format = "pcapng"
        yield from _iter_pcapng(f, head, st)
    else:
        raise PcapError("not a pcap or pcapng file (unknown magic number)")


def _iter_pcap(f: BinaryIO, magic: bytes, st: PcapStats) -> Iterator[Tuple[float, int, bytes]]:
    (le,) = struct.unpack("<I", magic)
    endian = "<" if le in (PCAP_MAGIC_US, PCAP_MAGIC_NS) else ">"
    (m,) = struct.unpack(endian + "I", magic)
    scale = 1e-9 if m == PCAP_MAGIC_NS else 1e-6
    rest = f.read(20)
    if len(rest) != 20:
        st.truncated_file = True
        return
    major, _minor, _zone, _sigfigs, _snap, network = struct.unpack(endian + "HHiIII", rest)
    if major != 2:
        raise PcapError(f"pcap major version {major} is not supported")
    link = network & 0xFFFF
    rec = struct.Struct(endian + "IIII")
    while True:
        h = f.read(16)
        if not h:
            return
        if len(h) != 16:
            st.truncated_file = True
            return
        sec, frac, incl, _orig = rec.unpack(h)
        if incl > 0x4000000:  # 64 MiB: no real frame is this long, the file is damaged
            st.corrupt = f"record length {incl} at offset {f.tell() - 16}"
            return
        data = f.read(incl)
        if len(data) != incl:
            st.truncated_file = True
            return
        st.frames += 1
        yield sec + frac * scale, link, data


def _read_shb(f: BinaryIO, head: bytes, st: PcapStats) -> Optional[str]:
    """The rest of a Section Header Block after its first 8 bytes ``head``: the section's byte order
    (``"<"`` or ``">"``), or None when the file ends or is damaged there (``st`` says which).
    Raises :class:`PcapError` for a pcapng major version other than 1."""
    bom = f.read(4)
    if len(bom) != 4:
        st.truncated_file = True
        return None
    if struct.unpack("<I", bom)[0] == PCAPNG_BOM:
        endian = "<"
    elif struct.unpack(">I", bom)[0] == PCAPNG_BOM:
        endian = ">"
    else:
        st.corrupt = "section header with a bad byte-order magic"
        return None
    (blen,) = struct.unpack(endian + "I", head[4:])
    if blen < 28 or blen % 4:
        st.corrupt = f"section header length {blen}"
        return None
    body = f.read(blen - 12)
    if len(body) != blen - 12:
        st.truncated_file = True
        return None
    major = struct.unpack_from(endian + "H", body, 0)[0]
    if major != 1:
        raise PcapError(f"pcapng major version {major} is not supported")
    return endian


def _iter_pcapng(f: BinaryIO, first: bytes, st: PcapStats) -> Iterator[Tuple[float, int, bytes]]:
    endian = "<"
    # per-interface (link type, ts units per second as float, ts offset in s, snaplen)
    ifaces: List[Tuple[int, float, float, int]] = []
    last_ts = 0.0
    pending = first
    while True:
        head = pending + f.read(8 - len(pending))
        pending = b""
        if not head:
            return
        if len(head) != 8:
            st.truncated_file = True
            return
        (btype_le,) = struct.unpack("<I", head[:4])
        if btype_le == PCAPNG_SHB:
            section = _read_shb(f, head, st)
            if section is None:
                return
            endian = section
            ifaces = []
            continue
        btype, blen = struct.unpack(endian + "II", head)
        if blen < 12 or blen % 4 or blen > 0x4000000:
            st.corrupt = f"block length {blen} at offset {f.tell() - 8}"
            return
        body = f.read(blen - 8)
        if len(body) != blen - 8:
            st.truncated_file = True
            return
        body = body[:-4]  # trailing copy of the length
        if btype == 1:  # Interface Description Block
            if len(body) < 8:
                st.corrupt = "short interface description block"
                return
            link, _res, snap = struct.unpack_from(endian + "HHI", body, 0)
            per_s, offset = _idb_options(body[8:], endian)
            ifaces.append((link, per_s, offset, snap))
        elif btype == 6 or btype == 2:  # Enhanced Packet Block / obsolete Packet Block
            if len(body) < 20:
                st.corrupt = "short packet block"
                return
            if btype == 6:
                iface, hi, lo, cap, _orig = struct.unpack_from(endian + "IIIII", body, 0)
            else:
                iface, _drops, hi, lo, cap, _orig = struct.unpack_from(endian + "HHIIII", body, 0)
            if iface >= len(ifaces) or 20 + cap > len(body):
                st.corrupt = "packet block refers to an unknown interface or overruns its block"
                return
            link, per_s, offset, _snap = ifaces[iface]
            last_ts = ((hi << 32) | lo) / per_s + offset
            st.frames += 1
            yield last_ts, link, body[20 : 20 + cap]
        elif btype == 3:  # Simple Packet Block: interface 0, no timestamp
            if not ifaces or len(body) < 4:
                st.corrupt = "simple packet block without an interface"
                return
            (orig,) = struct.unpack_from(endian + "I", body, 0)
            link, _per_s, _offset, snap = ifaces[0]
            cap = min(orig, len(body) - 4, snap if snap else orig)
            st.frames += 1
            yield last_ts, link, body[4 : 4 + cap]
        else:
            st.skipped_blocks += 1


def _idb_options(opts: bytes, endian: str) -> Tuple[float, float]:
    """``if_tsresol`` as ticks per second and ``if_tsoffset`` in s from an IDB's option list."""
    per_s = 1e6
    offset = 0.0
    i = 0
    while i + 4 <= len(opts):
        code, length = struct.unpack_from(endian + "HH", opts, i)
        i += 4
        val = opts[i : i + length]
        i += (length + 3) & ~3
        if code == 0:
            break
        if code == 9 and length >= 1:
            r = val[0]
            per_s = float(2 ** (r & 0x7F)) if r & 0x80 else float(10**r)
        elif code == 14 and length >= 8:
            offset = float(struct.unpack(endian + "q", val[:8])[0])
    return per_s, offset


# ------------------------------------------------------------------------------------------------
# network level: link header -> IPv4 -> UDP
# ------------------------------------------------------------------------------------------------


def _ip_offset(link: int, frame: bytes) -> Optional[int]:
    """Offset of the IPv4 header in ``frame``, -1 for a non-IPv4 frame, None for an unknown link."""
    n = len(frame)
    if link == LINKTYPE_ETHERNET:
        off = 12
        if n < off + 2:
            return -1
        eth = (frame[off] << 8) | frame[off + 1]
        while eth in ETH_VLAN:
            off += 4
            if n < off + 2:
                return -1
            eth = (frame[off] << 8) | frame[off + 1]
        return off + 2 if eth == ETH_IPV4 else -1
    if link == LINKTYPE_LINUX_SLL:
        if n < 16:
            return -1
        return 16 if ((frame[14] << 8) | frame[15]) == ETH_IPV4 else -1
    if link == LINKTYPE_LINUX_SLL2:
        if n < 20:
            return -1
        return 20 if ((frame[0] << 8) | frame[1]) == ETH_IPV4 else -1
    if link == LINKTYPE_NULL:
        if n < 4:
            return -1
        # AF_INET is 2 on every BSD and Linux; the word is in the capturing host's byte order.
        fam_le, fam_be = struct.unpack_from("<I", frame)[0], struct.unpack_from(">I", frame)[0]
        return 4 if 2 in (fam_le, fam_be) else -1
    if link == LINKTYPE_LOOP:
        if n < 4:
            return -1
        return 4 if struct.unpack_from(">I", frame)[0] == 2 else -1
    if link in _RAW_ALIASES:
        return 0 if n >= 1 and frame[0] >> 4 == 4 else -1
    return None


def _ntoa(b: bytes) -> str:
    return f"{b[0]}.{b[1]}.{b[2]}.{b[3]}"


def udp_from_frame(ts: float, link: int, frame: bytes, st: PcapStats) -> Optional[UdpDatagram]:
    """The UDP datagram inside one captured frame, or None (with the reason counted in ``st``)."""
    st.link_types[link] = st.link_types.get(link, 0) + 1
    off = _ip_offset(link, frame)
    if off is None:
        st.unsupported_link += 1
        return None
    if off < 0:
        st.not_udp4 += 1
        return None
    n = len(frame)
    if n < off + 20:
        st.truncated_frames += 1
        return None
    vihl = frame[off]
    ihl = (vihl & 0x0F) * 4
    if vihl >> 4 != 4 or ihl < 20:
        st.bad_ip += 1
        return None
    total = (frame[off + 2] << 8) | frame[off + 3]
    flags_frag = (frame[off + 6] << 8) | frame[off + 7]
    proto = frame[off + 9]
    if proto != 17:
        st.not_udp4 += 1
        return None
    if flags_frag & 0x3FFF:  # MF bit or a fragment offset
        st.fragments += 1
        return None
    if total < ihl + 8:
        st.bad_ip += 1
        return None
    u = off + ihl
    if n < u + 8:
        st.truncated_frames += 1
        return None
    sport, dport, ulen = struct.unpack_from(">HHH", frame, u)
    if ulen < 8 or ulen > total - ihl:
        st.bad_ip += 1
        return None
    end = u + ulen
    if end > n:  # cut by the capture's snaplen
        st.truncated_frames += 1
        return None
    st.udp += 1
    return UdpDatagram(
        ts, _ntoa(frame[off + 12 : off + 16]), sport, _ntoa(frame[off + 16 : off + 20]), dport, frame[u + 8 : end]
    )


def read_udp(src: PathOrFile, stats: Optional[PcapStats] = None) -> Iterator[UdpDatagram]:
    """Every IPv4/UDP datagram in a pcap/pcapng file or binary stream, in file order."""
    st = stats if stats is not None else PcapStats()
    if isinstance(src, (str, os.PathLike)):
        with open(src, "rb", buffering=1 << 16) as f:
            yield from _read_udp(f, st)
    else:
        yield from _read_udp(src, st)


def _read_udp(f: BinaryIO, st: PcapStats) -> Iterator[UdpDatagram]:
    for ts, link, frame in iter_frames(f, st):
        d = udp_from_frame(ts, link, frame, st)
        if d is not None:
            yield d


# ------------------------------------------------------------------------------------------------
# writing
# ------------------------------------------------------------------------------------------------


def _ip_checksum(header: bytes) -> int:
    s = sum(struct.unpack(f">{len(header) // 2}H", header))
    while s >> 16:
        s = (s & 0xFFFF) + (s >> 16)
    return (~s) & 0xFFFF


def ipv4_udp(src_ip: str, src_port: int, dst_ip: str, dst_port: int, payload: bytes, ident: int = 0) -> bytes:
    """An IPv4 packet (no options, DF set, TTL 64) carrying one UDP datagram (checksum 0)."""
    ulen = 8 + len(payload)
    total = 20 + ulen
    if total > 0xFFFF:
        raise ValueError("UDP payload too large for one IPv4 packet")
    hdr = struct.pack(
        ">BBHHHBBH4s4s",
        0x45,
        0,
        total,
        ident & 0xFFFF,
        0x4000,
        64,
        17,
        0,
        socket.inet_aton(src_ip),
        socket.inet_aton(dst_ip),
    )
    hdr = hdr[:10] + struct.pack(">H", _ip_checksum(hdr)) + hdr[12:]
    return hdr + struct.pack(">HHHH", src_port, dst_port, ulen, 0) + payload


def frame_for(link: int, ip_packet: bytes, vlan: Optional[int] = None) -> bytes:
    """Wrap an IPv4 packet in the link-layer header of ``link`` (Ethernet optionally VLAN-tagged)."""
    if link == LINKTYPE_ETHERNET:
        head = b"\x02\x00\x00\x00\x00\x01" + b"\x02\x00\x00\x00\x00\x02"
        if vlan is not None:
            head += struct.pack(">HH", 0x8100, vlan & 0x0FFF)
        return head + struct.pack(">H", ETH_IPV4) + ip_packet
    if link == LINKTYPE_LINUX_SLL:
        return struct.pack(">HHH8sH", 0, 1, 6, b"\x02\x00\x00\x00\x00\x02\x00\x00", ETH_IPV4) + ip_packet
    if link == LINKTYPE_LINUX_SLL2:
        return struct.pack(">HHIHBB8s", ETH_IPV4, 0, 2, 1, 0, 6, b"\x02\x00\x00\x00\x00\x02\x00\x00") + ip_packet
    if link == LINKTYPE_NULL:
        return struct.pack("=I", 2) + ip_packet
    if link == LINKTYPE_LOOP:
        return struct.pack(">I", 2) + ip_packet
    if link in _RAW_ALIASES:
        return ip_packet
    raise ValueError(f"cannot write link type {link}")


class _WriterBase:
    def __init__(self, dst: PathOrFile) -> None:
        if isinstance(dst, (str, os.PathLike)):
            self._f: BinaryIO = open(dst, "wb")
            self._own = True
        else:
            self._f = dst
            self._own = False
        self._ident = 0

    def write_udp(
        self,
        ts: float,
        src_ip: str,
        src_port: int,
        dst_ip: str,
        dst_port: int,
        payload: bytes,
        vlan: Optional[int] = None,
        interface: int = 0,
    ) -> None:
        """Write one UDP datagram as a full frame of this writer's link type."""
        self._ident += 1
        ip = ipv4_udp(src_ip, src_port, dst_ip, dst_port, payload, self._ident)
        self.write_frame(ts, frame_for(self._link(interface), ip, vlan), interface=interface)

    def write_frame(self, ts: float, frame: bytes, interface: int = 0) -> None:  # pragma: no cover
        raise NotImplementedError

    def _link(self, interface: int) -> int:  # pragma: no cover
        raise NotImplementedError

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        if self._own:
            self._f.close()
        else:
            self._f.flush()

    def __enter__(self) -> "_WriterBase":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class PcapWriter(_WriterBase):
    """Classic pcap (native little-endian), µs or ns timestamps, one link type for the whole file."""

    def __init__(
        self, dst: PathOrFile, link: int = LINKTYPE_ETHERNET, nanosecond: bool = False, big_endian: bool = False
    ) -> None:
        super().__init__(dst)
        self.link = link
        self.nanosecond = nanosecond
        self._e = ">" if big_endian else "<"
        magic = PCAP_MAGIC_NS if nanosecond else PCAP_MAGIC_US
        self._f.write(struct.pack(self._e + "IHHiIII", magic, 2, 4, 0, 0, 262144, link))

    def _link(self, interface: int) -> int:
        return self.link

    def write_frame(self, ts: float, frame: bytes, interface: int = 0) -> None:
        per = 1_000_000_000 if self.nanosecond else 1_000_000
        ticks = int(round(ts * per))
        sec, frac = divmod(ticks, per)
        self._f.write(struct.pack(self._e + "IIII", sec, frac, len(frame), len(frame)) + frame)


class PcapngWriter(_WriterBase):
    """pcapng: one section, one interface per entry of ``links`` with its own ``if_tsresol``.

    ``tsresol`` is the if_tsresol byte (6 = µs, 9 = ns, 0x80 | n = 2^-n s). ``simple=True`` writes
    Simple Packet Blocks for interface 0 (no timestamps), to exercise readers.
    """

    def __init__(
        self,
        dst: PathOrFile,
        links: Tuple[int, ...] = (LINKTYPE_ETHERNET,),
        tsresol: Tuple[int, ...] = (6,),
        big_endian: bool = False,
        simple: bool = False,
    ) -> None:
        super().__init__(dst)
        self._e = ">" if big_endian else "<"
        self.links = links
        self.simple = simple
        res = list(tsresol) + [6] * (len(links) - len(tsresol))
        self._per_s = [float(2 ** (r & 0x7F)) if r & 0x80 else float(10**r) for r in res]
        e = self._e
        shb_body = struct.pack(e + "IHHq", PCAPNG_BOM, 1, 0, -1)
        self._block(PCAPNG_SHB, shb_body)
        for link, r in zip(links, res):
            opt = struct.pack(e + "HH", 9, 1) + bytes([r]) + b"\0\0\0" + struct.pack(e + "HH", 0, 0)
            self._block(1, struct.pack(e + "HHI", link, 0, 262144) + opt)

    def _block(self, btype: int, body: bytes) -> None:
        pad = (-len(body)) % 4
        blen = 12 + len(body) + pad
        self._f.write(struct.pack(self._e + "II", btype, blen) + body + b"\0" * pad + struct.pack(self._e + "I", blen))

    def _link(self, interface: int) -> int:
        return self.links[interface]

    def write_frame(self, ts: float, frame: bytes, interface: int = 0) -> None:
        e = self._e
        if self.simple and interface == 0:
            self._block(3, struct.pack(e + "I", len(frame)) + frame)
            return
        ticks = int(round(ts * self._per_s[interface]))
        body = struct.pack(e + "IIIII", interface, ticks >> 32, ticks & 0xFFFFFFFF, len(frame), len(frame)) + frame
        self._block(6, body)
