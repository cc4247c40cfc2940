"""The scenarios a server offers: shipped ones (read-only) and the user's (writable).

Both are folders of ``NAME.toml`` files; the file's stem is the scenario's name in the API.
Shipped scenarios come with the project (``scenarios/`` in the repository) and cannot be
replaced or deleted through the server; user scenarios live in a folder of their own
(``hrn serve --scenarios DIR``), stored as the TOML that ``Scenario.to_toml`` writes. A user
scenario cannot take a shipped one's name, so a name always means one file.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from server.scenario import Problem, Scenario, ScenarioError, apply_overrides

NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
NAME_RULE = "1-64 letters, digits, '_', '-' or '.', starting with a letter or digit"


class ReadOnly(PermissionError):
    """A shipped scenario cannot be changed."""


class Exists(FileExistsError):
    """A scenario of that name exists already."""


@dataclass(frozen=True)
class Entry:
    name: str
    path: Path
    read_only: bool


class Library:
    """Scenario files by name.

    Parameters
    ----------
    shipped : Path
        Read-only folder (may be missing: then there are no shipped scenarios).
    user : Path
        Writable folder, created on the first write.
    """

    def __init__(self, shipped: Path, user: Path) -> None:
        self.shipped = Path(shipped)
        self.user = Path(user)

    def entries(self) -> list[Entry]:
        found: dict[str, Entry] = {}
        for folder, ro in ((self.user, False), (self.shipped, True)):
            if folder.is_dir():
                for p in sorted(folder.glob("*.toml")):
                    found[p.stem] = Entry(p.stem, p, ro)  # shipped wins a clash
        return [found[k] for k in sorted(found)]

    def find(self, name: str) -> Entry | None:
        if not NAME.match(name):
            return None
        for folder, ro in ((self.shipped, True), (self.user, False)):
            p = folder / f"{name}.toml"
            if p.is_file():
                return Entry(name, p, ro)
        return None

    def raw(self, name: str) -> tuple[Entry, dict[str, Any]]:
        """The parsed TOML of a scenario file (not validated). KeyError if missing."""
        entry = self.find(name)
        if entry is None:
            raise KeyError(name)
        try:
            data = tomllib.loads(entry.path.read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ScenarioError(
                str(entry.path), [Problem("toml", str(entry.path), f"cannot read: {exc}")]
            ) from None
        return entry, data

    def load(self, name: str, overrides: dict[str, Any] | None = None) -> Scenario:
        """A scenario by name, with overrides, validated. KeyError if missing."""
        entry, data = self.raw(name)
        return Scenario.parse(apply_overrides(data, overrides or {}), source=str(entry.path))

    def save(self, name: str, scenario: Scenario, replace: bool) -> bool:
        """Write a user scenario; True if it replaced one. Raises ReadOnly for a shipped
        name, Exists when ``replace`` is false and the name is taken."""
        check_name(name)
        entry = self.find(name)
        if entry is not None and entry.read_only:
            raise ReadOnly(name)
        if entry is not None and not replace:
            raise Exists(name)
        self.user.mkdir(parents=True, exist_ok=True)
        path = self.user / f"{name}.toml"
        tmp = path.with_suffix(".toml.tmp")
        tmp.write_text(scenario.to_toml(), encoding="utf-8")
        tmp.replace(path)  # atomic: a reader never sees half a file
        return entry is not None

    def delete(self, name: str) -> None:
        entry = self.find(name)
        if entry is None:
            raise KeyError(name)
        if entry.read_only:
            raise ReadOnly(name)
        entry.path.unlink()


def check_name(name: str) -> None:
    if not NAME.match(name):
        raise ScenarioError("name", [Problem("name", name, f"a scenario name is {NAME_RULE}")])
