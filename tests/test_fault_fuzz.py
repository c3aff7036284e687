"""Hypothesis fuzzing of the byte/text parsers that had none (the other codecs have theirs next to
their unit tests; the audit table is in docs/benchmarks.md): the WitMotion I²C block decoder, the
Lakibeam1 REST overview parser, the CARMEN line parser, the recording container reader, the wire codec
and the control socket's request parser. Each must turn any input into a result or its own documented
error, never another exception.

CI runs a bounded number of examples; ``SCOUT_FUZZ_EXAMPLES=20000 python -m pytest tests/test_*fuzz*.py
tests/test_*codec*.py`` runs a long campaign (the setting below scales every test of this file).
"""

from __future__ import annotations

import json
import math
import os
import struct
from pathlib import Path
from typing import Any

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.conftest import run_async

EXAMPLES = int(os.environ.get("SCOUT_FUZZ_EXAMPLES", "300"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# -- WitMotion I²C: 24-byte register blocks ------------------------------------------------------------


@FUZZ
@given(st.binary(min_size=24, max_size=24))
def test_wit_i2c_any_block_decodes_to_bounded_si_values(block: bytes) -> None:
    from drivers import wit_i2c as w

    s = w.decode_block(block, 1.0, 1.0)
    assert all(math.isfinite(v) for v in (*s.accel, *s.gyro, *s.device_rpy))
    assert all(abs(a) <= 16 * 9.80665 + 1e-9 for a in s.accel)
    assert all(abs(g) <= math.radians(2000) + 1e-9 for g in s.gyro)
    assert all(abs(r) <= math.pi + 1e-9 for r in s.device_rpy)
    # the inverse gives the same registers back, except the magnetometer words it does not carry
    regs = struct.unpack("<12h", block)
    back = struct.unpack("<12h", w.encode_block(s.accel, s.gyro, s.device_rpy, regs[6:9]))
    assert back[:9] == regs[:9]
    assert all(b == r or {b, r} == {-32768, 32767} or abs(b - r) <= 1 for b, r in zip(back[9:], regs[9:]))


@FUZZ
@given(st.binary(max_size=64).filter(lambda b: len(b) != 24))
def test_wit_i2c_wrong_length_is_a_value_error(block: bytes) -> None:
    from drivers import wit_i2c as w

    with pytest.raises(ValueError):
        w.decode_block(block, 0.0, 0.0)
    assert not w.plausible(bytes(24)) and not w.plausible(b"\xff" * 24)


# -- Lakibeam1 REST overview --------------------------------------------------------------------------

_json_scalars = st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20)
_json = st.recursive(
    _json_scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=12), inner, max_size=5),
    max_leaves=20,
)
_overview_keys = st.sampled_from(["scanfreq", "motor_rpm", "laser_enable", "resolution", "scan_range", "host", "filter"])


@FUZZ
@given(st.one_of(_json, st.dictionaries(_overview_keys, _json, max_size=7)))
def test_lakibeam_overview_any_json_is_parsed_or_refused(doc: Any) -> None:
    from drivers.lakibeam_http import HttpError, Overview

    try:
        ov = Overview.from_json(doc)
    except HttpError:
        assert not isinstance(doc, dict)
        return
    assert ov.scanfreq is None or isinstance(ov.scanfreq, int)
    assert ov.resolution is None or isinstance(ov.resolution, float)
    json.dumps(ov.as_dict())


def test_lakibeam_overview_with_overflowing_numbers_is_not_a_crash() -> None:
    """A device (or anything answering on its address) may send 1e999, which Python's json reads as inf."""
    from drivers.lakibeam_http import Overview

    doc = json.loads('{"scanfreq": 1e999, "motor_rpm": -1e999, "scan_range": {"start": 1e999}, "host": {"port": 1e999}}')
    ov = Overview.from_json(doc)
    assert ov.scanfreq is None and ov.motor_rpm is None and ov.scan_start is None and ov.host_port is None


# -- CARMEN logs ----------------------------------------------------------------------------------------

