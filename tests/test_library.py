"""The scenario library: names matched in full, compared without case, shipped read-only."""

from __future__ import annotations

from pathlib import Path

import pytest

from server.errors import Conflict
from server.library import Exists, Library, ReadOnly, Shelf, check_name
from server.scenario import Scenario, ScenarioError
from tests.servers import write_fast


@pytest.fixture
def library(tmp_path: Path) -> Library:
    write_fast(tmp_path / "shipped", "paper-delay")
    return Library(tmp_path / "shipped", tmp_path / "user")


@pytest.mark.parametrize("name", ["paper-delay\n", "mine\n", "a b", "-x", "", "x" * 65, "a/b"])
def test_a_name_is_matched_in_full(name: str) -> None:
    with pytest.raises(ScenarioError) as info:
        check_name(name)
    assert info.value.problems[0].field == "name"


def test_a_name_with_a_trailing_newline_is_not_the_shipped_one(library: Library) -> None:
    assert library.find("paper-delay") is not None
    assert library.find("paper-delay\n") is None
    with pytest.raises(ScenarioError):
        library.save("paper-delay\n", Scenario(), replace=False)
    assert not library.user.exists()


def test_a_name_that_differs_only_in_case_from_a_shipped_one_is_refused(
    library: Library,
) -> None:
    for replace in (False, True):
        with pytest.raises(Exists) as info:
            library.save("Paper-Delay", Scenario(), replace=replace)
        assert isinstance(info.value, Conflict) and info.value.status == 409
        assert "'paper-delay'" in str(info.value) and "only in case" in str(info.value)
    assert not library.user.exists()


def test_a_name_that_differs_only_in_case_from_a_user_one_is_refused(library: Library) -> None:
    assert library.save("mine", Scenario(), replace=False) is False
    with pytest.raises(Exists) as info:
        library.save("MINE", Scenario(), replace=True)
    assert "'mine'" in str(info.value)
    assert library.save("mine", Scenario(), replace=True) is True  # the same name replaces
    assert sorted(p.name for p in library.user.iterdir()) == ["mine.toml"]


def test_shipped_names_are_read_only_or_taken(library: Library) -> None:
    with pytest.raises(ReadOnly) as ro:
        library.save("paper-delay", Scenario(), replace=True)
    assert ro.value.status == 403
    with pytest.raises(Exists) as taken:
        library.save("paper-delay", Scenario(), replace=False)
    assert taken.value.status == 409 and "shipped" in str(taken.value)
    with pytest.raises(ReadOnly):
        library.delete("paper-delay")


def test_a_bad_name_is_named_with_its_value_and_the_rule() -> None:
    with pytest.raises(ScenarioError) as info:
        check_name("a b")
    assert info.value.source == "name" and info.value.problems[0].value == "a b"
    assert info.value.problems[0].message.startswith("a scenario name is 1-64 letters")


def test_the_errors_name_scenarios_by_default() -> None:
    assert str(Exists("x", "x", shipped=False)) == (
        "a scenario named 'x' exists; PUT /api/scenarios/x replaces it"
    )
    assert ReadOnly("paper-delay").name == "paper-delay"


def test_user_scenarios_are_writable_entries_and_load_with_their_path(
    tmp_path: Path, library: Library
) -> None:
    nested = Library(library.shipped, tmp_path / "deep" / "er" / "user")
    assert nested.save("mine", Scenario(), replace=False) is False  # parents made
    assert [(e.name, e.read_only) for e in nested.entries()] == [
        ("mine", False),
        ("paper-delay", True),
    ]
    with pytest.raises(Exists) as info:
        nested.save("mine", Scenario(), replace=False)
    assert info.value.shipped is False and info.value.existing == "mine"
    broken = nested.user / "broken.toml"
    broken.write_text("[sim]\ndt = -1\n", encoding="utf-8")
    for load in (nested.load, lambda n: nested.parse(nested.raw(n)[1], str(broken))):
        with pytest.raises(ScenarioError) as err:
            load("broken")
        assert err.value.source == str(broken)
    broken.write_text("[sim\n", encoding="utf-8")
    with pytest.raises(ScenarioError) as err:
        nested.raw("broken")
    assert err.value.problems[0].value == str(broken)
    for missing in (nested.raw, nested.delete, nested.load):
        with pytest.raises(KeyError) as gone:
            missing("nobody")
        assert gone.value.args == ("nobody",)
    with pytest.raises(ReadOnly) as ro:
        nested.delete("paper-delay")
    assert ro.value.name == "paper-delay"


def test_every_shipped_scenario_is_offered_valid_by_the_servers_library(tmp_path: Path) -> None:
    shipped = Path(__file__).resolve().parent.parent / "scenarios"
    lib = Library(shipped, tmp_path / "user")
    names = [e.name for e in lib.entries()]
    assert {"lossy-link", "varying-delay"} <= set(names)
    for name in names:
        assert lib.load(name).name == name


def test_a_scenario_file_reads_its_trace_file_and_an_override_cannot(library: Library) -> None:
    library.user.mkdir(parents=True)
    (library.user / "lab.csv").write_text("t,delay\n0,0.2\n")
    (library.user / "traced.toml").write_text(
        '[channel]\ndelay_model = "trace"\ntrace = "lab.csv"\n'
    )
    want = [(0.0, 0.2)]
    assert library.load("traced").channel.trace == want
    assert Shelf.load(library, "traced").channel.trace == want
    with pytest.raises(ScenarioError) as exc:
        library.load("traced", {"channel.trace": "lab.csv"})
    assert [p.field for p in exc.value.problems] == ["channel.trace"]
    assert "give the rows inline" in exc.value.problems[0].message
