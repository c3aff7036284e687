"""Sans-IO parts of the button: input_event decoding, press classification with injected times,
feedback patterns."""

from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.button import EV_KEY, EV_SYN, InputEventDecoder, key_levels, native_event_size, parse_sysfs_value
from drivers.codec import Codec
from runtime.devices.button.press import Feedback, PressClassifier

REC64 = struct.Struct("=qqHHi")
REC32 = struct.Struct("=iiHHi")


def key(rec, sec, usec, code, value):
    return rec.pack(sec, usec, EV_KEY, code, value) + rec.pack(sec, usec, EV_SYN, 0, 0)


def test_native_size_on_this_machine():
    assert native_event_size() == struct.calcsize("@ll") + 8
    assert native_event_size() in (16, 24)


@pytest.mark.parametrize("rec, size", [(REC64, 24), (REC32, 16)])
def test_decode_press_release_and_filters(rec, size):
    assert rec.size == size
    data = (
        key(rec, 100, 250000, 256, 1)
        + key(rec, 100, 300000, 256, 2)  # autorepeat: ignored
        + key(rec, 100, 400000, 30, 1)  # another key: ignored
        + key(rec, 101, 500000, 256, 0)
    )
    dec = InputEventDecoder(size)
    assert key_levels(dec.feed(data, 0.0), 256) == [(100.25, True), (101.5, False)]
    assert dec.events == 8


def test_records_split_across_reads_are_kept():
    data = key(REC64, 5, 0, 256, 1) + key(REC64, 6, 0, 256, 0)
    dec = InputEventDecoder(24)
    out = []
    for i in range(0, len(data), 7):
        out += key_levels(dec.feed(data[i : i + 7], 0.0), 256)
    assert out == [(5.0, True), (6.0, False)]
    assert dec.pending == 0


def test_a_fake_device_file(tmp_path):
    """Records as the kernel writes them, read back from a file in odd-sized chunks."""
    p = tmp_path / "event0"
    p.write_bytes(b"".join(key(REC64, 1000 + k, 0, 256, k % 2 == 0) for k in range(6)))
    dec = InputEventDecoder(0)
    got = []
    with open(p, "rb") as f:
        while True:
            chunk = f.read(50)
            if not chunk:
                break
            got += key_levels(dec.feed(chunk, 0.0), 256)
    assert got == [(1000.0 + k, k % 2 == 0) for k in range(6)]


def test_bad_record_size():
    with pytest.raises(ValueError):
        InputEventDecoder(20)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=400), st.lists(st.integers(1, 60), max_size=20))
def test_decoder_never_crashes_and_keeps_framing(data, cuts):
    dec = InputEventDecoder(24)
    n, pos = 0, 0
    for c in cuts + [len(data)]:
        n += len(dec.feed(data[pos : pos + c], 0.0))
        pos += c
    n += len(dec.feed(data[pos:], 0.0))
    assert n == len(data) // 24 and dec.pending == len(data) % 24


def test_sysfs_values():
    assert parse_sysfs_value(b"1\n") is True and parse_sysfs_value(b"0\n") is False
    assert parse_sysfs_value(b"") is None and parse_sysfs_value(b"x") is None


# -- press classification -------------------------------------------------------------------------


def run(c: PressClassifier, edges, until):
    """Feed (t, level) edges, polling at every deadline in between; returns [(t, event)]."""
    out = []
    for t, lvl in edges:
        while c.deadline() is not None and c.deadline() <= t:
            d = c.deadline()
            out += [(round(d, 4), e) for e in c.poll(d)]
        out += [(t, e) for e in c.update(lvl, t)]
    while c.deadline() is not None and c.deadline() <= until:
        d = c.deadline()
        out += [(round(d, 4), e) for e in c.poll(d)]
    out += [(until, e) for e in c.poll(until)]
    return out


