"""``scout bench yardstick``: the C reference every speed figure is measured beside.

Why: machines here differ 2-3x in absolute speed from one day to the next, so a millisecond figure
alone says little about whether Scout keeps up on a board. The yardstick is Censi's CSM (PL-ICP in
C, built by ``../shared/anchors/csm/build.sh`` with its small ``csm_bench`` harness) matching the
consecutive scans of ``aces.clf.bz2`` with the seed parameters (``seed_params.config`` beside the
harness's sources), on one core (``taskset -c 0`` when available). Its median CPU time per match is
one *CSM-aces unit*; a figure in units is ``ms / that median``, measured in the same run. On the
machine the budgets were set on, CSM took 0.22 ms per match, so the 2D pipeline's budget of 4.0 ms
per scan is 18 units (BRIEF section 4, issue 15).

Where the harness is: ``--csm PATH``, else ``$SCOUT_CSM``, else ``${TMPDIR:-/tmp}/csm/csm_bench`` (the
build script's default output). The seed parameters come from ``$SCOUT_ANCHORS/csm`` or
``../shared/anchors/csm`` relative to the working directory. Without the harness ``scout bench``
gives its figures in ms only and says how to build it.
"""

from __future__ import annotations

import argparse
import bz2
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any, Dict, List, Optional

from runtime.bench._common import REPO, check, shared_data

NAME = "yardstick"
BUDGET = "none: the C reference (CSM PL-ICP on aces, seed parameters, one core) that speed figures are given in units of"
#: CSM's ms per aces match on the machine the budgets were set on (the unit's reference value).
REFERENCE_MS = 0.22
BUILD_HINT = (
    "build it with ../shared/anchors/csm/build.sh (prints the harness path) and pass --csm PATH or set SCOUT_CSM"
)
_MEDIAN = re.compile(r"^cpu_ms/match: median=([0-9.]+)", re.M)
_REPEATS = re.compile(r"^per-repeat medians:((?: [0-9.]+)+)", re.M)
_VALID = re.compile(r"^valid=(\d+) pairs=(\d+)", re.M)


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--repeat", type=int, default=3, choices=range(1, 11), metavar="R",
                   help="passes over the log (the median over all matches is reported; default 3)")


def find_harness(explicit: Optional[str] = None) -> Optional[Path]:
    """The ``csm_bench`` binary, or None when it is not built (see the module doc for the order)."""
    if explicit:
        if Path(explicit).is_file() and os.access(explicit, os.X_OK):
            return Path(explicit)
        raise FileNotFoundError(f"--csm {explicit}: not an executable file ({BUILD_HINT})")
    for cand in (os.environ.get("SCOUT_CSM"), str(Path(tempfile.gettempdir()) / "csm" / "csm_bench")):
        if cand and Path(cand).is_file() and os.access(cand, os.X_OK):
            return Path(cand)
    return None


def anchor_dir() -> Path:
    """The folder with ``seed_params.config``: ``$SCOUT_ANCHORS/csm`` or ../shared/anchors/csm."""
    base = os.environ.get("SCOUT_ANCHORS")
    cands = [Path(base) / "csm"] if base else [Path.cwd().parent / "shared" / "anchors" / "csm",
                                                REPO.parent / "shared" / "anchors" / "csm"]
    for d in cands:
        if (d / "seed_params.config").is_file():
            return d
    raise FileNotFoundError(f"{cands[0] / 'seed_params.config'}: not found (set SCOUT_ANCHORS to the folder holding csm/)")


def seed_args(anchor: Path) -> List[str]:
    """``seed_params.config`` (``name value`` lines, ``#`` comments) as ``-name value`` arguments."""
    out: List[str] = []
    for line in (anchor / "seed_params.config").read_text().splitlines():
        parts = line.split("#", 1)[0].split()
        if len(parts) == 2:
            out += [f"-{parts[0]}", parts[1]]
    return out


def plain_log(log: Path, tmp: Path) -> Path:
    """CSM's reader takes plain text: a compressed log is expanded into ``tmp`` first."""
    if log.suffix != ".bz2":
        return log
    out = tmp / log.name[:-4]
    with bz2.open(log, "rb") as src, open(out, "wb") as dst:
        shutil.copyfileobj(src, dst, 1 << 20)
    return out


def measure(harness: Path, log: Path, repeat: int = 3, max_scans: int = 0) -> Dict[str, Any]:
    """Run the harness over ``log``: median CPU ms per match (thread CPU time, so time the process
    was preempted does not count), the per-pass medians and how many pairs matched."""
    cmd = ["taskset", "-c", "0"] if shutil.which("taskset") else []
    with tempfile.TemporaryDirectory(prefix="scout-csm-") as tmp:
        plain = plain_log(log, Path(tmp))
        cmd += [str(harness), "-repeat", str(repeat), *seed_args(anchor_dir()), "-in", str(plain)]
        if max_scans:
            cmd += ["-max_scans", str(max_scans)]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    text = r.stdout + r.stderr
    m = _MEDIAN.search(text)
    if r.returncode != 0 or m is None:
        raise RuntimeError(f"{harness} failed (exit {r.returncode}): {text.strip()[-300:]}")
    reps = _REPEATS.search(text)
    valid = _VALID.search(text)
    return {
        "harness": str(harness),
        "log": str(log),
        "cpu_ms_per_match": float(m.group(1)),
        "per_repeat_ms": [float(v) for v in reps.group(1).split()] if reps else [],
        "valid_pairs": int(valid.group(1)) if valid else None,
        "pinned_core": bool(cmd and cmd[0] == "taskset"),
    }


def measure_aces(harness: Path, repeat: int = 3) -> Dict[str, Any]:
    """One CSM-aces unit, measured now: :func:`measure` on the shared aces log."""
    out = measure(harness, shared_data("carmen/aces.clf.bz2", "--csm"), repeat)
    out["unit_ms"] = out["cpu_ms_per_match"]
    out["speed_vs_reference"] = round(REFERENCE_MS / out["unit_ms"], 3)
    return out


def in_units(ms: Optional[float], yardstick: Optional[Dict[str, Any]]) -> Optional[float]:
    """``ms`` in CSM-aces units of this run's yardstick (None without one or without a figure)."""
    if ms is None or not yardstick or not yardstick.get("unit_ms"):
        return None
    return round(float(ms) / float(yardstick["unit_ms"]), 2)


def run(args: argparse.Namespace) -> Dict[str, Any]:
    ys = getattr(args, "yardstick", None)
    if ys:  # scout bench measured it for this run already
        return dict(ys)
    harness = find_harness(getattr(args, "csm", None))
    if harness is None:
        raise RuntimeError(f"no CSM harness found: {BUILD_HINT}")
    return measure_aces(harness, getattr(args, "repeat", 3))


def checks(fig: Dict[str, Any]) -> List[Dict[str, Any]]:
    return [
        check("CSM per match, aces (1 unit)", fig.get("unit_ms"), "ms"),
        check("this machine vs the reference (0.22 ms)", fig.get("speed_vs_reference"), "x"),
    ]
