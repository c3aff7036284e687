"""Settings structs -> algos parameter objects: the one conversion between the two.

Why: a default lives in one place, the settings struct (with its unit, doc and range). The parameter
classes in ``algos/`` declare their fields and types but no defaults (``algos`` cannot import
``runtime``), so every parameter object the product or a test builds comes from a settings struct
through :func:`to_params`, and an algorithm test runs on the same values as ``scout replay``.

Rules, per field of the parameter class (a dataclass):

* a field named in ``overrides`` takes that value (values the caller derives, or a test's own);
* a field that has a default in the parameter class is run-time state (a ramp's current value, the
  start mode), not a knob: it keeps its default unless overridden;
* a nested dataclass field ``name`` is built from the settings' sub-struct ``name`` when there is
  one (``[odometry.icp]``), else from the settings' fields prefixed ``name_`` (``footprint_length``);
* any other field takes the settings field ``prefix + name``, or ``names[name]`` when the two are
  spelt differently. A missing settings field is an error (tests/test_settings_convert.py checks
  every pair).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, Mapping, Optional, Type, TypeVar, get_type_hints

import msgspec

P = TypeVar("P")


def to_params(
    settings: msgspec.Struct,
    cls: Type[P],
    *,
    prefix: str = "",
    names: Optional[Mapping[str, str]] = None,
    **overrides: Any,
) -> P:
    """An instance of the dataclass ``cls`` from ``settings`` (see the module doc for the rules)."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        raise TypeError(f"{cls.__name__} has no field(s) {', '.join(unknown)}")
    hints = get_type_hints(cls)
    names = names or {}
    kwargs: Dict[str, Any] = {}
    for name, f in fields.items():
        if name in overrides:
            kwargs[name] = overrides[name]
            continue
        if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
            continue  # run-time state with its initial value
        key = names.get(name, prefix + name)
        tp = hints[name]
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            sub = getattr(settings, key, None)
            if isinstance(sub, msgspec.Struct):
                kwargs[name] = to_params(sub, tp)
            else:
                kwargs[name] = to_params(settings, tp, prefix=key + "_")
            continue
        if key not in settings.__struct_fields__:
            raise KeyError(f"{type(settings).__name__} has no field {key!r} for {cls.__name__}.{name}")
        kwargs[name] = getattr(settings, key)
    return cls(**kwargs)  # type: ignore[call-arg]
