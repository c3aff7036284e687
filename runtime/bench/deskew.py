"""``scout bench deskew``: what motion correction buys on a simulated handheld walk (issue 7 target).

The session is the one ``scout bench pipeline-2d`` generates (``runtime.bench.pipeline2d.generate``):
the simulator's handheld walk through its building (turns up to 3 rad/s, walking sway), the bytes a
WT61C (100 Hz) and a Lakibeam1 (10 Hz, 1440 beams; every beam ray-cast at its own time, so a turn
bends the scan as on the device) would send, decoded by the real drivers. The same stream is run
through the handheld profile's pipeline (imu task, deskew, odometry) once per deskew mode:

* ``imu``: the gyro's rotation plus the last velocity estimate moves every beam to the scan stamp
  (the profile's setting, ``[deskew] mode = "auto"`` with the IMU present);
* ``constant_velocity``: the odometry's last twist only (no IMU for deskew; the IMU still gives the
  rotation prior);
* ``off``: beams are used where they were measured.

Reported per mode: ATE (rmse and max, after the SE(2) alignment of ``algos.metrics.ate``) of the
odometry's trajectory against the walk's ground truth at the scans' stamps, and the ratio
``ATE(imu) / ATE(off)``. Target (issue 7): at most 0.5. The walk, the noise and the world are fixed by
``--seed``, so the figures are reproducible on any machine; no timing is involved.
"""

from __future__ import annotations

# Scout modules are imported inside the functions that use them, on purpose: `scout` imports every
# command and bench module to build its parser, and `scout status` must not pay for numpy, scipy and
# the App (docs/architecture.md, "Where a line belongs").

import argparse
import math
from pathlib import Path
from typing import Any, Dict, List

import msgspec

from runtime.bench._common import check, source_file
from runtime.commands.common import nonneg_int, positive_float

NAME = "deskew"
BUDGET = "handheld walk (yaw rates up to 3 rad/s): odometry ATE with IMU deskew <= 0.5 x ATE without"
EXPLICIT_ONLY = False

REPO = Path(__file__).resolve().parents[2]
TARGET_RATIO = 0.5
MODES = ("imu", "constant_velocity", "off")


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=positive_float, default=40.0, help="length of the walk (s)")
    p.add_argument("--config", default=None, metavar="PATH",
                   help="profile to take the settings from (default: config/handheld.toml of the source tree)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="walk/noise seed")
    p.add_argument("--modes", default=",".join(MODES), help=f"comma-separated subset of {', '.join(MODES)}")


def run_mode(cfg: Any, stream: Any, sc: Any, mode: str) -> Dict[str, Any]:
    """One pass of the pipeline over ``stream`` with ``[deskew] mode`` = ``mode`` (imu = "auto")."""
    from runtime.bench.pipeline2d import Handheld2D, _accuracy

    dmode = "auto" if mode == "imu" else mode
    c = msgspec.structs.replace(cfg, deskew=msgspec.structs.replace(cfg.deskew, mode=dmode, enabled=True))
    h = Handheld2D(c)
    for recv, kind, data in stream:
        h.feed(recv, kind, data)
    h.finish()
    acc = _accuracy(h, sc)
    pc = h.pipe.counters
    return {
        "ate_rmse_m": acc.get("ate_rmse_m"),
        "ate_max_m": acc.get("ate_max_m"),
        "poses": acc.get("poses"),
        "deskewed_imu": pc.get("deskew_imu", 0),
        "deskewed_cv": pc.get("deskew_cv", 0),
        "odometry": dict(h.pipe.odometry.counters),
    }


def run(args: argparse.Namespace) -> Dict[str, Any]:
    from runtime import config as config_mod
    from runtime.bench._common import machine, verdict
    from runtime.bench.pipeline2d import generate

    seconds = float(getattr(args, "seconds", 40.0))
    seed = int(getattr(args, "seed", 0))
    cfg = config_mod.load(getattr(args, "config", None) or source_file("config/handheld.toml", "--config PATH"))
    modes = [m.strip() for m in str(getattr(args, "modes", ",".join(MODES))).split(",") if m.strip()]
    bad = [m for m in modes if m not in MODES]
    if bad:
        raise ValueError(f"unknown deskew mode(s) {bad}; choose from {MODES}")
    stream, sc = generate(seconds, seed)
    out: Dict[str, Any] = {"session_s": seconds, "seed": seed, "config": str(getattr(args, "config", ""))}
    res = {m: run_mode(cfg, stream, sc, m) for m in modes}
    out["modes"] = res
    if "imu" in res and "off" in res:
        a, b = res["imu"]["ate_rmse_m"], res["off"]["ate_rmse_m"]
        ratio = a / b if a is not None and b else math.nan
        out["ratio_imu_over_off"] = round(ratio, 4) if math.isfinite(ratio) else None
        out["target_ratio"] = TARGET_RATIO
        out["verdict"] = verdict(ratio, TARGET_RATIO, higher_is_better=False)
    out["machine"] = machine()
    return out


def checks(fig: Dict[str, Any]) -> List[Dict[str, Any]]:
    rows = [check(f"odometry ATE rmse, deskew {m}", r.get("ate_rmse_m"), "m") for m, r in fig.get("modes", {}).items()]
    if "target_ratio" in fig:
        rows.append(check("ATE with IMU deskew / without", fig.get("ratio_imu_over_off"), limit=fig["target_ratio"]))
    return rows
