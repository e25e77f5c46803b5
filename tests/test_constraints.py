"""constraints.txt: the exact versions a fresh machine installs (``.ci/setup.sh`` passes it to pip).

It must pin every dependency pyproject.toml names, and the environment running the suite must hold
exactly those versions, so a change of dependency without ``bash .ci/update-constraints.sh`` fails
here rather than on a fresh machine."""

from __future__ import annotations

import re
import tomllib
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _name(requirement: str) -> str:
    """The normalised project name of a PEP 508 requirement string."""
    return re.sub(r"[-_.]+", "-", re.match(r"\s*([A-Za-z0-9._-]+)", requirement).group(1)).lower()


def _pins() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, sep, version = line.partition("==")
            assert sep, f"constraints.txt: {line!r} is not an exact pin (name==version)"
            pins[_name(name)] = version.strip()
    return pins


def test_every_dependency_is_pinned_and_installed_at_its_pin():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    wanted = list(project["dependencies"]) + list(project["optional-dependencies"]["test"])
    pins = _pins()
    missing = [r for r in wanted if _name(r) not in pins]
    assert not missing, f"constraints.txt lacks {missing}: run bash .ci/update-constraints.sh"
    for name, version in pins.items():
        installed = metadata.version(name).split("+", 1)[0]
        assert installed == version, (f"{name} {installed} is installed but constraints.txt pins {version}: "
                                      "run bash .ci/update-constraints.sh after testing the new version")
