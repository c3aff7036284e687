"""Property tests of the Lakibeam1 codec: arbitrary damage never raises, never breaks the grid, and
every datagram is accounted for; duplication and chunking do not change what comes out."""

from __future__ import annotations

import math
from functools import lru_cache
from typing import List, Tuple

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as hst

from drivers import lakibeam as lk
from tests.lakibeam_stream import stream
from tests.test_lakibeam_codec import _accounted

Stream = List[Tuple[bytes, float]]


@lru_cache(maxsize=None)
def _base(res: float) -> Tuple[Tuple[bytes, float], ...]:
    return tuple(stream(25.0 if res == 0.25 else 30.0, res, packets=40))


def _check(a: lk.ScanAssembler, scans: list) -> None:
    st = a.counters()
    assert _accounted(st) == st["packets"]
    for s in scans:
        assert s.ranges.shape == (a.n,) and s.time_offsets.shape == (a.n,) and s.intensities.shape == (a.n,)
        assert s.angle_min == a.angle_min and s.angle_increment == a.angle_increment
        assert np.all(np.isnan(s.ranges) | (s.ranges > 0))  # NaN = not measured (REP-117), never <= 0
        assert np.isfinite(s.time_offsets).all() and math.isfinite(s.stamp)


@settings(max_examples=150, deadline=None)
@given(hst.lists(hst.binary(min_size=0, max_size=1300), max_size=20))
def test_random_datagrams_never_raise(datagrams: List[bytes]) -> None:
    a = lk.ScanAssembler()
    scans = []
    for i, d in enumerate(datagrams):
        scans += a.feed(d, float(i) * 0.005)
    scans += a.flush(1.0)
    _check(a, scans)
    assert a.counters()["packets"] == len(datagrams)


_ops = hst.tuples(
    hst.sampled_from(["flip", "truncate", "duplicate", "swap", "drop", "junk", "azimuth", "timestamp"]),
    hst.integers(0, 39),
    hst.integers(0, 1205),
    hst.integers(0, 255),
)


@settings(max_examples=200, deadline=None)
@given(hst.sampled_from([0.25, 0.1]), hst.lists(_ops, max_size=12))
def test_damaged_streams_never_raise_and_keep_the_grid(res: float, ops: list) -> None:
    pkts = [list(p) for p in _base(res)]
    for op, i, off, val in ops:
        i = min(i, len(pkts) - 1)
        if not pkts:
            break
        d = bytearray(pkts[i][0])
        if op == "flip":
            d[off % len(d)] ^= 1 + val % 255 if d else 0
            pkts[i][0] = bytes(d)
        elif op == "truncate":
            pkts[i][0] = bytes(d[: off % 1206])
        elif op == "duplicate":
            pkts.insert(i, list(pkts[i]))
        elif op == "swap" and i + 1 < len(pkts):
            pkts[i], pkts[i + 1] = pkts[i + 1], pkts[i]
        elif op == "drop":
            pkts.pop(i)
        elif op == "junk":
            pkts.insert(i, [bytes([val]) * (off + 1), pkts[i][1]])
        elif op == "azimuth":
            k = off % 12
            d[100 * k + 2 : 100 * k + 4] = int(val * 141).to_bytes(2, "little")
            pkts[i][0] = bytes(d)
        elif op == "timestamp":
            d[1200:1204] = (val << 24 | off).to_bytes(4, "little")
            pkts[i][0] = bytes(d)
    a = lk.ScanAssembler(lk.AssemblerParams(resolution=res, frequency=25.0 if res == 0.25 else 30.0))
    scans = []
    for d, r in pkts:
        scans += a.feed(d, r)
    scans += a.flush(pkts[-1][1] if pkts else 0.0)
    _check(a, scans)


@settings(max_examples=60, deadline=None)
@given(hst.sampled_from([0.25, 0.1]), hst.lists(hst.integers(0, 39), max_size=10))
def test_duplicated_datagrams_change_nothing(res: float, dups: List[int]) -> None:
    base = list(_base(res))
    ref_a = lk.ScanAssembler(lk.AssemblerParams(resolution=res))
    ref = [s for d, r in base for s in ref_a.feed(d, r)]
    dup: Stream = []
    for i, p in enumerate(base):
        dup.append(p)
        dup += [p] * dups.count(i)
    a = lk.ScanAssembler(lk.AssemblerParams(resolution=res))
    got = [s for d, r in dup for s in a.feed(d, r)]
    assert len(got) == len(ref) and a.counters()["duplicates"] == len(dups)
    for s, r in zip(got, ref):
        np.testing.assert_array_equal(s.ranges, r.ranges)
        assert s.stamp == r.stamp


@settings(max_examples=100, deadline=None)
@given(hst.lists(hst.integers(1, 3000), min_size=1, max_size=30), hst.binary(max_size=200))
def test_splitter_is_chunking_invariant(cuts: List[int], junk: bytes) -> None:
    pk = [d for d, _ in _base(0.25)[:5]]
    data = pk[0] + junk + pk[1] + pk[2] + junk[:7] + pk[3] + pk[4]
    whole = lk.PayloadSplitter()
    ref = whole.feed(data)
    sp = lk.PayloadSplitter()
    got: List[bytes] = []
    pos = 0
    for c in cuts:
        got += sp.feed(data[pos : pos + c])
        pos += c
    got += sp.feed(data[pos:])
    assert got == ref and sp.rejected_bytes == whole.rejected_bytes
    assert pk[0] in got and pk[4] in got
    assert sp.pending() < 1206
