"""Server settings: where links point (--public-url, allowed Host headers, the bind address)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from server.api.deps import Settings, host_name
from server.cli import main
from tests.apps import in_process


@pytest.mark.parametrize(
    ("header", "name"),
    [("Lab.Example:8000", "lab.example"), ("[::1]:8000", "::1"), ("[::1]", "::1"), ("x", "x")],
)
def test_host_name_of_a_host_header(header: str, name: str) -> None:
    assert host_name(header) == name


def test_links_use_an_allowed_host_or_the_bind_address() -> None:
    s = Settings(host="127.0.0.1", port=8123, token="t")
    assert s.link_base("http", "localhost:8123") == "http://localhost:8123/"
    assert s.link_base("http", "127.0.0.1:9") == "http://127.0.0.1:9/"
    assert s.link_base("http", "evil.example") == "http://127.0.0.1:8123/"
    assert s.link_base("http", None) == "http://127.0.0.1:8123/"
    for forged in ("localhost:8123/evil?x=", "localhost@evil.example", "localhost:80:80"):
        assert s.link_base("http", forged) == "http://127.0.0.1:8123/", forged
    lab = Settings(host="0.0.0.0", port=80, token="t", allowed_hosts=("Lab.Local",))
    assert lab.link_base("http", "lab.local") == "http://lab.local/"
    assert lab.link_base("http", "0.0.0.0:80") == "http://127.0.0.1:80/"  # never a wildcard
    assert "0.0.0.0" not in lab.hosts() and "lab.local" in lab.hosts()
    v6 = Settings(host="::1", port=8000, token="t")
    assert v6.link_base("http", "evil") == "http://[::1]:8000/"


def test_the_public_url_wins_over_every_host() -> None:
    s = Settings(public_url="https://lab.example/hrn/", token="t")
    for header in (None, "localhost:8000", "evil.example"):
        assert s.link_base("http", header) == "https://lab.example/hrn/"
    assert "lab.example" in s.hosts()


@pytest.mark.parametrize("url", ["ftp://x", "lab.example", "https://", "https://x/?a=1"])
def test_a_public_url_that_is_no_http_url_is_refused(url: str) -> None:
    with pytest.raises(ValueError, match="expected http"):
        Settings(public_url=url, token="t")


def test_public_url_and_allowed_hosts_from_the_environment(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("HRN_PUBLIC_URL", "https://lab.example")
    monkeypatch.setenv("HRN_ALLOWED_HOSTS", "a.local, b.local")
    s = Settings.from_env()
    assert s.public_url == "https://lab.example"
    assert s.allowed_hosts == ("a.local", "b.local")
    assert Settings.from_env(allowed_hosts=("c",)).allowed_hosts == ("c",)


def test_hrn_serve_refuses_a_bad_public_url(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["serve", "--public-url", "ftp://lab", "--allowed-host", "x"]) == 2
    assert "expected http(s)://" in capsys.readouterr().err


@pytest.mark.parametrize("header", ["::1", "fe80::1", "[::1", "LAB.local"])
def test_a_host_header_without_a_port_is_its_name(header: str) -> None:
    assert host_name(header) == header.lower()


def test_the_allowed_hosts_are_the_loopback_names_the_bind_address_and_the_given_ones() -> None:
    assert Settings(host="127.0.0.1", token="t").hosts() == {"localhost", "127.0.0.1", "::1"}
    s = Settings(
        host="10.0.0.5",
        token="t",
        allowed_hosts=(" Lab.Local ", "[fe80::1]", " ", "Xen.lab"),
        public_url="http://Proxy.Example:8080/hrn",
    )
    assert s.hosts() == {
        "localhost",
        "127.0.0.1",
        "::1",
        "10.0.0.5",
        "lab.local",
        "fe80::1",
        "proxy.example",
        "xen.lab",
    }


def test_a_public_url_keeps_its_path_and_gets_one_slash() -> None:
    for url in ("http://lab.example/LAB-X", "http://lab.example/LAB-X/"):
        assert Settings(public_url=url, token="t").link_base("http", None) == (
            "http://lab.example/LAB-X/"
        )


def test_every_setting_comes_from_its_environment_variable(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    env = {
        "HRN_HOST": "10.0.0.5",
        "HRN_PORT": "8123",
        "HRN_SCENARIOS": str(tmp_path / "user"),
        "HRN_DB": str(tmp_path / "x.db"),
        "HRN_TOKEN": "from-env",
        "HRN_SHIPPED": str(tmp_path / "shipped"),
        "HRN_WEB": str(tmp_path / "web"),
        "HRN_PUBLIC_URL": "http://lab.example",
        "HRN_ALLOWED_HOSTS": "a,b",
    }
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    assert Settings.from_env() == Settings(
        host="10.0.0.5",
        port=8123,
        scenarios=tmp_path / "user",
        db=tmp_path / "x.db",
        token="from-env",
        shipped=tmp_path / "shipped",
        web=tmp_path / "web",
        public_url="http://lab.example",
        allowed_hosts=("a", "b"),
    )
    # what the command line gives wins; None means "not given"
    given = Settings.from_env(port=9000, token=None)
    assert given.port == 9000 and given.token == "from-env"


def test_a_setting_that_does_not_convert_is_named_with_what_was_expected(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("HRN_PORT", "eighty")
    with pytest.raises(ValueError) as err:
        Settings.from_env()
    assert str(err.value) == "HRN_PORT='eighty': expected int"
    assert err.value.__cause__ is None


def test_two_apps_in_one_process_never_share_a_trial(tmp_path: Path) -> None:
    with in_process(tmp_path / "a") as a, in_process(tmp_path / "b") as b:
        trial = a.create()
        assert [t["id"] for t in a.http.get("/api/trials").json()] == [trial["id"]]
        assert b.http.get("/api/trials").json() == []
        assert a.server is not b.server and a.server.settings.db != b.server.settings.db


def test_the_studies_folder_from_the_environment_and_the_command_line(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from server.api.commands import add_commands

    monkeypatch.setenv("HRN_STUDIES", str(tmp_path / "env"))
    assert Settings.from_env(token="t").studies == tmp_path / "env"
    assert Settings.from_env(token="t", studies=tmp_path / "cli").studies == tmp_path / "cli"
    monkeypatch.delenv("HRN_STUDIES")
    assert Settings.from_env(token="t").studies.name == "studies"
    parser = argparse.ArgumentParser()
    add_commands(parser.add_subparsers())
    args = parser.parse_args(["serve", "--studies", str(tmp_path / "s")])
    assert args.studies == tmp_path / "s"


def test_the_sweeps_folder_is_beside_the_database_unless_set(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.delenv("HRN_SWEEPS", raising=False)
    s = Settings.from_env(token="t", db=tmp_path / "d" / "hrn.db")
    assert s.sweeps is None and s.sweeps_folder() == tmp_path / "d" / "sweeps"
    monkeypatch.setenv("HRN_SWEEPS", str(tmp_path / "env"))
    s = Settings.from_env(token="t", db=tmp_path / "d" / "hrn.db")
    assert s.sweeps == s.sweeps_folder() == tmp_path / "env"


def test_the_scenario_resolver_loads_by_name_or_names_what_is_on_offer(tmp_path: Path) -> None:
    from server.api.deps import scenario_resolver
    from server.errors import NotFound
    from server.library import Library

    root = Path(__file__).resolve().parents[1]
    resolve = scenario_resolver(Library(root / "scenarios", tmp_path / "user"))
    assert resolve("paper-delay").channel.delay == 0.5
    with pytest.raises(NotFound) as err:
        resolve("nope")
    names = ", ".join(e.name for e in Library(root / "scenarios", tmp_path / "user").entries())
    assert str(err.value) == f"no scenario named 'nope'; available: {names}"
    assert "paper-delay" in names
    empty = scenario_resolver(Library(tmp_path / "none", tmp_path / "user2"))
    with pytest.raises(NotFound) as none:
        empty("paper-delay")
    assert str(none.value) == "no scenario named 'paper-delay'; available: none"


def test_workers_and_max_trials_default_to_the_cores_and_a_measurement(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("HRN_WORKERS", raising=False)
    monkeypatch.delenv("HRN_MAX_TRIALS", raising=False)
    s = Settings.from_env(token="t")
    assert (s.workers, s.max_trials) == (None, None)
    monkeypatch.setattr("os.cpu_count", lambda: 6)
    assert s.worker_count() == 6
    monkeypatch.setattr("os.cpu_count", lambda: None)
    assert s.worker_count() == 1
    assert Settings(workers=0, token="t").worker_count() == 0
    monkeypatch.setenv("HRN_WORKERS", "3")
    monkeypatch.setenv("HRN_MAX_TRIALS", "12")
    s = Settings.from_env()
    assert (s.workers, s.max_trials, s.worker_count()) == (3, 12, 3)
    assert Settings.from_env(workers=0, max_trials=1).workers == 0


@pytest.mark.parametrize("value", [-1, 1.5, True, "2"])
def test_a_worker_count_that_is_no_count_is_refused(value: object) -> None:
    with pytest.raises(ValueError) as info:
        Settings(workers=value, token="t")  # type: ignore[arg-type]
    assert str(info.value) == (
        f"workers (--workers, HRN_WORKERS) = {value!r}: expected 0 (every trial in the API "
        "process) or a positive number of worker processes"
    )


@pytest.mark.parametrize("value", [0, -2, 2.0, False])
def test_a_trial_limit_below_one_is_refused(value: object) -> None:
    with pytest.raises(ValueError) as info:
        Settings(max_trials=value, token="t")  # type: ignore[arg-type]
    assert str(info.value) == (
        f"max_trials (--max-trials, HRN_MAX_TRIALS) = {value!r}: expected a positive number "
        "of trials that may run at once (omit it to measure)"
    )


def test_the_fanout_comes_from_its_environment_variable_unless_given(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("HRN_FANOUT", raising=False)
    assert Settings.from_env(token="t").fanout == "process"  # the default
    monkeypatch.setenv("HRN_FANOUT", "loop")
    assert Settings.from_env(token="t").fanout == "loop"
    assert Settings.from_env(token="t", fanout="process").fanout == "process"


@pytest.mark.parametrize("value", ["thread", "", "LOOP"])
def test_a_fanout_that_is_neither_process_nor_loop_is_refused_naming_both(value: str) -> None:
    with pytest.raises(ValueError) as info:
        Settings(fanout=value, token="t")
    assert str(info.value) == (
        f"fanout (--fanout, HRN_FANOUT) = {value!r}: expected one of process, loop"
    )
