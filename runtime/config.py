"""Typed configuration: one TOML file decoded into nested msgspec Structs.

Why it is built this way:

* Unknown keys are errors (``forbid_unknown_fields``): a typo is the commonest config bug, and a typo
  that silently falls back to a default is the worst kind.
* Every field is declared with :func:`doc` so that its default, unit, range and one-line description
  live next to its type; the README's configuration reference is generated from the same declarations
  (``python -m runtime.configref``) and a test checks that the two agree.
* Every problem is reported, not only the first: :func:`parse` repairs what it can (drops the offending
  key, so its default applies) and keeps validating, and :class:`ConfigError` lists each problem with
  its key path, e.g. ``devices.lidar.port: expected int, got str``.
* ``$VAR`` / ``${VAR}`` and a leading ``~`` are expanded once, here at :func:`load`, in every string
  value (``$$`` is a literal ``$``), so every user of a path sees the final one and an unset variable
  is a config error naming its key, not a socket literally called ``${SCOUT_RUN_DIR}/scout.sock``.
* Devices are a table of named tables, each with a ``type``; the type selects the config struct through
  :mod:`runtime.registry`, so adding a device type never touches this file.
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Tuple, Type

import msgspec

if sys.version_info >= (3, 11):  # pragma: no cover - depends on interpreter
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from runtime.settings.base import DeviceConfig, Section, doc  # noqa: F401  (re-exported)
from runtime.settings.sections import ScoutConfig

DEFAULT_CONFIG_PATH = "/etc/scout/scout.toml"


class ConfigError(Exception):
    """A config that cannot be used; ``problems`` holds one ``key.path: message`` line per problem."""

    def __init__(self, problems: List[str], source: str = "<config>") -> None:
        self.problems = problems
        self.source = source
        super().__init__(f"{source}: " + "; ".join(problems))

    def report(self) -> str:
        lines = [f"{self.source}: {len(self.problems)} problem(s)"]
        lines += [f"  {p}" for p in self.problems]
        return "\n".join(lines)


def default_config_path() -> str:
    """``$SCOUT_CONFIG`` if set, else /etc/scout/scout.toml (BRIEF §2)."""
    return os.environ.get("SCOUT_CONFIG") or DEFAULT_CONFIG_PATH


def load(path: str | os.PathLike) -> ScoutConfig:
    """Read and validate a TOML config file; raises :class:`ConfigError` listing every problem."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise ConfigError([f"cannot read config file: {e.strerror or e}"], str(p)) from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise ConfigError([f"not UTF-8 text: {e}"], str(p)) from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError([f"TOML syntax error: {e}"], str(p)) from None
    problems = expand_env(data)
    if problems:
        raise ConfigError(problems, str(p))
    cfg = parse(data, source=str(p))
    return msgspec.structs.replace(cfg, source=str(p.resolve()))


_VAR = re.compile(r"\$(?:\$|(?P<name>[A-Za-z_][A-Za-z0-9_]*)|\{(?P<braced>[A-Za-z_][A-Za-z0-9_]*)\})")


def expand_env(data: Any, prefix: str = "", env: Optional[Mapping[str, str]] = None) -> List[str]:
    """Expand ``$VAR``, ``${VAR}`` and a leading ``~`` in every string of ``data`` in place
    (``$$`` stands for ``$``; a ``$`` not followed by a name is kept). Returns one
    ``key.path: environment variable X is not set`` problem per unset variable, keeping the raw text
    of that value. Only :func:`load` calls it: a config decoded from elsewhere (a recording's header)
    is parsed as written, since it may come from another machine."""
    environ = os.environ if env is None else env
    problems: List[str] = []

    def one(text: str, key: str) -> str:
        missing: List[str] = []

        def sub(m: "re.Match[str]") -> str:
            name = m.group("name") or m.group("braced")
            if name is None:
                return "$"
            if name not in environ:
                missing.append(name)
                return m.group(0)
            return environ[name]

        out = _VAR.sub(sub, text)
        for name in dict.fromkeys(missing):
            problems.append(f"{key}: environment variable {name} is not set")
        return os.path.expanduser(out) if out.startswith("~") else out

    def walk(node: Any, keys: List[Any]) -> None:
        items = node.items() if isinstance(node, dict) else enumerate(node)
        for k, v in list(items):
            if isinstance(v, str):
                node[k] = one(v, _join(prefix, keys + [k]))
            elif isinstance(v, (dict, list)):
                walk(v, keys + [k])

    if isinstance(data, (dict, list)):
        walk(data, [])
    return problems


