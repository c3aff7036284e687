"""Helpers shared by CLI commands: config loading with clean errors, control-socket calls, checked
numeric argument types and plain-text help.

The argument types live here so that every command (and every device's ``scout decode`` options)
rejects an out-of-range number the same way, before anything runs: ``scout demo --duration -5`` used
to run, save a 1x1 map and move ``maps/latest`` to it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time
from typing import Any, Callable, Dict, Optional

from runtime import config as config_mod
from runtime.control import ControlClientError, request

# -- numeric argument types (argparse ``type=``) --------------------------------------------------------


def _parse_number(text: str, kind: type) -> Any:
    try:
        v = kind(text)
    except ValueError:
        what = "an integer" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if kind is float and not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def finite_float(text: str) -> float:
    """Any finite number (an angle, an offset)."""
    return float(_parse_number(text, float))


def positive_float(text: str) -> float:
    """A number > 0 (durations, periods, rates, sizes)."""
    v = finite_float(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}")
    return v


def nonneg_float(text: str) -> float:
    """A number >= 0 (0 usually meaning "off" or "automatic")."""
    v = finite_float(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text!r}")
    return v


def positive_int(text: str) -> int:
    """An integer >= 1 (counts, repetitions)."""
    v = int(_parse_number(text, int))
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return v


def nonneg_int(text: str) -> int:
    """An integer >= 0 (seeds, limits where 0 means "no limit")."""
    v = int(_parse_number(text, int))
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}")
    return v


def int_range(lo: int, hi: int) -> Callable[[str], int]:
    """An integer in ``lo..hi`` (a UDP port, a PWM duty)."""

    def parse(text: str) -> int:
        v = int(_parse_number(text, int))
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be an integer {lo}..{hi}, got {text!r}")
        return v

    parse.__name__ = f"int_{lo}_{hi}"
    return parse


#: The ``type=`` functions above; a test checks every numeric CLI option uses one of them.
NUMBER_TYPES = (finite_float, positive_float, nonneg_float, positive_int, nonneg_int)
port_number = int_range(1, 65535)

# -- help text -------------------------------------------------------------------------------------------

_ROLE = re.compile(r":(?:class|func|meth|mod|attr|data|obj|exc|ref|doc):`(?P<tilde>~?)(?P<target>[^`]*)`")
_LITERAL = re.compile(r"``(.+?)``", re.S)


def _role(m: "re.Match[str]") -> str:
    target = m.group("target")
    return target.rsplit(".", 1)[-1] if m.group("tilde") else target


def plain(text: str) -> str:
    """Module docstrings (several commands' ``DESCRIPTION``) as plain text for ``--help``: a reST
    role becomes its target (``:class:`~a.B``` -> ``B``, as Sphinx shows it), a double-backtick
    literal loses its backticks. One helper, applied by :func:`runtime.cli.build_parser` to every
    command's help and description."""
    return _LITERAL.sub(lambda m: m.group(1), _ROLE.sub(_role, text))


# -- config and the control socket ----------------------------------------------------------------------


def add_config_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        metavar="PATH",
        default=None,
        help="config file (default: $SCOUT_CONFIG, else /etc/scout/scout.toml)",
    )


def config_hint(given: Optional[str]) -> str:
    """What to do when the default config cannot be read: where the path came from and how to pick
    another one (empty when the path was given explicitly)."""
    if given:
        return ""
    env = os.environ.get("SCOUT_CONFIG")
    origin = f"$SCOUT_CONFIG={env}" if env else f"the default {config_mod.DEFAULT_CONFIG_PATH}"
    return (
        f"scout: no --config given, so {origin} was used; pass --config PATH or set $SCOUT_CONFIG "
        "(config/handheld.toml, config/rover.toml and config/sim.toml in the source tree are examples)"
    )


def load_config(path: Optional[str]) -> Any:
    """Load the config or exit 1 with every problem printed (and, when the default file could not be
    read, how to name another one)."""
    try:
        return config_mod.load(path or config_mod.default_config_path())
    except config_mod.ConfigError as e:
        print(e.report(), file=sys.stderr)
        hint = config_hint(path) if any("cannot read config file" in p for p in e.problems) else ""
        if hint:
            print(hint, file=sys.stderr)
        raise SystemExit(1)


