"""The lock (requirements.lock) against pyproject.toml and against the installed versions.

`make run` and `make test` install exactly the lock's pins; these tests fail when a requirement
changed in pyproject.toml without `make lock`, or when the environment is not the lock's.
"""

from __future__ import annotations

import re
import tomllib
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s\\;]+)")


def _lock_pins() -> dict[str, Version]:
    pins: dict[str, Version] = {}
    for line in (ROOT / "requirements.lock").read_text().splitlines():
        match = _PIN.match(line)
        if match:
            pins[canonicalize_name(match[1])] = Version(match[2])
    return pins


def _requirements() -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    wanted = list(project["dependencies"]) + list(project["optional-dependencies"]["dev"])
    return [Requirement(text) for text in wanted]


def test_the_lock_pins_every_requirement_of_pyproject_within_its_bounds():
    pins = _lock_pins()
    assert len(pins) > 20, "requirements.lock holds too few pins to be the lock"
    wrong = []
    for req in _requirements():
        pin = pins.get(canonicalize_name(req.name))
        if pin is None:
            wrong.append(f"{req.name}: not in requirements.lock")
        elif not req.specifier.contains(pin, prereleases=True):
            wrong.append(f"{req.name}: lock has {pin}, pyproject.toml wants {req.specifier}")
    assert not wrong, "pyproject.toml and requirements.lock disagree (run `make lock`):\n" + (
        "\n".join(wrong)
    )


def test_the_installed_versions_are_the_locks():
    wrong = []
    for name, pin in sorted(_lock_pins().items()):
        try:
            installed = Version(metadata.version(name))
        except metadata.PackageNotFoundError:
            wrong.append(f"{name}: not installed, lock has {pin}")
            continue
        if installed != pin:
            wrong.append(f"{name}: installed {installed}, lock has {pin}")
    assert not wrong, "the environment is not the lock's (run `make .venv/.installed`):\n" + (
        "\n".join(wrong)
    )
