"""The C yardstick (runtime/bench/yardstick.py): harness lookup, seed parameters, output parsing and
units, tested with a stand-in harness script that prints what csm_bench prints (the real one needs
a C build: ../shared/anchors/csm/build.sh)."""

from __future__ import annotations

import argparse
import os
import stat
from pathlib import Path

import pytest

from runtime.bench import _common, yardstick

FAKE_OUTPUT = """ms/match: median=0.2532 mean=0.2650 n=22119
cpu_ms/match: median=0.2500 mean=0.2629 (CLOCK_THREAD_CPUTIME_ID, excludes time preempted)
valid=7373 pairs=7373 repeats=3
per-repeat medians: 0.2599 0.2468 0.2556
"""


def fake_harness(tmp_path: Path, exit_code: int = 0, text: str = FAKE_OUTPUT) -> Path:
    h = tmp_path / "csm_bench"
    args_file = tmp_path / "args.txt"
    h.write_text(f"#!/bin/sh\necho \"$@\" > {args_file}\ncat <<'EOT'\n{text}EOT\nexit {exit_code}\n")
    h.chmod(h.stat().st_mode | stat.S_IXUSR)
    return h


@pytest.fixture
def anchors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    d = tmp_path / "anchors" / "csm"
    d.mkdir(parents=True)
    (d / "seed_params.config").write_text("# comment\nmax_iterations 10\n\nsigma 0.01  # inline\nbad line here\n")
    monkeypatch.setenv("SCOUT_ANCHORS", str(d.parent))
    return d


def test_seed_parameters_become_arguments(anchors: Path) -> None:
    assert yardstick.seed_args(yardstick.anchor_dir()) == ["-max_iterations", "10", "-sigma", "0.01"]


def test_harness_lookup_order(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    monkeypatch.setenv("TMPDIR", str(empty))
    monkeypatch.delenv("SCOUT_CSM", raising=False)
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", None)
    assert yardstick.find_harness() is None
    h = fake_harness(tmp_path)
    monkeypatch.setenv("SCOUT_CSM", str(h))
    assert yardstick.find_harness() == h
    with pytest.raises(FileNotFoundError, match="build.sh"):
        yardstick.find_harness(str(tmp_path / "missing"))


def test_measure_parses_the_harness_output(tmp_path: Path, anchors: Path) -> None:
    log = tmp_path / "x.clf"
    log.write_text("FLASER 0\n")
    out = yardstick.measure(fake_harness(tmp_path), log, repeat=2, max_scans=11)
    assert out["cpu_ms_per_match"] == 0.25 and out["per_repeat_ms"] == [0.2599, 0.2468, 0.2556]
    assert out["valid_pairs"] == 7373
    argv = (tmp_path / "args.txt").read_text().split()
    assert argv[:2] == ["-repeat", "2"] and "-max_iterations" in argv and argv[-2:] == ["-max_scans", "11"]


def test_a_failing_harness_is_an_error_not_a_figure(tmp_path: Path, anchors: Path) -> None:
    log = tmp_path / "x.clf"
    log.write_text("")
    with pytest.raises(RuntimeError, match="exit 3"):
        yardstick.measure(fake_harness(tmp_path, exit_code=3), log)
    with pytest.raises(RuntimeError):
        yardstick.measure(fake_harness(tmp_path, text="garbage\n"), log)


def test_units_and_the_bench_table(tmp_path: Path) -> None:
    ys = {"unit_ms": 0.25, "speed_vs_reference": 0.88}
    assert yardstick.in_units(4.5, ys) == 18.0
    assert yardstick.in_units(4.5, None) is None and yardstick.in_units(None, ys) is None

    class Mod:
        NAME = "fake"
        BUDGET = "x"

        @staticmethod
        def run(args):
            return {"ms": 2.0}

        @staticmethod
        def checks(fig):
            assert fig["yardstick"] is ys  # checks may budget in units
            return [_common.check("per scan", fig["ms"], "ms", limit=5.0)]

    env = _common.run_bench(Mod, argparse.Namespace(yardstick=ys))
    assert env["yardstick"] is ys and env["verdict"] == _common.PASS
    text = _common.format_result(env)
    assert "1 unit = CSM 0.25 ms/match" in text and "per scan 8" in text