def call(args: argparse.Namespace, cmd: str, cmd_args: Optional[Dict[str, Any]] = None, timeout: float = 30.0) -> Any:
    """Send one control request to the service named by ``--config``; exit 1 with a clear error."""
    cfg = load_config(getattr(args, "config", None))
    try:
        return request(cfg.control.socket, cmd, cmd_args, timeout=timeout)
    except ControlClientError as e:
        print(f"scout: {e}", file=sys.stderr)
        raise SystemExit(1)


def print_json(obj: Any) -> None:
    json.dump(obj, sys.stdout, indent=2, sort_keys=False, allow_nan=False, default=str)
    sys.stdout.write("\n")


# -- progress --------------------------------------------------------------------------------------------


class Progress:
    """Progress of a long run on stderr: a bar redrawn at most 10 times a second on a terminal; a
    plain line every ``period`` s otherwise (a log, CI), so a long replay or demo is not silent until it
    ends. ``mode`` is ``bar``, ``lines`` or ``off`` (:meth:`for_stream` picks bar or lines).

    The fraction a source reports is its position in the stored file. Under a decompressor that
    position jumps a whole compressed block at a time (22.8 % -> 47.1 % -> 69.8 % on a .bz2 log) and
    runs ahead of what was consumed: consumption is between the position before the last jump and
    the current one. So the shown fraction interpolates within that span by the items consumed since
    the jump, at the items-per-fraction rate of the spans before; it never goes backwards and never
    passes the read position. Before the first span is consumed there is no rate yet, so no fraction
    is shown (counts only). ``smooth=False`` shows a continuous source's fraction as it is. The ETA
    is the elapsed time scaled by what is left."""

    def __init__(self, mode: str, label: str, period: float = 5.0, clock: Callable[[], float] = time.monotonic,
                 smooth: bool = True) -> None:
        self.mode = mode
        self.smooth = smooth
        self.label = label
        self.period = period
        self.clock = clock
        self._t0 = clock()
        self._last = -math.inf
        self._drawn = False
        self._f_prev = 0.0  # read position at the last jump = where consumption was then
        self._f_read = 0.0  # current read position
        self._n_jump = 0
        self._shown = 0.0

    @classmethod
    def for_stream(cls, choice: str, label: str, stream: Any = None, smooth: bool = True) -> "Progress":
        """``choice`` auto / always / never (the ``--progress`` option): auto = bar on a terminal,
        lines otherwise; always = a bar even when not a terminal."""
        tty = bool(getattr(stream or sys.stderr, "isatty", lambda: False)())
        mode = "off" if choice == "never" else "bar" if (choice == "always" or tty) else "lines"
        return cls(mode, label, smooth=smooth)

    def fraction(self, read: Optional[float], n: int) -> Optional[float]:
        """The smoothed fraction for read position ``read`` (0..1, None = unknown) after ``n`` items."""
        if read is None:
            return None
        read = min(max(read, 0.0), 1.0)
        if not self.smooth:
            return read
        if read > self._f_read:
            self._f_prev, self._f_read, self._n_jump = self._f_read, read, n
        if self._f_prev <= 0 or self._n_jump <= 0:
            return None
        est = self._f_prev + (n - self._n_jump) * self._f_prev / self._n_jump
        self._shown = min(max(est, self._shown), self._f_read)
        return self._shown

    def update(self, read: Optional[float], n: int, detail: str, force: bool = False, done: bool = False) -> None:
        """Report ``n`` items done at read position ``read`` (``done``: all of them, 100 %);
        ``detail`` is the rest of the line."""
        f = 1.0 if done else self.fraction(read, n)
        now = self.clock()
        if self.mode == "off" or (not force and now - self._last < (0.1 if self.mode == "bar" else self.period)):
            return
        self._last = now
        el = now - self._t0
        eta = f"ETA {_duration(el * (1.0 - f) / f)}" if f is not None and f >= 0.005 and f < 1.0 else ""
        if self.mode == "bar":
            width = 30
            bar = "" if f is None else "[" + "#" * int(f * width) + "-" * (width - int(f * width)) + f"] {f * 100:5.1f}%  "
            sys.stderr.write(f"\r{bar}{detail}  {eta}".rstrip() + "   ")
            self._drawn = True
        else:
            pct = "" if f is None else f"{f * 100:.1f}%, "
            sys.stderr.write(f"{self.label}: {pct}{detail}" + (f", {eta}" if eta else "") + "\n")
        sys.stderr.flush()

    def close(self) -> None:
        if self._drawn:
            sys.stderr.write("\n")
            sys.stderr.flush()
            self._drawn = False


def _duration(s: float) -> str:
    s = max(0, int(round(s)))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"
