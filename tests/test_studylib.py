"""The study library (server/studylib.py): the scenario library's rules, for study files."""

from __future__ import annotations

from pathlib import Path

import pytest

from server.errors import Conflict, Forbidden
from server.library import Exists, Library, ReadOnly
from server.study import Study, StudyError, load_study
from server.studylib import SHIPPED_STUDIES, StudyLibrary

ROOT = Path(__file__).resolve().parent.parent
DOC = {
    "name": "mine",
    "title": "Mine",
    "consent": "Agree?",
    "conditions": [{"name": "a", "scenario": "paper-delay"}],
}


@pytest.fixture
def scenarios(tmp_path: Path) -> Library:
    return Library(ROOT / "scenarios", tmp_path / "scenarios")


@pytest.fixture
def studies(tmp_path: Path, scenarios: Library) -> StudyLibrary:
    return StudyLibrary(SHIPPED_STUDIES, tmp_path / "studies", scenarios.load)


@pytest.fixture
def mine(scenarios: Library) -> Study:
    return load_study(DOC, "mine", scenarios.load)


def test_the_shipped_studies_are_the_repositorys_and_every_one_loads(
    studies: StudyLibrary,
) -> None:
    assert SHIPPED_STUDIES == ROOT / "studies"
    names = [e.name for e in studies.entries()]
    assert {"paper-replication", "delay-levels"} <= set(names)
    for e in studies.entries():
        assert e.read_only and e.path.parent == SHIPPED_STUDIES
        study = studies.load(e.name)
        assert study.name == e.name  # a shipped file's name is its stem


def test_a_user_study_is_saved_as_toml_and_loads_back(studies: StudyLibrary, mine: Study) -> None:
    assert studies.save("mine", mine, replace=False) is False
    path = studies.user / "mine.toml"
    assert path.read_text(encoding="utf-8") == mine.to_toml()
    assert studies.load("mine") == mine
    entry = studies.find("mine")
    assert entry is not None and not entry.read_only
    shipped = sorted(p.stem for p in SHIPPED_STUDIES.glob("*.toml"))
    assert [e.name for e in studies.entries()] == sorted(["mine", *shipped])
    found, raw = studies.raw("mine")
    assert found.path == path and raw["title"] == "Mine"
    assert studies.save("mine", mine, replace=True) is True
    assert sorted(p.name for p in studies.user.iterdir()) == ["mine.toml"]  # no .tmp left
    studies.delete("mine")
    assert studies.find("mine") is None
    with pytest.raises(KeyError):
        studies.delete("mine")
    with pytest.raises(KeyError):
        studies.load("mine")


def test_shipped_studies_are_read_only_or_taken(studies: StudyLibrary, mine: Study) -> None:
    with pytest.raises(ReadOnly) as ro:
        studies.save("paper-replication", mine, replace=True)
    assert isinstance(ro.value, Forbidden) and ro.value.status == 403
    assert "'paper-replication' is shipped with hrn-testbed and read-only" in str(ro.value)
    with pytest.raises(Exists) as taken:
        studies.save("paper-replication", mine, replace=False)
    assert (
        str(taken.value) == "a shipped study named 'paper-replication' exists; choose another name"
    )
    with pytest.raises(ReadOnly):
        studies.delete("paper-replication")
    assert not studies.user.exists()


def test_names_are_compared_without_case_and_the_messages_say_study(
    studies: StudyLibrary, mine: Study
) -> None:
    with pytest.raises(Exists) as info:
        studies.save("Paper-Replication", mine, replace=True)
    assert isinstance(info.value, Conflict) and info.value.status == 409
    assert str(info.value) == (
        "'Paper-Replication' differs only in case from a shipped study named "
        "'paper-replication'; names are compared without case: choose another name"
    )
    studies.save("mine", mine, replace=False)
    with pytest.raises(Exists) as info:
        studies.save("mine", mine, replace=False)
    assert str(info.value) == "a study named 'mine' exists; PUT /api/studies/mine replaces it"
    with pytest.raises(Exists) as info:
        studies.save("MINE", mine, replace=True)
    assert str(info.value) == (
        "'MINE' differs only in case from a study named 'mine'; names are compared without "
        "case: choose another name, or use 'mine'"
    )
    assert studies.same_without_case("MINE") == studies.find("mine")
    assert studies.same_without_case("nobody") is None


@pytest.mark.parametrize("name", ["mine\n", "a b", "-x", "", "x" * 65, "a/b"])
def test_a_bad_name_is_a_study_error(studies: StudyLibrary, mine: Study, name: str) -> None:
    with pytest.raises(StudyError) as info:
        studies.save(name, mine, replace=False)
    assert [p.field for p in info.value.problems] == ["name"]
    assert info.value.source == "name" and info.value.problems[0].value == name
    assert info.value.problems[0].message.startswith("a study name is 1-64 letters")
    assert studies.find(name) is None
    assert not studies.user.exists()


def test_a_broken_user_file_is_a_study_error_naming_it(studies: StudyLibrary) -> None:
    studies.user.mkdir(parents=True)
    (studies.user / "broken.toml").write_text("name = \n", encoding="utf-8")
    (studies.user / "wrong.toml").write_text('name = "wrong"\n', encoding="utf-8")
    with pytest.raises(StudyError) as info:
        studies.load("broken")
    assert info.value.source.endswith("broken.toml")
    assert info.value.problems[0].field == "toml"
    assert info.value.problems[0].message.startswith("cannot read: ")
    with pytest.raises(StudyError) as info:
        studies.load("wrong")
    assert {"title", "consent", "conditions"} <= {p.field for p in info.value.problems}
    assert info.value.source == str(studies.user / "wrong.toml")


def test_a_study_is_checked_against_the_librarys_scenarios(
    tmp_path: Path, scenarios: Library, mine: Study
) -> None:
    studies = StudyLibrary(tmp_path / "none", tmp_path / "studies", scenarios.load)
    assert studies.entries() == []
    studies.save("mine", mine, replace=False)
    (tmp_path / "studies" / "mine.toml").write_text(
        mine.to_toml().replace('"paper-delay"', '"gone"'), encoding="utf-8"
    )
    with pytest.raises(StudyError) as info:
        studies.load("mine")
    assert [p.field for p in info.value.problems] == ["conditions[0].scenario"]
    parsed = studies.parse(mine.to_toml(), "text")  # TOML text parses too
    assert parsed == mine


def test_the_scenario_library_keeps_its_own_nouns(tmp_path: Path) -> None:
    lib = Library(ROOT / "scenarios", tmp_path / "user")
    with pytest.raises(Exists) as info:
        lib.save("paper-delay", lib.load("paper-delay"), replace=False)
    assert str(info.value) == "a shipped scenario named 'paper-delay' exists; choose another name"
    lib.save("mine", lib.load("paper-delay"), replace=False)
    with pytest.raises(Exists) as info:
        lib.save("mine", lib.load("paper-delay"), replace=False)
    assert "PUT /api/scenarios/mine replaces it" in str(info.value)
    assert lib.load("mine", {"sim.duration": 5}).sim.duration == 5.0
    assert lib.parse({"sim": {"duration": 7}}, "x").sim.duration == 7.0
