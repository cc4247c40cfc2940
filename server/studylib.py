"""The studies a server offers: shipped ones (read-only) and the user's (writable).

The same shelf as the scenarios' (server/library.py: names matched in full and compared
without case, shipped files read-only with 403, a taken name 409, user files written as the
TOML of ``Study.to_toml``), holding study files validated by ``server.study.load_study``
against the server's scenarios. Shipped studies come from the repository's ``studies/``
(:data:`SHIPPED_STUDIES`); user studies from the server's data folder (``hrn serve
--studies DIR``).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

from server.library import Shelf
from server.scenario import ScenarioError
from server.study import Scenarios, Study, StudyError, load_study

#: The repository's shipped studies (read-only through the server).
SHIPPED_STUDIES = Path(__file__).resolve().parents[1] / "studies"


class StudyLibrary(Shelf[Study]):
    """Study files by name.

    Parameters
    ----------
    shipped : Path
        Read-only folder (may be missing: then there are no shipped studies).
    user : Path
        Writable folder, created on the first write.
    scenarios : callable
        Resolves a condition's scenario name (``Library.load``): KeyError, NotFound or
        ScenarioError when it cannot.
    """

    noun: ClassVar[str] = "study"
    route: ClassVar[str] = "/api/studies"
    error: ClassVar[type[ScenarioError]] = StudyError

    def __init__(self, shipped: Path, user: Path, scenarios: Scenarios) -> None:
        super().__init__(shipped, user)
        self.scenarios = scenarios

    def parse(self, data: Mapping[str, Any] | str, source: str) -> Study:
        """A study document (a dict, or TOML text), validated against the scenarios."""
        return load_study(data, source, self.scenarios)
