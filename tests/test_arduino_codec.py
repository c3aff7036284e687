"""Arduino motor-link codec: every command, clamping, every reply type, junk and overlong lines."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import arduino as a

WELL_FORMED = re.compile(rb"^(F([1-9]|[1-9][0-9]|1[0-9][0-9]|2[0-4][0-9]|25[0-5])|B([1-9]|[1-9][0-9]|1[0-9][0-9]|2[0-4][0-9]|25[0-5])|STOP|HEARTBEAT|SERVO[12]([0-9]|[1-9][0-9]|1[0-7][0-9]|180))\n$")


# -- encoding -----------------------------------------------------------------------------------------


def test_every_command_encodes_to_its_line() -> None:
    assert a.encode(a.forward(150)) == b"F150\n"
    assert a.encode(a.backward(80)) == b"B80\n"
    assert a.encode(a.STOP) == b"STOP\n"
    assert a.encode(a.HEARTBEAT) == b"HEARTBEAT\n"
    assert a.encode(a.servo(1, 90)) == b"SERVO190\n"
    assert a.encode(a.servo(2, 0)) == b"SERVO20\n"
    assert a.encode(a.forward(255)) == b"F255\n"
    assert a.encode(a.backward(1)) == b"B1\n"


@pytest.mark.parametrize(
    "value, expected",
    [(300, 255), (255.4, 255), (-5, 0), (0.4, 0), (149.6, 150), (math.inf, 255), (-math.inf, 0), (math.nan, 0)],
)
def test_speed_is_clamped_and_rounded(value: float, expected: int) -> None:
    line = a.encode(a.forward(value))
    assert line == (f"F{expected}\n".encode() if expected else b"STOP\n")
    assert WELL_FORMED.match(line)


@pytest.mark.parametrize("value, expected", [(200, 180), (-1, 0), (90.6, 91), (math.nan, 0), (math.inf, 180)])
def test_servo_angle_is_clamped(value: float, expected: int) -> None:
    assert a.encode(a.servo(1, value)) == f"SERVO1{expected}\n".encode()
    assert a.encode(a.servo(2, value)) == f"SERVO2{expected}\n".encode()


def test_zero_speed_is_sent_as_stop() -> None:
    assert a.forward(0) == a.STOP and a.backward(0) == a.STOP
    # Even a hand-built command with a bad value yields a well-formed line.
    assert a.encode(a.MotorCommand("F", 0)) == b"STOP\n"
    assert a.encode(a.MotorCommand("B", 999)) == b"B255\n"
    assert a.encode(a.MotorCommand("SERVO2", -40)) == b"SERVO20\n"


def test_unknown_op_and_servo_channel_are_bugs() -> None:
    with pytest.raises(ValueError):
        a.encode(a.MotorCommand("X", 1))  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        a.servo(3, 10)


@given(
    op=st.sampled_from(["F", "B", "SERVO1", "SERVO2", "STOP", "HEARTBEAT"]),
    value=st.one_of(st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True)),
)
def test_no_value_can_produce_a_malformed_line(op: str, value: float) -> None:
    if op in ("F", "B"):
        cmd = a.forward(value) if op == "F" else a.backward(value)
    elif op.startswith("SERVO"):
        cmd = a.servo(int(op[-1]), value)
    else:
        cmd = a.STOP if op == "STOP" else a.HEARTBEAT
    line = a.encode(cmd)
    assert WELL_FORMED.match(line), line
    # The firmware-side parser accepts exactly what we write, and means the same thing.
    assert a.parse_command_line(line) == cmd
    raw = a.encode(a.MotorCommand(op, value if isinstance(value, int) else 0))  # type: ignore[arg-type]
    assert WELL_FORMED.match(raw)


def test_command_for_drive_actions() -> None:
    assert a.command_for("forward", 150) == a.MotorCommand("F", 150)
    assert a.command_for("backward", 300) == a.MotorCommand("B", 255)
    assert a.command_for("stop", 200) == a.STOP
    assert a.command_for("sideways", 10) == a.STOP
    assert list(a.servo_commands(None, None)) == []
    assert list(a.servo_commands(10, 200)) == [a.MotorCommand("SERVO1", 10), a.MotorCommand("SERVO2", 180)]


def test_parse_command_line_is_strict() -> None:
    assert a.parse_command_line(b"F150\r\n") == a.MotorCommand("F", 150)
    assert a.parse_command_line(b"  STOP  ") == a.STOP
    for bad in (b"F256", b"F-1", b"F", b"f150", b"STOPP", b"SERVO3 10", b"SERVO1181", b"F1500", b"", b"F 150"):
        assert a.parse_command_line(bad) is None, bad


# -- replies ------------------------------------------------------------------------------------------


def _events(data: bytes, **kw: int) -> list:
    p = a.ReplyParser(**kw)
    return p.feed(data, 12.5)


def test_every_reply_type() -> None:
    data = (
        b"Arduino Motor Controller Ready\r\n"
        b"Heartbeat OK\r\n"
        b"Forward, Speed: 150\r\n"
        b"Backward, Speed: 80\r\n"
        b"Motor Stopped\r\n"
        b"Motor Stopped (watchdog timeout)\r\n"
        b"Servo1: 45\r\n"
        b"Mode: RC\r\n"
        b"Mode: Computer\r\n"
        b"Ignored (RC mode)\r\n"
        b"Unknown command: XYZ\r\n"
    )
    ev = _events(data)
    kinds = [type(e).__name__ for e in ev]
    assert kinds == [
        "BootBanner",
        "HeartbeatOk",
        "CommandAck",
        "CommandAck",
        "CommandAck",
        "WatchdogStop",
        "CommandAck",
        "ModeReport",
        "ModeReport",
        "ModeReport",
        "UnknownLine",
    ]
    assert (ev[2].op, ev[2].value) == ("F", 150)
    assert (ev[3].op, ev[3].value) == ("B", 80)
    assert (ev[4].op, ev[4].value) == ("STOP", 0)
    assert (ev[6].op, ev[6].value) == ("SERVO1", 45)
    assert [e.mode for e in ev[7:10]] == ["rc", "computer", "rc"]
    assert ev[9].ignored and not ev[7].ignored
    assert ev[0].text == "Arduino Motor Controller Ready"
    assert all(e.recv == 12.5 for e in ev)


def test_line_endings_and_blank_lines() -> None:
    ev = _events(b"\n\r\n  Heartbeat OK  \n\n\rHeartbeat OK\r\r\n")
    assert [type(e).__name__ for e in ev] == ["HeartbeatOk", "HeartbeatOk"]


def test_junk_lines_become_unknown_and_are_counted() -> None:
    p = a.ReplyParser()
    ev = p.feed(b"\xff\xfe\x00garbage\x07\nHeartbeat OK\n~~~\n", 1.0)
    assert [type(e).__name__ for e in ev] == ["UnknownLine", "HeartbeatOk", "UnknownLine"]
    c = p.counters()
    assert c["rx_junk"] == 1 and c["rx_unknown"] == 2 and c["rx_lines"] == 3


def test_overlong_line_is_dropped_whole_and_parsing_resumes() -> None:
    p = a.ReplyParser(max_line=32)
    ev = p.feed(b"Heartbeat OK\n" + b"x" * 100, 1.0)
    ev += p.feed(b"y" * 100 + b"Heartbeat OK\n", 2.0)  # still the same overlong line up to this newline
    ev += p.feed(b"Forward, Speed: 9\n", 3.0)
    assert [type(e).__name__ for e in ev] == ["HeartbeatOk", "CommandAck"]
    assert p.counters()["rx_overlong"] == 1
    # A line exactly at the cap is accepted; one byte more is not.
    p2 = a.ReplyParser(max_line=16)
    ev2 = p2.feed(b"Forward, Speed:1\n" + b"Forward, Speed: 1\n", 0.0)
    assert len(ev2) == 1 and p2.counters()["rx_overlong"] == 1


def test_buffer_stays_bounded_on_a_flood_without_newlines() -> None:
    p = a.ReplyParser(max_line=64)
    for _ in range(2000):
        p.feed(b"z" * 997, 0.0)
        assert len(p._buf) <= 64
    assert [type(e).__name__ for e in p.feed(b"\nHeartbeat OK\n", 0.0)] == ["HeartbeatOk"]


@settings(max_examples=200)
@given(data=st.binary(max_size=600), cuts=st.lists(st.integers(0, 600), max_size=20))
def test_any_bytes_any_chunking_same_events(data: bytes, cuts: list) -> None:
    whole = a.ReplyParser(max_line=40)
    got_whole = whole.feed(data, 0.0)
    chunked = a.ReplyParser(max_line=40)
    prev = 0
    got_chunked = []
    for c in sorted(set(min(c, len(data)) for c in cuts)) + [len(data)]:
        got_chunked += chunked.feed(data[prev:c], 0.0)
        prev = c
    assert got_whole == got_chunked
    assert whole.counters() == chunked.counters()
    assert len(chunked._buf) <= 40


@given(
    lines=st.lists(
        st.sampled_from([b"Heartbeat OK", b"Forward, Speed: 150", b"Motor Stopped (watchdog timeout)", b"Motor Stopped"]),
        max_size=30,
    ),
    junk=st.lists(st.binary(max_size=40).map(lambda b: bytes(c for c in b if c not in b"\n" and not 65 <= (c | 32) <= 122)), max_size=30),
)
def test_valid_replies_are_all_found_between_junk(lines: list, junk: list) -> None:
    """Junk without letters cannot look like a reply, so exactly the real replies come out."""
    data = b"".join((junk[i] if i < len(junk) else b"") + b"\n" + ln + b"\r\n" for i, ln in enumerate(lines))
    ev = _events(data)
    assert [e.text for e in ev if not isinstance(e, a.UnknownLine)] == [ln.decode() for ln in lines]


def test_decode_stream_flushes_a_final_line_without_newline() -> None:
    ev, counters = a.decode_stream(b"Heartbeat OK\r\nMotor Stopped")
    assert [type(e).__name__ for e in ev] == ["HeartbeatOk", "CommandAck"]
    assert counters["rx_lines"] == 2


def test_scout_decode_arduino(tmp_path: Path) -> None:
    f = tmp_path / "replies.bin"
    f.write_bytes(b"Arduino Motor Controller Ready\r\nHeartbeat OK\r\n\xff\xff\r\n" + b"q" * 500 + b"\nForward, Speed: 7\r\n")
    r = subprocess.run(
        [sys.executable, "-m", "runtime.cli", "decode", "arduino", str(f)], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    objs = [json.loads(line) for line in r.stdout.splitlines()]
    assert [o["event"] for o in objs] == ["BootBanner", "HeartbeatOk", "UnknownLine", "CommandAck"]
    assert objs[3]["op"] == "F" and objs[3]["value"] == 7
    assert "overlong (dropped): 1" in r.stderr and "junk: 1" in r.stderr
    h = tmp_path / "host.bin"
    h.write_bytes(b"STOP\nF150\nHEARTBEAT\nF999\n")
    r = subprocess.run(
        [sys.executable, "-m", "runtime.cli", "decode", "arduino", str(h), "--direction", "host"],
        capture_output=True, text=True, timeout=60,
    )
    assert r.returncode == 0, r.stderr
    objs = [json.loads(line) for line in r.stdout.splitlines()]
    assert objs[:3] == [{"op": "STOP", "value": 0}, {"op": "F", "value": 150}, {"op": "HEARTBEAT", "value": 0}]
    assert objs[3] == {"malformed": "F999"}
    assert "3 well-formed, 1 malformed" in r.stderr