_kinds = st.sampled_from(["FLASER", "RLASER", "ROBOTLASER1", "RAWLASER1", "ODOM", "PARAM", "TRUEPOS", "#", ""])
_tokens = st.one_of(
    st.sampled_from(["0", "1", "-1", "180", "361", "1e999", "-inf", "nan", "0.5", "100001", "x", "1.0e-3"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-10, 1000).map(str),
    st.text(alphabet="0123456789.-e+xnaif", max_size=6),
)


@FUZZ
@given(st.lists(st.tuples(_kinds, st.lists(_tokens, max_size=40)), max_size=8), st.sampled_from(["n-1", "n"]))
def test_carmen_parser_any_line_is_a_record_or_counted(lines: Any, step: str) -> None:
    from drivers.formats.carmen import CarmenParser

    p = CarmenParser(flaser_step=step)
    for i, (kind, toks) in enumerate(lines):
        p.feed(" ".join([kind, *toks]), i + 1)
    st_ = p.stats
    assert st_.lines == len(lines)
    assert sum(st_.records.values()) + st_.skipped_total + sum(st_.ignored.values()) + st_.blank + st_.comments == len(lines)


@FUZZ
@given(st.text(max_size=200))
def test_carmen_parser_arbitrary_text_never_raises(line: str) -> None:
    from drivers.formats.carmen import CarmenParser

    CarmenParser().feed(line, 1)


# -- recording container -------------------------------------------------------------------------------


def _recording(tmp: Path) -> bytes:
    from runtime.messages import RawInput
    from drivers.formats.recording import RecordingWriter

    path = tmp / "r.scoutrec"
    with RecordingWriter(path, {"config": "", "devices": {"imu": "wt61c"}}, chunk_bytes=256, fsync=False) as w:
        for i in range(60):
            if w.add(RawInput(recv=float(i), device="imu", data=bytes([i]) * (1 + i % 17))):
                w.flush()
    return path.read_bytes()


@FUZZ
@given(data=st.data())
def test_recording_reader_any_damage_reads_a_clean_prefix(tmp_path_factory: Any, data: Any) -> None:
    from drivers.formats.recording import RecordingError, open_recording

    tmp = tmp_path_factory.mktemp("rec")
    good = _recording(tmp)
    b = bytearray(good)
    for _ in range(data.draw(st.integers(0, 4))):
        i = data.draw(st.integers(0, len(b) - 1))
        b[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(b)))
    p = tmp / "damaged.scoutrec"
    p.write_bytes(bytes(b[:cut]))
    try:
        rec = open_recording(p)
        got = list(rec.records())
    except RecordingError:
        return
    ref = list(open_recording(tmp / "r.scoutrec").records())
    # CRC-checked chunks: what is read is a prefix of what was written (a corrupted header can only
    # be refused, a corrupted chunk ends the read there)
    assert got == ref[: len(got)]


@FUZZ
@given(st.binary(max_size=300))
def test_recording_reader_arbitrary_file_is_refused_or_read(tmp_path_factory: Any, blob: bytes) -> None:
    from drivers.formats.recording import MAGIC, RecordingError, open_recording

    p = tmp_path_factory.mktemp("rec") / "x.scoutrec"
    for content in (blob, MAGIC + blob):
        p.write_bytes(content)
        try:
            list(open_recording(p).records())
        except RecordingError:
            pass


# -- wire codec ----------------------------------------------------------------------------------------


@FUZZ
@given(st.binary(max_size=200))
def test_wire_decode_arbitrary_bytes_raises_only_msgspec_errors(blob: bytes) -> None:
    from runtime import wire

    try:
        wire.decode(blob)
    except msgspec.MsgspecError:
        pass


# -- control socket requests ---------------------------------------------------------------------------


def _server() -> Any:
    from runtime.control import ControlServer

    srv = ControlServer("/nonexistent/never-bound.sock", max_request_bytes=4096)

    async def echo(args: Any) -> Any:
        return args

    srv.register("echo", echo)
    return srv


@FUZZ
@given(st.one_of(st.binary(max_size=300), _json.map(lambda d: json.dumps(d).encode()),
                 st.dictionaries(st.sampled_from(["cmd", "args", "id"]), _json, max_size=3).map(lambda d: json.dumps(d).encode())))
def test_control_any_request_line_gets_a_reply(line: bytes) -> None:
    srv = _server()
    reply = run_async(srv.handle_line(line))
    assert isinstance(reply, dict) and isinstance(reply.get("ok"), bool)
    json.dumps(reply)


def test_control_deeply_nested_request_gets_an_error_reply() -> None:
    """A request line of 4000 '[' (within max_request_bytes) must be answered, not kill the client task."""
    srv = _server()
    reply = run_async(srv.handle_line(b"[" * 4000 + b"\n"))
    assert reply["ok"] is False and srv.errors == 1


# -- Arduino host command lines (the firmware twin's parser, `scout decode arduino --direction host`) -------


@FUZZ
@given(st.one_of(st.binary(max_size=40), st.from_regex(rb"\A(STOP|HEARTBEAT|[FB][0-9]{1,4}|SERVO[12][0-9]{1,4})\r?\n?\Z")))
def test_arduino_command_parser_is_strict_and_total(line: bytes) -> None:
    from drivers import arduino as ar

    cmd = ar.parse_command_line(line)
    if cmd is None:
        return
    if cmd.op in ("F", "B", "SERVO1", "SERVO2"):
        assert 0 <= cmd.value <= (255 if cmd.op in ("F", "B") else 180)  # out of range is refused, never clamped
    # what it accepts means the same as the host encoder's line for that command (speed 0 is sent as STOP)
    again = ar.parse_command_line(ar.encode(cmd))
    assert again == cmd or (cmd.op in ("F", "B") and cmd.value == 0 and again == ar.STOP)


# -- button sysfs values ------------------------------------------------------------------------------------


@FUZZ
@given(st.binary(max_size=16))
def test_sysfs_value_parser_is_total(data: bytes) -> None:
    from drivers.button import parse_sysfs_value

    v = parse_sysfs_value(data)
    assert v in (True, False, None)
    if data.strip() in (b"0", b"1"):
        assert v is (data.strip() == b"1")
