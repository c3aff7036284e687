"""Scout's recording container: every driver's raw input with receive times, for exact replay.

Format (all integers little-endian)::

    file   := magic header chunk*
    magic  := b"SCOUTREC" u16 version(=1)
    header := u32 length, msgpack map {"created": str, "config": <TOML text>, "host": str,
              "scout": version, "devices": {name: type}}   (length-prefixed, written once)
    chunk  := u32 length, u32 crc32(payload), payload
    payload:= msgpack array of RawInput records (runtime.messages.RawInput: recv, device, data, source)

Why chunks: the writer buffers records and flushes a chunk every ``flush_interval`` seconds or
``chunk_bytes`` bytes, then fsyncs it. A crash or power cut loses at most the unflushed tail; a reader
stops cleanly at the first incomplete or corrupt chunk and reports how far it got (``ReadReport``), so
a file cut at any byte is readable up to its last complete chunk.
"""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Dict, Iterator, List, Optional

import msgspec

from runtime.messages import RawInput

MAGIC = b"SCOUTREC"
VERSION = 1
_U32 = struct.Struct("<I")
_CHUNK = struct.Struct("<II")
#: Upper bound on one chunk; a length field above this is corruption, not a real chunk.
MAX_CHUNK = 64 * 2**20

_enc = msgspec.msgpack.Encoder()
_dec_records = msgspec.msgpack.Decoder(List[RawInput])
_dec_header = msgspec.msgpack.Decoder(Dict[str, Any])


class RecordingError(Exception):
    """The file is not a Scout recording (bad magic, version or header)."""


class RecordingWriter:
    """Appends RawInput records to a recording file in chunks. Not thread-safe; one writer per file."""

    def __init__(
        self,
        path: str | os.PathLike,
        header: Dict[str, Any],
        chunk_bytes: int = 256 * 1024,
        fsync: bool = True,
    ) -> None:
        self.path = Path(path)
        self.chunk_bytes = chunk_bytes
        self.fsync = fsync
        self._f: BinaryIO = open(self.path, "wb")
        head = _enc.encode(header)
        self._f.write(MAGIC + struct.pack("<H", VERSION) + _U32.pack(len(head)) + head)
        self._pending: List[RawInput] = []
        self._pending_bytes = 0
        self.records = 0
        self.chunks = 0
        self.bytes_written = self._f.tell()
        self._sync()

    def add(self, rec: RawInput) -> bool:
        """Buffer one record; returns True when the buffer is big enough that it should be flushed."""
        self._pending.append(rec)
        self._pending_bytes += len(rec.data) + 32
        return self._pending_bytes >= self.chunk_bytes

    def take_chunk(self) -> Optional[bytes]:
        """Encode the buffered records into one framed chunk (cheap; the write can happen elsewhere)."""
        if not self._pending:
            return None
        payload = _enc.encode(self._pending)
        self.records += len(self._pending)
        self._pending = []
        self._pending_bytes = 0
        return _CHUNK.pack(len(payload), zlib.crc32(payload)) + payload

    def write_chunk(self, chunk: bytes) -> None:
        """Write and fsync one framed chunk (blocking: call it from an executor in the service)."""
        self._f.write(chunk)
        self._sync()
        self.chunks += 1
        self.bytes_written += len(chunk)

    def flush(self) -> None:
        chunk = self.take_chunk()
        if chunk is not None:
            self.write_chunk(chunk)

    def close(self) -> None:
        if not self._f.closed:
            self.flush()
            self._f.close()

    def _sync(self) -> None:
        self._f.flush()
        if self.fsync:
            os.fsync(self._f.fileno())

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


@dataclass
class ReadReport:
    """How a read ended: ``complete`` when the file ended exactly at a chunk boundary."""

    chunks: int = 0
    records: int = 0
    complete: bool = True
    problem: str = ""
    bytes_ok: int = 0


@dataclass
class Recording:
    header: Dict[str, Any]
    path: Path
    report: ReadReport = field(default_factory=ReadReport)

    def records(self) -> Iterator[RawInput]:
        """Every record of every complete chunk, in file order (= receive order)."""
        with open(self.path, "rb") as f:
            _read_header(f)
            self.report = ReadReport(bytes_ok=f.tell())
            while True:
                head = f.read(_CHUNK.size)
                if not head:
                    return
                if len(head) < _CHUNK.size:
                    self._stop(f"truncated chunk header at byte {self.report.bytes_ok}")
                    return
                length, crc = _CHUNK.unpack(head)
                if length > MAX_CHUNK:
                    self._stop(f"implausible chunk length {length} at byte {self.report.bytes_ok}")
                    return
                payload = f.read(length)
                if len(payload) < length:
                    self._stop(f"truncated chunk at byte {self.report.bytes_ok} ({len(payload)} of {length} bytes)")
                    return
                if zlib.crc32(payload) != crc:
                    self._stop(f"chunk CRC mismatch at byte {self.report.bytes_ok}")
                    return
                try:
                    recs = _dec_records.decode(payload)
                except msgspec.DecodeError as e:
                    self._stop(f"undecodable chunk at byte {self.report.bytes_ok}: {e}")
                    return
                self.report.chunks += 1
                self.report.records += len(recs)
                self.report.bytes_ok += _CHUNK.size + length
                yield from recs

    def _stop(self, problem: str) -> None:
        self.report.complete = False
        self.report.problem = problem


def _read_header(f: BinaryIO) -> Dict[str, Any]:
    magic = f.read(len(MAGIC) + 2)
    if len(magic) < len(MAGIC) + 2 or magic[: len(MAGIC)] != MAGIC:
        raise RecordingError("not a Scout recording (bad magic)")
    (version,) = struct.unpack("<H", magic[len(MAGIC) :])
    if version != VERSION:
        raise RecordingError(f"recording format version {version} is not supported (this Scout reads {VERSION})")
    raw = f.read(4)
    if len(raw) < 4:
        raise RecordingError("truncated recording header")
    (n,) = _U32.unpack(raw)
    body = f.read(n)
    if len(body) < n or n > MAX_CHUNK:
        raise RecordingError("truncated recording header")
    try:
        return _dec_header.decode(body)
    except msgspec.DecodeError as e:
        raise RecordingError(f"corrupt recording header: {e}") from None


def open_recording(path: str | os.PathLike) -> Recording:
    """Open a recording for reading; raises RecordingError when it is not one."""
    p = Path(path)
    with open(p, "rb") as f:
        header = _read_header(f)
    return Recording(header=header, path=p)


def is_recording(path: str | os.PathLike) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(len(MAGIC)) == MAGIC
    except OSError:
        return False
