"""Named TOML files a server offers: shipped ones (read-only) and the user's (writable).

Both are folders of ``NAME.toml`` files; the file's stem is the name in the API. Shipped
files come with the project (``scenarios/``, ``studies/`` in the repository) and cannot be
replaced or deleted through the server; user files live in a folder of their own (``hrn
serve --scenarios DIR``), stored as the TOML that the model's ``to_toml`` writes. A user
file cannot take a shipped one's name, nor one that differs from an existing name only in
case (``Paper-Delay`` beside ``paper-delay``), so a name always means one file, on any file
system. Names are matched in full: ``"paper-delay\n"`` is no name.

:class:`Shelf` holds these rules for any kind of file (``noun`` names it in errors, ``parse``
validates a document); :class:`Library` is the shelf of scenarios, and
``server.studylib.StudyLibrary`` the shelf of studies.
"""

from __future__ import annotations

import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Generic, Protocol, TypeVar

from server.errors import Conflict, Forbidden
from server.scenario import Problem, Scenario, ScenarioError, apply_overrides
from server.traces import inline_trace

#: A scenario name, matched in full (``NAME.fullmatch``).
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
NAME_RULE = "1-64 letters, digits, '_', '-' or '.', starting with a letter or digit"


class ReadOnly(Forbidden):
    """A shipped file cannot be changed (HTTP 403)."""

    def __init__(self, name: str) -> None:
        self.name = name
        super().__init__(
            f"{name!r} is shipped with hrn-testbed and read-only; save it under another name"
        )


class Exists(Conflict):
    """A file of that name, or of a name that differs only in case, exists (HTTP 409)."""

    def __init__(
        self,
        name: str,
        existing: str,
        shipped: bool,
        noun: str = "scenario",
        route: str = "/api/scenarios",
    ) -> None:
        self.name, self.existing, self.shipped = name, existing, shipped
        what = f"a shipped {noun}" if shipped else f"a {noun}"
        if existing == name:
            hint = "choose another name" if shipped else f"PUT {route}/{name} replaces it"
            msg = f"{what} named {name!r} exists; {hint}"
        else:
            msg = (
                f"{name!r} differs only in case from {what} named {existing!r}; names are "
                "compared without case: choose another name"
                + ("" if shipped else f", or use {existing!r}")
            )
        super().__init__(msg)


@dataclass(frozen=True)
class Entry:
    name: str
    path: Path
    read_only: bool


class Dumpable(Protocol):
    def to_toml(self) -> str: ...


D = TypeVar("D", bound=Dumpable)


