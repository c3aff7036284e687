"""``scout bench [NAME] [--json] [--strict] [--list]``: the benchmark suite.

Every benchmark reports in one shape (:func:`runtime.bench._common.run_bench`): a table of figures,
each beside its budget with PASS / FAIL (INFO for a figure without a budget, N/A for a budgeted one
that was not measured), and one verdict per benchmark. ``--json`` prints the same rows plus every
detail figure as one JSON document; ``--strict`` makes any FAIL, N/A or error the exit status 1 (for
CI); without it only an error (a benchmark that could not run) does.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import subprocess
from typing import Any, Dict, List, Optional

from runtime import registry
from runtime.bench import yardstick
from runtime.bench._common import ERROR, FAIL, NA, format_result, run_bench

NAME = "bench"
HELP = "run benchmarks (the quick ones, or one by NAME) and print each figure beside its budget with PASS/FAIL"
DESCRIPTION = (
    "Benchmarks measure speed on one core (set OPENBLAS_NUM_THREADS=1; this command sets it when unset, "
    "before numpy loads its BLAS). Without NAME the quick ones run (scout bench --list says which; the "
    "others take minutes to an hour and run only by name). Each prints a table: figure, value, budget, "
    "PASS/FAIL. --json prints one JSON document instead; --strict exits 1 when a budget is missed. "
    "docs/benchmarks.md keeps the latest figures and how they were taken."
)


def _flags(p: argparse.ArgumentParser, default: Any) -> None:
    # A subcommand's flags default to SUPPRESS so that `scout bench --json NAME` keeps the --json
    # given before NAME (argparse would otherwise reset it to the subparser's default).
    p.add_argument("--json", action="store_true", default=default, help="print one JSON document instead of tables")
    p.add_argument("--strict", action="store_true", default=default,
                   help="exit 1 if any budget is missed (FAIL) or not measured (N/A), not only on errors")
    p.add_argument("--csm", metavar="PATH", default=default,
                   help="the C yardstick's harness (csm_bench from ../shared/anchors/csm/build.sh; default: "
                        "$SCOUT_CSM, else $TMPDIR/csm/csm_bench): measured once per run, figures in its units too")


def register(p: argparse.ArgumentParser) -> None:
    benches = registry.bench_modules()
    sub = p.add_subparsers(dest="bench", metavar="NAME")
    for name, mod in sorted(benches.items()):
        budget = getattr(mod, "BUDGET", "")
        sp = sub.add_parser(name, help=budget, description=f"Budget: {budget}.")
        _flags(sp, argparse.SUPPRESS)
        if hasattr(mod, "add_args"):
            mod.add_args(sp)
        sp.set_defaults(func=main, bench_names=[name])
    _flags(p, False)
    p.add_argument("--list", action="store_true", help="list the benchmarks, their budgets and which run by default")
    p.set_defaults(func=main, bench_names=None, list=False)


def default_names(benches: Dict[str, Any]) -> List[str]:
    """The benchmarks ``scout bench`` runs without NAME (the others set ``EXPLICIT_ONLY``)."""
    return [n for n, m in sorted(benches.items()) if not getattr(m, "EXPLICIT_ONLY", False)]


def format_list(benches: Dict[str, Any]) -> str:
    defaults = set(default_names(benches))
    w = max(len(n) for n in benches) if benches else 4
    lines = [f"{'NAME':<{w}}  {'RUNS':<10}  BUDGET"]
    for n, m in sorted(benches.items()):
        lines.append(f"{n:<{w}}  {'default' if n in defaults else 'by name':<10}  {getattr(m, 'BUDGET', '')}")
    lines.append("`scout bench` runs the 'default' ones; `scout bench NAME` runs any one.")
    return "\n".join(lines)


def _yardstick(args: argparse.Namespace, quiet: bool) -> Optional[Dict[str, Any]]:
    """The CSM-aces unit for this run (None without the harness, said once on stderr)."""
    try:
        harness = yardstick.find_harness(getattr(args, "csm", None) or None)
        if harness is None:
            print(f"scout bench: no yardstick, figures in ms only ({yardstick.BUILD_HINT})", file=sys.stderr)
            return None
        if not quiet:
            print(f"scout bench: yardstick ({harness}) ...", file=sys.stderr, flush=True)
        return yardstick.measure_aces(harness)
    except (OSError, RuntimeError, subprocess.SubprocessError) as e:
        print(f"scout bench: yardstick failed, figures in ms only: {e}", file=sys.stderr)
        return None


def main(args: argparse.Namespace) -> int:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    benches = registry.bench_modules()
    if getattr(args, "list", False):
        print(format_list(benches))
        return 0
    as_json = getattr(args, "json", False)
    names = args.bench_names or default_names(benches)
    if not args.bench_names:
        others = [n for n in sorted(benches) if n not in names]
        print(f"scout bench: running {len(names)} of {len(benches)}: {', '.join(names)} "
              f"(by name only: {', '.join(others) or 'none'}; see scout bench --list)", file=sys.stderr)
    args.yardstick = _yardstick(args, quiet=as_json)
    results: Dict[str, Any] = {}
    for name in names:
        if not as_json:
            print(f"scout bench: {name} ...", file=sys.stderr, flush=True)
        env = run_bench(benches[name], args)
        results[name] = env
        if not as_json:
            print(format_result(env), flush=True)
    verdicts = [r["verdict"] for r in results.values()]
    if as_json:
        print(json.dumps(results, indent=2, default=str))
    elif len(results) > 1:
        counts = {v: verdicts.count(v) for v in dict.fromkeys(verdicts)}
        print(f"== {len(results)} benchmarks: " + ", ".join(f"{n} {v}" for v, n in counts.items()))
    bad = {ERROR, FAIL, NA} if getattr(args, "strict", False) else {ERROR}
    return 1 if any(v in bad for v in verdicts) else 0
