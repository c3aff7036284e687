"""``scout bench decode``: each codec's throughput on one core, as a multiple of its sensor's line rate.

Each device type that has a codec implements ``bench_decode() -> dict`` (messages/s on one core and
the multiple of the line rate it must sustain); this benchmark collects them.
"""

from __future__ import annotations

import argparse
from typing import Any, Dict, List

from runtime import registry
from runtime.bench._common import check

NAME = "decode"
BUDGET = "Lakibeam >= 20x its 30 Hz/0.1 deg packet rate; Mid-360 >= 10x 200k points/s; serial codecs >= 10x"


def run(args: argparse.Namespace) -> Dict[str, Any]:
    out: Dict[str, Any] = {}
    for t in registry.device_types():
        dt = registry.device(t)
        if dt.twin_of is not None:
            continue  # a twin runs its real type's codec: measured there
        try:
            res = dt.bench_decode()
        except Exception as e:  # noqa: BLE001 - report, keep going
            res = {"error": f"{type(e).__name__}: {e}"}
        if res is not None:
            out[t] = res
    if not out:
        out["note"] = "no device type provides bench_decode()"
    return out


#: The multiple of the line rate each codec must sustain (BUDGET); codecs not named here: 10x.
TARGETS = {"lakibeam": 20.0}
#: The key each device module's bench_decode() reports its multiple under.
_MULTIPLE_KEYS = ("multiple_of_line_rate", "line_rate_multiple", "x_line_rate")


def checks(fig: Dict[str, Any]) -> List[Dict[str, Any]]:
    rows = []
    for dev, r in fig.items():
        if not isinstance(r, dict):
            continue
        value = next((r[k] for k in _MULTIPLE_KEYS if k in r), None)
        target = float(r.get("target_multiple") or TARGETS.get(dev, 10.0))
        rows.append(check(f"{dev} codec, multiple of its line rate", value, "x", limit=target, higher_is_better=True))
    return rows