def test_short_press_is_debounced_and_dated_from_its_first_edge():
    c = PressClassifier(debounce=0.03, long_press=3.0)
    # contact bounce: 4 edges within 12 ms, then held 0.5 s, bounce on release too
    edges = [(1.000, True), (1.004, False), (1.008, True), (1.012, False), (1.014, True),
             (1.514, False), (1.518, True), (1.520, False)]
    ev = run(c, edges, 2.0)
    assert [e for _, e in ev] == ["press", "short", "release"]
    assert ev[0][0] == pytest.approx(1.044)  # accepted once stable for 30 ms after the last bounce
    assert c.pressed_at == 1.014
    assert c.bounces == 3  # edges that reversed a change before it was accepted


def test_long_press_fires_while_held_and_suppresses_short():
    c = PressClassifier(debounce=0.02, long_press=3.0)
    ev = run(c, [(0.0, True), (4.0, False)], 5.0)
    assert ev == [(0.02, "press"), (3.0, "long"), (4.02, "release")]


def test_a_glitch_shorter_than_debounce_is_ignored():
    c = PressClassifier(debounce=0.03, long_press=1.0)
    assert run(c, [(0.0, True), (0.02, False)], 1.0) == []
    assert not c.pressed


def test_sampled_levels():
    c = PressClassifier(debounce=0.03, long_press=0.5)
    ev = []
    t = 0.0
    for k in range(100):  # 10 ms polling, pressed from 0.10 to 0.30 s
        t = k * 0.01
        ev += [(round(t, 2), e) for e in c.update(0.1 <= t < 0.3, t)]
    assert ev == [(0.13, "press"), (0.33, "short"), (0.33, "release")]


def test_deadlines():
    c = PressClassifier(debounce=0.05, long_press=2.0)
    assert c.deadline() is None
    c.update(True, 10.0)
    assert c.deadline() == pytest.approx(10.05)
    c.poll(10.05)
    assert c.deadline() == pytest.approx(12.0)
    c.poll(12.0)
    assert c.deadline() is None  # long fired, waiting for the release
    with pytest.raises(ValueError):
        PressClassifier(debounce=1.0, long_press=0.5)


def test_time_going_backwards_does_not_break_it():
    c = PressClassifier(debounce=0.03, long_press=3.0)
    c.update(True, 5.0)
    assert c.update(True, 4.0) == []  # treated as 5.0
    assert c.poll(5.04) == ["press"]


# -- feedback --------------------------------------------------------------------------------------


def test_led_follows_state_and_events():
    f = Feedback()
    assert not f.led(0.0)
    f.set_state("mapping")
    assert f.led(1.0) and f.led(1.7)
    f.set_state("saving")
    assert [f.led(t) for t in (0.0, 0.13, 0.26, 0.39)] == [True, False, True, False]  # 4 Hz
    f.set_state("idle")
    f.on_event("saved", 10.0)
    assert [f.led(10.0 + t) for t in (0.05, 0.15, 0.25, 0.35, 0.45, 0.55)] == [True, False, True, False, True, False]
    assert not f.led(11.0)  # pattern over, idle
    f.on_event("error", 20.0)
    assert f.led(20.01) and not f.led(20.06) and f.led(20.11)
    assert not f.led(22.5)


def test_buzzer_patterns():
    f = Feedback()
    assert not f.buzzer(0.0)
    f.on_event("started", 1.0)
    assert f.buzzer(1.05) and not f.buzzer(1.2)
    f.on_event("saved", 2.0)
    assert [f.buzzer(2.0 + t) for t in (0.04, 0.12, 0.2, 0.3)] == [True, False, True, False]
    f.on_event("error", 3.0)
    assert f.buzzer(3.9) and not f.buzzer(4.1)
    f.on_event("long", 5.0)
    assert f.buzzer(5.01) and not f.buzzer(5.05)
    assert not f.busy(6.0)


def test_input_event_decoder_is_a_codec():
    dec = InputEventDecoder(24)
    assert isinstance(dec, Codec)
    assert dec.counters() == {"events": 0, "pending_bytes": 0}
