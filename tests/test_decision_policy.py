"""Decision policy table, ramping, failsafe precedence and manual modes (algos.decision)."""

from __future__ import annotations

import math

import pytest

from algos.decision import STOP, Action, DriveDecision, Policy, parse_action
from tests import product_params as pp


def settle(d: DriveDecision, level: str, seconds: float = 2.0, dt: float = 0.05) -> Action:
    out = STOP
    for _ in range(int(round(seconds / dt))):
        out = d.update(level, [], dt).command
    return out


@pytest.mark.parametrize(
    "level, expected",
    [("CRITICAL", "STOP"), ("MODERATE", "F80"), ("FRIENDLY", "F150"), ("CLEAR", "F150")],
)
def test_default_table(level: str, expected: str) -> None:
    assert str(settle(pp.decision(), level)) == expected


def test_table_is_configurable_but_critical_must_stop() -> None:
    p = Policy.from_strings({"CRITICAL": "STOP", "MODERATE": "F60", "FRIENDLY": "F100", "CLEAR": "F200"})
    d = pp.decision(policy=p)
    assert str(settle(d, "MODERATE")) == "F60"
    assert str(settle(d, "CLEAR")) == "F200"
    with pytest.raises(ValueError):
        Policy.from_strings({"CRITICAL": "F10", "MODERATE": "F60", "FRIENDLY": "F100", "CLEAR": "F200"})
    with pytest.raises(ValueError):
        Policy((("CRITICAL", STOP),))


def test_parse_action() -> None:
    assert parse_action("STOP") == STOP
    assert parse_action("f80") == Action("forward", 80)
    assert parse_action("B255") == Action("backward", 255)
    assert parse_action("F0") == STOP
    for bad in ("F256", "X1", "F-1", "", "FORWARD"):
        with pytest.raises(ValueError):
            parse_action(bad)


def test_ramp_limits_acceleration() -> None:
    d = pp.decision(ramp=pp.ramp(accel=300.0))
    speeds = [d.update("CLEAR", [], 0.05).command.speed for _ in range(12)]
    assert speeds[:10] == [15, 30, 45, 60, 75, 90, 105, 120, 135, 150]
    assert speeds[10:] == [150, 150]
    # Each step rises by at most accel * dt.
    assert all(b - a <= 15 for a, b in zip(speeds, speeds[1:]))


def test_stop_is_never_ramped() -> None:
    d = pp.decision(ramp=pp.ramp(accel=300.0, decel=50.0))
    settle(d, "CLEAR")
    assert d.update("CRITICAL", [], 0.05).command == STOP
    assert d.ramp.value == 0.0
    settle(d, "CLEAR")
    assert d.update("CLEAR", ["perception stale"], 0.05).command == STOP


def test_deceleration_limit_and_immediate_default() -> None:
    d = pp.decision(ramp=pp.ramp(accel=300.0))  # decel inf: at once
    settle(d, "CLEAR")
    assert d.update("MODERATE", [], 0.05).command == Action("forward", 80)
    d2 = pp.decision(ramp=pp.ramp(accel=300.0, decel=200.0))
    settle(d2, "CLEAR")
    seq = [d2.update("MODERATE", [], 0.05).command.speed for _ in range(8)]
    assert seq[:7] == [140, 130, 120, 110, 100, 90, 80] and seq[7] == 80


def test_reversal_passes_through_zero() -> None:
    r = pp.ramp(accel=1000.0, decel=400.0)
    r.value = 100.0
    vals = [r.step(-100.0, 0.05) for _ in range(12)]
    i0 = vals.index(0.0)
    assert all(v > 0 for v in vals[:i0]) and all(v <= 0 for v in vals[i0:])
    assert vals[-1] == -100.0


def test_failsafe_overrides_every_mode() -> None:
    for setup in (lambda d: None, lambda d: d.manual("forward", 200), lambda d: d.manual("backward", 100)):
        d = pp.decision()
        setup(d)
        settle(d, "CLEAR")
        out = d.update("CLEAR", ["loop stall 400 ms"], 0.05)
        assert out.command == STOP and "loop stall" in out.reason


def test_no_perception_is_stop() -> None:
    d = pp.decision()
    assert d.update(None, [], 0.05).command == STOP


def test_manual_modes() -> None:
    d = pp.decision()
    d.hold()
    assert settle(d, "CLEAR") == STOP and d.mode == "hold"
    d.resume()
    assert str(settle(d, "CLEAR")) == "F150"
    d.manual("forward", 200)
    assert str(settle(d, "CLEAR")) == "F150", "capped by the table for the level"
    d.manual("forward", 40)
    assert str(settle(d, "CLEAR")) == "F40"
    assert str(settle(d, "MODERATE")) == "F40"
    assert settle(d, "CRITICAL") == STOP, "manual forward still stops in CRITICAL"
    d.manual("backward", 100)
    assert d.direction() == "backward"
    assert str(settle(d, "MODERATE")) == "B80"
    assert str(settle(d, "CLEAR")) == "B100"
    assert settle(d, "CRITICAL") == STOP
    d.manual("forward", 0)
    assert settle(d, "CLEAR") == STOP
    d.resume()
    assert d.direction() == "forward"


def test_manual_speed_validation() -> None:
    d = pp.decision(max_manual_speed=120)
    for bad in (-1, 256, 1.5, True, "10"):
        with pytest.raises(ValueError):
            d.manual("forward", bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        d.manual("forward", 121)
    with pytest.raises(ValueError):
        d.manual("left", 10)
    d.manual("backward", 120)


def test_action_signed_round_trip() -> None:
    for a in (STOP, Action("forward", 1), Action("backward", 255)):
        assert Action.from_signed(a.signed) == a
    assert Action.from_signed(0.4) == STOP
    assert Action.from_signed(-1000) == Action("backward", 255)
    assert math.isinf(pp.ramp().decel)
