"""scout bench match: its rows judge the time against CSM measured in the same run and the chained
trajectory's accuracy against CSM's published chained figures (issue 15)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from runtime.bench import match

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "carmen"


def test_rows_compare_time_and_chained_accuracy_with_csm() -> None:
    fig = {
        "log": "/x/mit-csail.clf.bz2", "beams": 361, "median_ms": 0.7, "csm_ms": 0.68, "csm_source": "measured",
        "ratio_to_csm": 1.03, "failed": 2,
        "chained_relation_error": {"trans_abs_m": 1.54, "rot_abs_deg": 3.9, "csm": match.CSM["mit-csail"]},
    }
    rows = {r["figure"]: r for r in match.checks(fig)}
    assert rows["median per match (mit-csail, 361 beams)"]["verdict"] == "PASS"  # <= 2x of 0.68
    assert rows["chained relation error, translation"]["verdict"] == "FAIL"  # CSM: 1.279 m
    assert rows["chained relation error, translation"]["budget"] == "<= CSM 1.279 m"
    assert rows["chained relation error, rotation"]["verdict"] == "PASS"  # CSM: 4.06 deg
    # a log CSM has no chained figure for: the errors are figures without a budget
    fig2 = dict(fig, log="/x/other.clf", chained_relation_error={"trans_abs_m": 1.0, "rot_abs_deg": 1.0})
    rows2 = {r["figure"]: r for r in match.checks(fig2)}
    assert rows2["chained relation error, translation"]["verdict"] == "INFO"


@pytest.mark.skipif(not (DATA / "aces.clf.bz2").is_file(), reason="needs ../shared/data/carmen")
def test_short_chain_on_aces_is_scored_against_the_relations() -> None:
    args = argparse.Namespace(log=str(DATA / "aces.clf.bz2"), config=None, iterations=None, limit=200,
                              relations=None, csm=None, yardstick=None)
    fig = match.run(args)
    assert fig["matches"] == 200 and fig["failed"] <= 2 and fig["median_ms"] > 0
    rel = fig["chained_relation_error"]
    assert rel["matched"] > 0 and rel["csm"] == {"trans_m": 0.774, "rot_deg": 2.35}
