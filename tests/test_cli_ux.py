"""The command line's rough edges (issue 14): config variables, numeric ranges, data defaults, the
benchmark report, status and config hints, help texts, replay help and progress, summary fields."""

from __future__ import annotations

import argparse
import io
import json
import os
import re
import subprocess
import sys
import types
from pathlib import Path
from typing import Any, Dict, Iterator, List, Tuple

import pytest

from tests.conftest import REPO

from runtime import config
from runtime.cli import build_parser, main as cli
from runtime.commands import common


def _parsers() -> Iterator[Tuple[str, argparse.ArgumentParser]]:
    def walk(p: argparse.ArgumentParser, path: str) -> Iterator[Tuple[str, argparse.ArgumentParser]]:
        yield path, p
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sp in a.choices.items():
                    yield from walk(sp, f"{path} {name}")

    seen = set()
    for path, p in walk(build_parser(), "scout"):
        if id(p) not in seen:
            seen.add(id(p))
            yield path, p


# -- 3: $VAR expansion once, at load ----------------------------------------------------------------------


def test_unset_variable_is_a_config_error_naming_the_key(monkeypatch, capsys):
    monkeypatch.delenv("SCOUT_RUN_DIR", raising=False)
    with pytest.raises(config.ConfigError) as e:
        config.load(REPO / "config" / "sim.toml")
    assert "control.socket: environment variable SCOUT_RUN_DIR is not set" in e.value.problems
    assert "mapping.maps_dir: environment variable SCOUT_RUN_DIR is not set" in e.value.problems
    assert cli(["check-config", str(REPO / "config" / "sim.toml")]) == 1
    assert "SCOUT_RUN_DIR is not set" in capsys.readouterr().err


def test_variables_are_expanded_in_every_string(tmp_path, monkeypatch):
    monkeypatch.setenv("SCOUT_RUN_DIR", str(tmp_path))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    p = tmp_path / "c.toml"
    p.write_text('[control]\nsocket = "${SCOUT_RUN_DIR}/a.sock"\n[mapping]\nmaps_dir = "~/maps$$x"\n'
                 '[sim]\nworld = "$SCOUT_RUN_DIR/w.toml"\n')
    cfg = config.load(p)
    assert cfg.control.socket == f"{tmp_path}/a.sock"
    assert cfg.mapping.maps_dir == f"{tmp_path}/home/maps$x"
    assert cfg.sim.world == f"{tmp_path}/w.toml"
    data = {"devices": {"imu": {"port": "$NOPE_X/tty"}}, "list": ["${NOPE_Y}"]}
    assert config.expand_env(data, env={}) == ["devices.imu.port: environment variable NOPE_X is not set",
                                               "list[0]: environment variable NOPE_Y is not set"]


def test_no_use_site_expands_paths_any_more():
    hits = subprocess.run(["grep", "-rln", "expandvars", "runtime", "drivers", "algos"], cwd=REPO,
                          capture_output=True, text=True).stdout.split()
    assert hits == [], hits


# -- 4: numeric arguments are range-checked ----------------------------------------------------------------


def test_every_numeric_option_is_range_checked():
    loose = []
    for path, p in _parsers():
        for a in p._actions:
            if a.type in (int, float) and not a.choices:
                loose.append(f"{path} {'/'.join(a.option_strings) or a.dest}")
    assert loose == [], loose