class Shelf(Generic[D]):
    """Named files of one kind: a read-only shipped folder and a writable user folder.

    A subclass sets ``noun`` (how errors name the kind), ``route`` (its REST collection),
    ``error`` (the 422 class with a ``(source, problems)`` constructor) and :meth:`parse`
    (a parsed document to the validated model, raising ``error``).

    Parameters
    ----------
    shipped : Path
        Read-only folder (may be missing: then there are no shipped files).
    user : Path
        Writable folder, created on the first write.
    """

    noun: ClassVar[str] = "scenario"
    route: ClassVar[str] = "/api/scenarios"
    error: ClassVar[type[ScenarioError]] = ScenarioError

    def __init__(self, shipped: Path, user: Path) -> None:
        self.shipped = Path(shipped)
        self.user = Path(user)

    def parse(self, data: Mapping[str, Any], source: str) -> D:
        raise NotImplementedError

    def entries(self) -> list[Entry]:
        found: dict[str, Entry] = {}
        for folder, ro in ((self.user, False), (self.shipped, True)):
            if folder.is_dir():
                for p in sorted(folder.glob("*.toml")):
                    found[p.stem] = Entry(p.stem, p, ro)  # shipped wins a clash
        return [found[k] for k in sorted(found)]

    def find(self, name: str) -> Entry | None:
        """The file of exactly this name, or None."""
        if not NAME.fullmatch(name):
            return None
        for folder, ro in ((self.shipped, True), (self.user, False)):
            p = folder / f"{name}.toml"
            if p.is_file() and p.stem == name:  # the stem: a case-blind file system
                return Entry(name, p, ro)
        return None

    def same_without_case(self, name: str) -> Entry | None:
        """An existing file whose name equals ``name`` without case (shipped first)."""
        key = name.casefold()
        for folder, ro in ((self.shipped, True), (self.user, False)):
            if folder.is_dir():
                for p in sorted(folder.glob("*.toml")):
                    if p.stem.casefold() == key:
                        return Entry(p.stem, p, ro)
        return None

    def raw(self, name: str) -> tuple[Entry, dict[str, Any]]:
        """The parsed TOML of a file (not validated). KeyError if missing."""
        entry = self.find(name)
        if entry is None:
            raise KeyError(name)
        try:
            data = tomllib.loads(entry.path.read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise self.error(
                str(entry.path), [Problem("toml", str(entry.path), f"cannot read: {exc}")]
            ) from None
        return entry, data

    def load(self, name: str) -> D:
        """A file by name, validated. KeyError if missing."""
        entry, data = self.raw(name)
        return self.parse(data, str(entry.path))

    def check_name(self, name: str) -> None:
        """Refuse a name that breaks NAME_RULE (422), the whole string checked."""
        check_name(name, self.noun, self.error)

    def save(self, name: str, item: D, replace: bool) -> bool:
        """Write a user file; True if it replaced one. Raises ReadOnly for a shipped
        name when ``replace``, Exists when the name is taken (``replace`` false, or shipped),
        or differs only in case from an existing one."""
        self.check_name(name)
        entry = self.find(name)
        if entry is not None and entry.read_only:
            raise ReadOnly(name) if replace else self._exists(name, name, True)
        if entry is not None and not replace:
            raise self._exists(name, name, False)
        other = self.same_without_case(name)
        if other is not None and other.name != name:
            raise self._exists(name, other.name, other.read_only)
        self.user.mkdir(parents=True, exist_ok=True)
        path = self.user / f"{name}.toml"
        tmp = path.with_suffix(".toml.tmp")
        tmp.write_text(item.to_toml(), encoding="utf-8")
        tmp.replace(path)  # atomic: a reader never sees half a file
        return entry is not None

    def _exists(self, name: str, existing: str, shipped: bool) -> Exists:
        return Exists(name, existing, shipped, self.noun, self.route)

    def delete(self, name: str) -> None:
        entry = self.find(name)
        if entry is None:
            raise KeyError(name)
        if entry.read_only:
            raise ReadOnly(name)
        entry.path.unlink()


class Library(Shelf[Scenario]):
    """Scenario files by name (see :class:`Shelf`)."""

    def parse(self, data: Mapping[str, Any], source: str) -> Scenario:
        """A scenario file's document (``source`` its path): a trace file it names is read
        from the file's folder, as server.scenario.load reads it."""
        return Scenario.parse(inline_trace(dict(data), Path(source).parent, source), source)

    def load(self, name: str, overrides: Mapping[str, Any] | None = None) -> Scenario:
        """A scenario by name, with overrides, validated. KeyError if missing. The file's own
        trace file is inlined before the overrides, which come over the API: one naming a
        file is refused (channel.trace), as any API body naming one is."""
        entry, data = self.raw(name)
        source = str(entry.path)
        data = inline_trace(data, entry.path.parent, source)
        return Scenario.parse(apply_overrides(data, overrides or {}), source=source)


def check_name(
    name: str, noun: str = "scenario", error: type[ScenarioError] = ScenarioError
) -> None:
    """Refuse a name that breaks NAME_RULE (422, as ``error``), the whole string checked."""
    if not NAME.fullmatch(name):
        raise error("name", [Problem("name", name, f"a {noun} name is {NAME_RULE}")])
