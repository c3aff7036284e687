"""Python 3.10 compatibility (vermin), the README's config reference, and field documentation."""

from __future__ import annotations

import shutil
import subprocess
import sys
import typing
from pathlib import Path

import msgspec
import pytest

REPO = Path(__file__).resolve().parents[1]


def test_code_runs_on_python_310():
    vermin = shutil.which("vermin") or str(Path(sys.executable).with_name("vermin"))
    if not Path(vermin).exists():
        pytest.skip("vermin not installed (pip install '.[test]')")
    out = subprocess.run(
        [vermin, "-t=3.10-", "--no-tips", "--violations", "--eval-annotations", "--backport", "typing",
         "runtime", "drivers", "algos"],
        cwd=REPO, capture_output=True, text=True,
    )
    assert out.returncode == 0, out.stdout + out.stderr


def test_readme_config_reference_is_current():
    from runtime.configref import embed

    readme = (REPO / "README.md").read_text()
    assert embed(readme) == readme, "README config reference is stale: run python -m runtime.configref --update"


def _documented_structs():
    from runtime import registry
    from runtime.settings.sections import ScoutConfig

    out = [ScoutConfig]
    for f in msgspec.structs.fields(ScoutConfig):
        if isinstance(f.default, msgspec.Struct):
            out.append(type(f.default))
    out += [registry.device(t).config for t in registry.device_types()]
    return out


@pytest.mark.parametrize("struct", _documented_structs(), ids=lambda s: s.__name__)
def test_every_config_field_has_a_default_and_a_doc(struct):
    hints = typing.get_type_hints(struct, include_extras=True)
    for f in msgspec.structs.fields(struct):
        if f.name in ("source", "devices"):
            continue
        if isinstance(f.default, msgspec.Struct):
            continue  # a nested table: documented by its own struct
        assert f.default is not msgspec.NODEFAULT or f.default_factory is not msgspec.NODEFAULT, (
            f"{struct.__name__}.{f.name} has no default"
        )
        hint = hints[f.name]
        metas = typing.get_args(hint)[1:] if typing.get_origin(hint) is typing.Annotated else ()
        assert any(isinstance(m, msgspec.Meta) and m.description for m in metas), (
            f"{struct.__name__}.{f.name} has no doc(...) annotation"
        )


def test_ci_runs_the_readme_commands_verbatim():
    readme = (REPO / "README.md").read_text()
    ci = (REPO / ".ci" / "run").read_text()
    blocks = readme.split("```sh\n")[1:]
    commands = [b.split("\n```")[0].strip() for b in blocks[:2]]
    assert len(commands) == 2, "README Quick start must have exactly two commands"
    assert commands[1] in ci.splitlines(), "CI must run the README's test command verbatim"