@pytest.mark.parametrize("argv, message", [
    (["demo", "--duration", "-5"], "argument --duration: must be a number > 0, got '-5'"),
    (["demo", "--duration", "nan"], "expected a finite number"),
    (["demo", "--seed", "-1"], "must be an integer >= 0"),
    (["map", "status", "--timeout", "0"], "must be a number > 0"),
    (["drive", "forward", "300"], "must be an integer 0..255"),
    (["bench", "bus", "--messages", "0"], "must be an integer >= 1"),
    (["decode", "lakibeam", "x", "--port", "70000"], "must be an integer 1..65535"),
])
def test_out_of_range_numbers_are_refused(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        cli(argv)
    assert e.value.code == 2
    assert message in capsys.readouterr().err


# -- 5: defaults that point at the checkout's data ---------------------------------------------------------


def test_shared_data_resolves_from_the_working_directory(tmp_path, monkeypatch):
    from runtime.bench import _common

    (tmp_path / "shared" / "data" / "carmen").mkdir(parents=True)
    log = tmp_path / "shared" / "data" / "carmen" / "aces.clf.bz2"
    log.write_bytes(b"")
    (tmp_path / "work").mkdir()
    monkeypatch.chdir(tmp_path / "work")
    monkeypatch.delenv("SCOUT_DATA", raising=False)
    monkeypatch.setattr(_common, "REPO", tmp_path / "site-packages")  # as after `pip install .`
    assert _common.shared_data("carmen/aces.clf.bz2", "LOG") == log
    monkeypatch.setenv("SCOUT_DATA", str(tmp_path / "nowhere"))
    with pytest.raises(FileNotFoundError, match=r"pass LOG or set SCOUT_DATA=DIR"):
        _common.shared_data("carmen/aces.clf.bz2", "LOG")
    with pytest.raises(FileNotFoundError, match=r"pass --config PATH"):
        _common.source_file("config/handheld.toml", "--config PATH")


def test_bench_match_without_data_says_what_to_pass(monkeypatch, capsys):
    monkeypatch.setenv("SCOUT_DATA", "/nonexistent-scout-data")
    assert cli(["bench", "match", "--limit", "2"]) == 1
    out = capsys.readouterr().out
    assert "pass LOG" in out and "site-packages" not in out and "=> ERROR" in out


# -- 6: benchmarks: one result shape, tables, verdicts, --strict, --list -----------------------------------


def _fake(name: str, value: float, explicit: bool = False) -> types.ModuleType:
    from runtime.bench._common import check

    m = types.ModuleType(f"fake_{name}")
    m.NAME, m.BUDGET, m.EXPLICIT_ONLY = name, f"{name} <= 10 ms", explicit
    m.run = lambda args: {"ms": value}
    m.checks = lambda fig: [check("time per thing", fig["ms"], "ms", limit=10.0), check("things", 3)]
    return m


@pytest.fixture
def fake_benches(monkeypatch):
    from runtime import registry

    benches = {"fast": _fake("fast", 2.5), "slow": _fake("slow", 12.0), "long": _fake("long", 1.0, explicit=True)}
    monkeypatch.setattr(registry, "bench_modules", lambda: benches)
    return benches


def test_bench_prints_a_table_with_verdicts_and_strict_fails(fake_benches, capsys):
    assert cli(["bench"]) == 0  # a missed budget is reported, not an error...
    cap = capsys.readouterr()
    assert "running 2 of 3: fast, slow (by name only: long" in cap.err
    assert not cap.out.lstrip().startswith("{")
    assert re.search(r"time per thing\s+2\.5 ms\s+<= 10 ms\s+PASS", cap.out)
    assert re.search(r"time per thing\s+12 ms\s+<= 10 ms\s+FAIL", cap.out)
    assert re.search(r"things\s+3\s+-\s+INFO", cap.out)
    assert "== 2 benchmarks: 1 PASS, 1 FAIL" in cap.out
    assert cli(["bench", "--strict"]) == 1  # ... unless --strict
    assert cli(["bench", "fast", "--strict"]) == 0
    assert cli(["bench", "--strict", "slow"]) == 1  # a flag before NAME is kept
    capsys.readouterr()
    assert cli(["bench", "slow", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["slow"]["verdict"] == "FAIL" and doc["slow"]["figures"] == {"ms": 12.0}
    assert doc["slow"]["checks"][0] == {"figure": "time per thing", "value": 12.0, "unit": "ms",
                                        "budget": "<= 10 ms", "verdict": "FAIL"}


def test_bench_list_names_them_and_the_defaults(fake_benches, capsys):
    assert cli(["bench", "--list"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"^fast\s+default\s+fast <= 10 ms$", out, re.M)
    assert re.search(r"^long\s+by name\s+long <= 10 ms$", out, re.M)


def test_verdict_rules():
    from runtime.bench._common import check, overall, run_bench

    assert check("x", None, limit=1.0)["verdict"] == "N/A"
    assert check("x", float("nan"), limit=1.0)["verdict"] == "N/A"
    assert check("x", 5, limit=1.0, higher_is_better=True)["verdict"] == "PASS"
    assert check("x", "1 -> 2", budget="<= 1.5", ok=False)["verdict"] == "FAIL"
    assert overall([check("a", 1), check("b", 2, limit=3)]) == "PASS"
    assert overall([check("a", 1)]) == "INFO"
    assert overall([check("a", None, limit=3), check("b", 2, limit=3)]) == "N/A"
    broken = types.ModuleType("broken")
    broken.NAME, broken.BUDGET = "broken", ""
    broken.run = lambda args: 1 / 0
    assert run_bench(broken, None)["verdict"] == "ERROR"


def test_every_benchmark_reports_checks():
    from runtime import registry

    missing = [n for n, m in registry.bench_modules().items() if not callable(getattr(m, "checks", None))]
    assert missing == []


def test_real_fast_bench_through_the_cli(capsys):
    assert cli(["bench", "bus", "--messages", "200", "--repeat", "1"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("== bus: ") and "us/msg" in out and "=> INFO" in out


def test_bench_help_cites_only_files_in_the_repository(capsys):
    with pytest.raises(SystemExit):
        cli(["bench", "--help"])
    out = capsys.readouterr().out
    assert "BRIEF" not in out
    for doc in re.findall(r"\b[\w/]+\.md\b", out):
        assert (REPO / doc).is_file(), doc


# -- 7: config hints; scout status for people --------------------------------------------------------------


def test_missing_default_config_says_how_to_pick_one(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("SCOUT_CONFIG", str(tmp_path / "none.toml"))
    for argv in (["status"], ["map", "start"], ["run"]):
        with pytest.raises(SystemExit) as e:
            cli(argv)
        assert e.value.code == 1
        err = capsys.readouterr().err
        assert "cannot read config file" in err and "--config PATH" in err and "$SCOUT_CONFIG" in err, err


def _status() -> Dict[str, Any]:
    return {
        "version": "0.1.0", "profile": "sim", "pid": 7, "loop": "uvloop", "uptime_s": 12.3, "state": "running",
        "healthy": False, "unhealthy": ["lidar stale"], "summary": "sim | ...",
        "loop_stall_ms": {"p50": 0.33, "p99": 8.25, "max": 24.9, "n": 241}, "rss_mb": 95.2, "peak_rss_mb": 95.0,
        "devices": {"imu": {"device_type": "wt61c-emulator", "state": "connected", "rate_hz": 99.87, "detail": "tty",
                            "counters": {f"c{i}": i for i in range(40)}}},
        "tasks": {"imu": {"state": "running", "restarts": 0}, "odometry": {"state": "backoff", "restarts": 2,
                                                                         "last_error": "ValueError: x"}},
        "bus": {f"t{i}": {"subscribers": {}} for i in range(30)},
        "mapping": {"state": "mapping", "session": "S1", "folder": "/m/S1", "scans_integrated": 32,
                    "map_size_m": [12.55, 23.1]},
    }


def test_status_is_a_short_human_block_by_default():
    from runtime.commands.status import format_status

    text = format_status(_status())
    lines = text.splitlines()
    assert len(lines) < 15 and not text.lstrip().startswith("{")
    assert "UNHEALTHY: lidar stale" in lines[0]
    assert re.search(r"imu\s+wt61c-emulator\s+connected\s+99\.9 Hz", text)
    assert "tasks: 1 of 2 running, 2 restart(s)" in text and "odometry: backoff, 2 restart(s): ValueError: x" in text
    assert "loop stall: p50 0.3 ms, p99 8.2 ms" in text and "rss 95.2 MB" in text
    assert "mapping: mapping; session S1, 32 scans" in text


def test_status_json_flag(monkeypatch, capsys):
    from runtime.commands import status

    monkeypatch.setattr(status, "call", lambda args, cmd: _status())
    assert cli(["status", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["profile"] == "sim"
    assert cli(["status"]) == 0
    assert capsys.readouterr().out.startswith("scout 0.1.0: profile sim")


# -- 8: help texts -------------------------------------------------------------------------------------------


def test_help_has_no_restructuredtext_markup():
    bad = {}
    for path, p in _parsers():
        text = p.format_help()
        found = [m for m in (":class:", ":func:", ":meth:", ":mod:", "``") if m in text]
        if found:
            bad[path] = found
    assert bad == {}


def test_every_option_and_subcommand_has_help():
    missing = []
    for path, p in _parsers():
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                missing += [f"{path} {c.dest}" for c in a._choices_actions if not c.help]
            elif not a.help:
                missing.append(f"{path} {'/'.join(a.option_strings) or a.dest}")
    assert missing == [], missing


def test_plain_converts_roles_and_literals():
    assert common.plain("fed from :class:`~runtime.sim.scenario.Scenario`; ``--relations FILE``") == \
        "fed from Scenario; --relations FILE"
    assert common.plain(":func:`runtime.x.y`") == "runtime.x.y"


def test_readme_command_table_lists_every_command():
    readme = (REPO / "README.md").read_text()
    table = readme[readme.index("## Command line"):readme.index("## Layout")]
    for name in ("run", "demo", "replay", "decode", "record", "eval", "map", "status", "check-config", "bench",
                 "drive", "imu"):
        assert f"`scout {name}" in table, name
    assert "toggle\\|discard" in table


# -- 9: replay help, formats, progress ---------------------------------------------------------------------


def test_replay_help_names_every_input(capsys):
    with pytest.raises(SystemExit):
        cli(["replay", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "INPUT: a CARMEN log" not in out
    assert "Scout recording" in out and "pcap" in out and "CARMEN" in out
    assert re.search(r"--format \{auto,scoutrec,pcap,carmen,rosbag\}", out)


def test_replay_format_names_a_kind_the_file_is_not(tmp_path, capsys):
    log = tmp_path / "x.clf"
    log.write_text("FLASER 0\n")
    assert cli(["replay", str(log), "--format", "scoutrec", "--out", str(tmp_path / "o")]) == 2
    assert "not a scoutrec file" in capsys.readouterr().err


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_progress_is_smooth_across_compressed_block_jumps():
    p = common.Progress("off", "x")
    # the read position of a .bz2 log: jumps by a block while records are consumed steadily
    read = [0.228] * 100 + [0.471] * 100 + [0.698] * 100 + [0.93] * 100
    shown = [p.fraction(r, n) for n, r in enumerate(read, 1)]
    assert shown[:100] == [None] * 100  # no rate before the first block is consumed: counts only
    known = shown[100:]
    steps = [b - a for a, b in zip(known, known[1:])]
    assert min(steps) >= 0.0  # never backwards
    assert max(steps) < 0.05  # no jump of a whole block (it was 22.8 % -> 47.1 % -> 69.8 %)
    assert all(s <= r for s, r in zip(known, read[100:]))  # never ahead of what was read
    assert known[0] == pytest.approx(0.228) and known[-1] > 0.85


def test_progress_lines_without_a_terminal(monkeypatch):
    clock = _Clock()
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    p = common.Progress("lines", "scout replay", period=5.0, clock=clock, smooth=False)
    for k in range(1, 101):
        clock.t = k * 0.5
        p.update(k / 100, k, f"{k} scans")
    lines = err.getvalue().splitlines()
    assert 9 <= len(lines) <= 11  # one every 5 s over 50 s, not one per update, not none
    assert lines[0] == "scout replay: 1.0%, 1 scans, ETA 0:50"  # the first at once
    assert re.fullmatch(r"scout replay: 11\.0%, 11 scans, ETA 0:4[45]", lines[1]), lines[1]
    assert common.Progress.for_stream("auto", "x", stream=io.StringIO()).mode == "lines"


# -- 14: summaries say only what has content -----------------------------------------------------------------


def test_replay_summary_omits_empty_fields():
    from runtime.commands.replay import summary_line

    assert summary_line({"records": 5, "skipped": {}, "counters": {}}) == "5 records replayed"
    assert summary_line({"records": 5, "skipped": {"gps": 2}, "counters": {"udp": 9}}) == \
        "5 records replayed; skipped (no such device in the config): gps 2; udp 9"


def test_demo_summary_explains_drive_lines():
    from runtime.commands.demo import format_summary

    text = format_summary({"profile": "rover", "drive": {
        "commands_published": 2649, "stop_commands": 30, "motor_lines_received": 402, "motor_stop_lines": 12,
        "motor_command_lines": 40, "motor_heartbeat_lines": 362, "heartbeat_period_s": 0.25,
        "motor_stopped_s": 3.0, "watchdog_stops": 0}})
    assert ("drive: 2649 decisions published (30 STOP; one per obstacle state and decision tick), 402 lines "
            "sent to the Arduino: 40 changed commands (12 STOP) + 362 heartbeats") in text