def parse(data: Dict[str, Any], source: str = "<config>") -> ScoutConfig:
    """Validate a decoded TOML document. Collects every problem before raising."""
    # Deferred: the registry imports every device module (and through them numpy and the codecs);
    # the CLI's clients (`scout status`, `scout map ...`) load a config without needing any of them.
    from runtime import registry

    problems: List[str] = []
    data = _deepcopy(data)
    raw_devices = data.pop("devices", {})
    data.pop("source", None)
    cfg = _convert_collecting(data, ScoutConfig, "", problems)

    devices: Dict[str, DeviceConfig] = {}
    if not isinstance(raw_devices, dict):
        problems.append(f"devices: expected a table of device tables, got {_tname(raw_devices)}")
        raw_devices = {}
    for name, table in raw_devices.items():
        path = f"devices.{name}"
        if not re.fullmatch(r"[A-Za-z0-9_-]+", name):
            problems.append(f"{path}: device names may use letters, digits, '-' and '_' only")
            continue
        if not isinstance(table, dict):
            problems.append(f"{path}: expected a table, got {_tname(table)}")
            continue
        typ = table.get("type")
        if typ is None:
            problems.append(f"{path}.type: missing (known types: {', '.join(registry.device_types())})")
            continue
        if not isinstance(typ, str) or typ not in registry.device_types():
            problems.append(
                f"{path}.type: unknown device type {typ!r} (known types: {', '.join(registry.device_types())})"
            )
            continue
        try:
            config_type = registry.device(typ).config
        except ImportError as e:  # a device module that cannot be imported on this system
            problems.append(f"{path}.type: device type {typ!r} is unavailable here: {e}")
            continue
        dev = _convert_collecting(table, config_type, path, problems)
        if dev is not None:
            devices[name] = dev

    if cfg is not None and not problems:
        cfg = msgspec.structs.replace(cfg, devices=devices)
        problems.extend(_cross_checks(cfg))
    if problems or cfg is None:
        raise ConfigError(problems or ["invalid config"], source)
    return cfg


def _cross_checks(cfg: ScoutConfig) -> List[str]:
    """Rules that span sections, and each section's own ``check()`` hook."""
    problems: List[str] = []
    for name in cfg.__struct_fields__:
        section = getattr(cfg, name)
        check = getattr(section, "check", None)
        if callable(check):
            problems += [f"{name}.{p}" for p in check()]
    for dname, dev in cfg.devices.items():
        problems += [f"devices.{dname}.{p}" for p in dev.check()]
    return problems


_AT = re.compile(r"^(?P<msg>.*?)(?: - at `\$(?P<path>[^`]*)`)?$", re.S)
_UNKNOWN = re.compile(r"Object contains unknown field `(?P<field>[^`]+)`")
_MISSING = re.compile(r"Object missing required field `(?P<field>[^`]+)`")


def _convert_collecting(
    data: Dict[str, Any], typ: Type[Any], prefix: str, problems: List[str]
) -> Optional[Any]:
    """``msgspec.convert`` that records each error with its full key path, drops the bad key so its
    default applies, and tries again; returns the struct or None if it could not be repaired."""
    for _ in range(200):
        try:
            return msgspec.convert(data, typ)
        except msgspec.ValidationError as e:
            msg, keys = _split_error(str(e))
            m_unknown = _UNKNOWN.match(msg)
            m_missing = _MISSING.match(msg)
            if m_unknown:
                keys = keys + [m_unknown.group("field")]
                problems.append(f"{_join(prefix, keys)}: unknown key")
            elif m_missing:
                keys = keys + [m_missing.group("field")]
                problems.append(f"{_join(prefix, keys)}: required key is missing")
                return None
            else:
                problems.append(f"{_join(prefix, keys)}: {_humanize(msg)}")
            if not keys or not _delete(data, keys):
                return None
    return None


def _split_error(text: str) -> Tuple[str, List[Any]]:
    m = _AT.match(text)
    assert m is not None
    msg = m.group("msg")
    path = m.group("path") or ""
    keys: List[Any] = []
    for part in re.findall(r"\.([A-Za-z0-9_-]+)|\[(\d+)\]", path):
        keys.append(part[0] if part[0] else int(part[1]))
    return msg, keys


def _delete(data: Any, keys: List[Any]) -> bool:
    cur = data
    for k in keys[:-1]:
        try:
            cur = cur[k]
        except (KeyError, IndexError, TypeError):
            return False
    try:
        del cur[keys[-1]]
        return True
    except (KeyError, IndexError, TypeError):
        return False


def _join(prefix: str, keys: List[Any]) -> str:
    out = prefix
    for k in keys:
        if isinstance(k, int):
            out += f"[{k}]"
        else:
            out = f"{out}.{k}" if out else str(k)
    return out or "(top level)"


def _humanize(msg: str) -> str:
    msg = msg.replace("`", "")
    return msg[:1].lower() + msg[1:]


def _tname(x: Any) -> str:
    return {dict: "table", list: "array", str: "string", int: "integer", float: "float", bool: "boolean"}.get(
        type(x), type(x).__name__
    )


def _deepcopy(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _deepcopy(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_deepcopy(v) for v in x]
    return x
