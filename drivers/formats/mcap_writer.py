"""A small MCAP writer (no dependency): the container Foxglove opens by drag and drop.

Follows the MCAP specification (https://mcap.dev/spec, format version 0): the magic ``\\x89MCAP0\\r\\n``,
then records ``opcode u8, length u64, content`` little-endian; strings are ``u32 length + UTF-8``, maps
``u32 byte length + pairs``. Written here: Header (0x01), Schema (0x03) and Channel (0x04) records
ahead of their first Message (0x05) in the data section, unchunked (the spec allows Message records
outside chunks; readers fall back to a linear scan), DataEnd (0x0F, CRC of the data section), then the
summary section: every Schema and Channel again, Statistics (0x0B), and the Summary Offset records
(0x0E) pointing at each group, and the Footer (0x02) with the summary offsets and the CRC of the
summary, and the magic again.

The writer works on an in-memory buffer: a session file is built off the loop and written atomically
by the caller (:mod:`drivers.formats.atomic`), so a half-written MCAP never appears on disk.
"""

from __future__ import annotations

import struct
import zlib
from typing import Dict, List, Mapping, Tuple

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
OP_STATISTICS, OP_SUMMARY_OFFSET, OP_DATA_END = 0x0B, 0x0E, 0x0F
PROFILE = ""  # no well-known profile: JSON messages with JSON schemas


def _str(s: str) -> bytes:
    b = s.encode("utf-8")
    return struct.pack("<I", len(b)) + b


def _map(m: Mapping[str, str]) -> bytes:
    body = b"".join(_str(k) + _str(v) for k, v in sorted(m.items()))
    return struct.pack("<I", len(body)) + body


def _record(op: int, content: bytes) -> bytes:
    return struct.pack("<BQ", op, len(content)) + content


class McapWriter:
    """Collect schemas, channels and messages; :meth:`finish` returns the whole file's bytes.

    ``add_schema(name, encoding, data) -> id``, ``add_channel(topic, schema_id, message_encoding,
    metadata) -> id``, ``add_message(channel_id, log_time_ns, data, publish_time_ns)``.
    ``size`` is the bytes so far (the caller bounds the file with it).
    """

    def __init__(self, library: str = "scout") -> None:
        self._buf = bytearray(MAGIC)
        self._buf += _record(OP_HEADER, _str(PROFILE) + _str(library))
        self._schemas: List[bytes] = []
        self._channels: List[bytes] = []
        self._counts: Dict[int, int] = {}
        self._seq: Dict[int, int] = {}
        self._t0 = 0
        self._t1 = 0
        self._messages = 0
        self._done = False

    @property
    def size(self) -> int:
        return len(self._buf)

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1  # 0 means "no schema"
        rec = _record(OP_SCHEMA, struct.pack("<H", sid) + _str(name) + _str(encoding) + struct.pack("<I", len(data)) + data)
        self._schemas.append(rec)
        self._buf += rec
        return sid

    def add_channel(self, topic: str, schema_id: int, message_encoding: str = "json",
                    metadata: Mapping[str, str] = {}) -> int:
        cid = len(self._channels)
        rec = _record(OP_CHANNEL, struct.pack("<HH", cid, schema_id) + _str(topic) + _str(message_encoding) + _map(metadata))
        self._channels.append(rec)
        self._counts[cid] = 0
        self._seq[cid] = 0
        self._buf += rec
        return cid

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int = -1) -> None:
        if channel_id not in self._counts:
            raise ValueError(f"unknown channel {channel_id}")
        log_time = max(int(log_time), 0)
        pub = log_time if publish_time < 0 else int(publish_time)
        self._buf += _record(OP_MESSAGE, struct.pack("<HIQQ", channel_id, self._seq[channel_id], log_time, pub) + data)
        self._seq[channel_id] += 1
        self._counts[channel_id] += 1
        if self._messages == 0 or log_time < self._t0:
            self._t0 = log_time
        self._t1 = max(self._t1, log_time)
        self._messages += 1

    def finish(self) -> bytearray:
        """The file: data end, summary (schemas, channels, statistics), summary offsets, footer.

        Returned as the writer's own buffer, not a ``bytes`` copy: a session's file is tens of MB,
        and the copy was one more of them at every save (``scout bench memory``, issue 15)."""
        if self._done:
            raise RuntimeError("finish() called twice")
        self._done = True
        buf = self._buf
        buf += _record(OP_DATA_END, struct.pack("<I", zlib.crc32(buf)))
        summary_start = len(buf)
        groups: List[Tuple[int, int, int]] = []
        for op, recs in ((OP_SCHEMA, self._schemas), (OP_CHANNEL, self._channels)):
            if recs:
                start = len(buf)
                for r in recs:
                    buf += r
                groups.append((op, start, len(buf) - start))
        counts = b"".join(struct.pack("<HQ", c, n) for c, n in sorted(self._counts.items()))
        stats = struct.pack("<QHIIIIQQ", self._messages, len(self._schemas), len(self._channels), 0, 0, 0,
                            self._t0, self._t1) + struct.pack("<I", len(counts)) + counts
        start = len(buf)
        buf += _record(OP_STATISTICS, stats)
        groups.append((OP_STATISTICS, start, len(buf) - start))
        summary_offset_start = len(buf)
        for op, start, length in groups:
            buf += _record(OP_SUMMARY_OFFSET, struct.pack("<BQQ", op, start, length))
        footer_head = struct.pack("<BQ", OP_FOOTER, 8 + 8 + 4) + struct.pack("<QQ", summary_start, summary_offset_start)
        crc = zlib.crc32(bytes(buf[summary_start:]) + footer_head)
        buf += footer_head + struct.pack("<I", crc)
        buf += MAGIC
        return buf
