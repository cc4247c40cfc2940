"""``hrn serve`` and ``hrn operate`` in the test process: the options reach the server's
settings and uvicorn's configuration, the start-up lines, the first signal's halt of real
robots, the testbed's console log, and ``operate``'s arguments."""

from __future__ import annotations

import argparse
import ctypes
import errno
import io
import logging
import os
import signal
import sys
import threading
import types
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import uvicorn

from server.api import app as app_module
from server.api import commands
from server.api.deps import Settings
from server.api.readahead import ReadAhead
from server.cli import main


@pytest.fixture
def console() -> Iterator[logging.Logger]:
    """The ``server`` logger, put back as it was (log_to_console changes it)."""
    logger = logging.getLogger("server")
    saved = (list(logger.handlers), logger.propagate, logger.level)
    interval = sys.getswitchinterval()
    try:
        yield logger
    finally:
        logger.handlers, logger.propagate = saved[0], saved[1]
        logger.setLevel(saved[2])
        sys.setswitchinterval(interval)


@pytest.fixture
def made(monkeypatch: pytest.MonkeyPatch) -> list[Settings]:
    """The Settings of each app ``hrn serve`` makes."""
    settings: list[Settings] = []
    create = app_module.create_app

    def recording(s: Settings | None = None) -> Any:
        assert s is not None
        settings.append(s)
        return create(s)

    monkeypatch.setattr(app_module, "create_app", recording)
    return settings


@pytest.fixture
def served(monkeypatch: pytest.MonkeyPatch) -> list[uvicorn.Server]:
    """``hrn serve``'s uvicorn servers, which record instead of serving."""
    started: list[uvicorn.Server] = []
    frozen: list[int] = []

    def run(self: uvicorn.Server, sockets: Any = None) -> None:
        assert frozen, "the objects built before serving are frozen first"
        started.append(self)

    monkeypatch.setattr(uvicorn.Server, "run", run)
    # The test process keeps its own priority and its garbage collector.
    monkeypatch.setattr(commands, "serve_first", lambda: "nice -5 (as the test says)")
    monkeypatch.setattr(commands.gc, "freeze", lambda: frozen.append(1))
    for name in (
        "HRN_TOKEN",
        "HRN_HOST",
        "HRN_PORT",
        "HRN_PUBLIC_URL",
        "HRN_ALLOWED_HOSTS",
        "HRN_WORKERS",
        "HRN_MAX_TRIALS",
        "HRN_FANOUT",
    ):
        monkeypatch.delenv(name, raising=False)
    return started


def test_serve_builds_the_server_its_options_describe(
    tmp_path: Path,
    served: list[uvicorn.Server],
    made: list[Settings],
    console: logging.Logger,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("HRN_TOKEN", "tok")
    args = [
        "serve",
        "--host",
        "127.0.0.2",
        "--port",
        "8123",
        "--scenarios",
        str(tmp_path / "user"),
        "--studies",
        str(tmp_path / "studies"),
        "--db",
        str(tmp_path / "x.db"),
        "--shipped",
        str(tmp_path / "shipped"),
        "--allowed-host",
        "lab.local",
        "--allowed-host",
        "lab2.local",
        "--log-level",
        "warning",
        "--workers",
        "3",
        "--max-trials",
        "7",
    ]
    assert main(args) == 0
    (server,) = served
    config: Any = server.config
    assert (config.host, config.port, config.ws, config.lifespan) == (
        "127.0.0.2",
        8123,
        ReadAhead,
        "on",
    )
    assert config.ws_per_message_deflate is False and config.log_level == "warning"
    (s,) = made
    assert (s.host, s.port, s.db, s.scenarios, s.shipped, s.token) == (
        "127.0.0.2",
        8123,
        tmp_path / "x.db",
        tmp_path / "user",
        tmp_path / "shipped",
        "tok",
    )
    assert s.allowed_hosts == ("lab.local", "lab2.local") and s.public_url is None
    assert s.studies == tmp_path / "studies"
    assert (s.workers, s.max_trials) == (3, 7)
    out = capsys.readouterr().out
    assert out == (
        f"hrn serve: http://127.0.0.2:8123  (database {tmp_path / 'x.db'}, user scenarios "
        f"{tmp_path / 'user'}, user studies {tmp_path / 'studies'})\n"
        "  experimenter page: http://127.0.0.2:8123/experimenter?token=tok\n"
        "  API docs:          http://127.0.0.2:8123/docs\n"
        "  experimenter token (Authorization: Bearer ...): tok\n"
        "  scheduling: nice -5 (as the test says)\n"
    )
    assert sys.getswitchinterval() == pytest.approx(0.0005)


def test_serve_first_asks_for_serve_nice_and_says_what_it_got(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    asked: list[tuple[int, int, int]] = []

    def setpriority(which: int, who: int, prio: int) -> None:
        asked.append((which, who, prio))

    monkeypatch.setattr(commands.os, "setpriority", setpriority)
    sliced: list[tuple[float, int]] = []
    monkeypatch.setattr(commands, "ask_slice", lambda s, n: sliced.append((s, n)))
    said = commands.serve_first()
    assert said.startswith(f"nice {commands.SERVE_NICE}, 0.3 ms slices ")
    assert asked == [(commands.os.PRIO_PROCESS, 0, commands.SERVE_NICE)]
    assert sliced == [(commands.SERVE_SLICE, commands.SERVE_NICE)]
    assert commands.SERVE_NICE < 0
    monkeypatch.setattr(commands, "ask_slice", lambda s, n: "Operation not permitted")
    said = commands.serve_first()
    assert said.startswith(f"nice {commands.SERVE_NICE}, default slices (Operation not permitted)")

    def refused(which: int, who: int, prio: int) -> None:
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(commands.os, "setpriority", refused)
    said = commands.serve_first()
    assert said.startswith("ordinary priority") and "Permission denied" in said


def test_ask_slice_says_where_there_is_no_sched_setattr(monkeypatch: pytest.MonkeyPatch) -> None:
    machine = os.uname().machine
    monkeypatch.setattr(commands, "sys", types.SimpleNamespace(platform="darwin"))
    assert commands.ask_slice(300e-6, 0) == f"no sched_setattr on darwin {machine}"
    monkeypatch.setattr(commands, "sys", types.SimpleNamespace(platform="linux"))
    monkeypatch.setattr(commands, "_SCHED_SETATTR", {})
    assert commands.ask_slice(300e-6, 0) == f"no sched_setattr on linux {machine}"


@pytest.mark.skipif(sys.platform != "linux", reason="the syscall(2) of Linux's libc")
def test_a_refused_slice_is_the_kernels_reason(monkeypatch: pytest.MonkeyPatch) -> None:
    # A syscall number no kernel has: refused with ENOSYS, whose text is the answer.
    monkeypatch.setattr(commands, "_SCHED_SETATTR", {os.uname().machine: 100_000})
    ctypes.set_errno(0)  # ctypes' own copy, which an earlier refusal in this thread left set
    assert commands.ask_slice(300e-6, 0) == os.strerror(errno.ENOSYS)


def _sched_getattr(tid: int) -> commands._SchedAttr:
    attr = commands._SchedAttr()
    libc = ctypes.CDLL(None, use_errno=True)
    number = {"x86_64": 315, "aarch64": 275}[os.uname().machine]
    assert libc.syscall(number, tid, ctypes.byref(attr), ctypes.sizeof(attr), 0) == 0
    return attr


@pytest.mark.skipif(
    sys.platform != "linux" or os.uname().machine not in commands._SCHED_SETATTR,
    reason="sched_setattr is Linux's (x86_64, aarch64)",
)
def test_ask_slice_sets_the_calling_threads_slice_and_keeps_its_nice() -> None:
    """In a thread of its own (the test's process keeps its scheduling): the slice and the
    nice asked for are what the kernel then reports."""
    got: list[tuple[str | None, int, int, int]] = []

    def run() -> None:
        nice = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        lower = min(nice + 1, 19)  # lowering a priority is always allowed
        why = commands.ask_slice(500e-6, lower)
        attr = _sched_getattr(0)
        got.append((why, attr.sched_runtime, attr.sched_nice - lower, attr.sched_policy))

    thread = threading.Thread(target=run)
    thread.start()
    thread.join(10)
    ((why, runtime, off, policy),) = got
    assert why is None and off == 0 and policy == 0
    # Kernels before 6.12 keep no slice of their own for an ordinary thread.
    major, minor = (int(x) for x in os.uname().release.split(".")[:2])
    assert runtime == 500_000 or (major, minor) < (6, 12)


def test_serve_links_start_at_the_public_url(
    served: list[uvicorn.Server],
    made: list[Settings],
    console: logging.Logger,
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["serve", "--public-url", "https://lab.example/HRNX/"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("hrn serve: https://lab.example/HRNX  (database ")
    assert "  experimenter page: https://lab.example/HRNX/experimenter?token=" in out
    (s,) = made
    assert s.public_url == "https://lab.example/HRNX/" and s.allowed_hosts == ()
    assert served[0].config.log_level == "info"  # the default
    assert len(s.token) == 48  # a fresh random one: 24 bytes, hex


def test_serve_refuses_a_bad_setting_before_it_starts(
    served: list[uvicorn.Server],
    console: logging.Logger,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("HRN_PORT", "eighty")
    assert main(["serve"]) == 2
    assert capsys.readouterr().err == "error: HRN_PORT='eighty': expected int\n"
    assert served == []
    with pytest.raises(SystemExit) as usage:
        main(["serve", "--port", "eighty"])
    assert usage.value.code == 2


@pytest.mark.parametrize(
    ("args", "env", "said"),
    [
        (["--workers", "-1"], {}, "workers (--workers, HRN_WORKERS) = -1: expected 0"),
        (["--max-trials", "0"], {}, "max_trials (--max-trials, HRN_MAX_TRIALS) = 0: expected a"),
        ([], {"HRN_WORKERS": "many"}, "HRN_WORKERS='many': expected int"),
        ([], {"HRN_MAX_TRIALS": "-3"}, "max_trials (--max-trials, HRN_MAX_TRIALS) = -3"),
    ],
)
def test_serve_refuses_a_bad_worker_count_or_trial_limit(
    args: list[str],
    env: dict[str, str],
    said: str,
    served: list[uvicorn.Server],
    console: logging.Logger,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    assert main(["serve", *args]) == 2
    assert capsys.readouterr().err.startswith(f"error: {said}")
    assert served == []


def test_serve_options_win_over_the_worker_and_trial_environment(
    served: list[uvicorn.Server],
    made: list[Settings],
    console: logging.Logger,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("HRN_WORKERS", "0")
    monkeypatch.setenv("HRN_MAX_TRIALS", "9")
    assert main(["serve", "--max-trials", "2"]) == 0
    assert (made[0].workers, made[0].max_trials) == (0, 2)


def test_serve_fanout_option_reaches_the_settings_over_the_environment(
    served: list[uvicorn.Server],
    made: list[Settings],
    console: logging.Logger,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("HRN_FANOUT", "loop")
    assert main(["serve", "--fanout", "process"]) == 0
    assert main(["serve"]) == 0
    assert [s.fanout for s in made] == ["process", "loop"]


def test_serve_keeps_the_collector_off_the_trials_objects_an_app_by_default_does_not(
    served: list[uvicorn.Server],
    made: list[Settings],
    console: logging.Logger,
) -> None:
    assert main(["serve"]) == 0
    assert made[0].collector is True  # hrn serve: server.collector's rule
    assert Settings(token="t").collector is False  # an in-process app (a test's) leaves it


def test_the_start_up_lines_are_flushed_before_the_server_runs(
    served: list[uvicorn.Server],
    console: logging.Logger,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Through a pipe (a lab's service log), the token must show before uvicorn runs,
    not when a buffer fills."""

    class Pipe(io.StringIO):
        flushed = ""

        def flush(self) -> None:
            self.flushed = self.getvalue()

    out = Pipe()
    seen: list[str] = []
    monkeypatch.setattr(sys, "stdout", out)
    monkeypatch.setattr(uvicorn.Server, "run", lambda self, sockets=None: seen.append(out.flushed))
    assert main(["serve"]) == 0
    (flushed,) = seen
    assert "  experimenter token (Authorization: Bearer ...): " in flushed
    assert flushed.endswith("  scheduling: nice -5 (as the test says)\n")


def test_the_first_signal_halts_the_robots_and_the_second_does_not_again(
    served: list[uvicorn.Server], console: logging.Logger, monkeypatch: pytest.MonkeyPatch
) -> None:
    halted: list[Any] = []
    monkeypatch.setattr(app_module, "halt_robots_soon", halted.append)
    assert main(["serve"]) == 0
    (server,) = served
    server.handle_exit(signal.SIGINT, None)
    assert halted == [server.config.app] and server.should_exit
    server.handle_exit(signal.SIGTERM, None)
    assert halted == [server.config.app]  # once: the shutdown is under way


@pytest.mark.parametrize(
    ("level", "expected"),
    [
        ("info", logging.INFO),
        ("warning", logging.WARNING),
        ("verbose", logging.DEBUG),  # a name logging does not know: everything
    ],
)
def test_the_testbed_logs_to_the_console_at_uvicorns_level(
    console: logging.Logger, level: str, expected: int, capsys: pytest.CaptureFixture[str]
) -> None:
    commands.log_to_console(level)
    assert console.level == expected and console.propagate is False
    (handler,) = console.handlers
    assert isinstance(handler, logging.StreamHandler)
    logging.getLogger("server.trial").warning("trial %s: paused", "t1")
    err = capsys.readouterr().err
    assert err.endswith("server.trial: trial t1: paused\n") and "WARNING" in err


def test_operate_hands_its_arguments_to_the_client(monkeypatch: pytest.MonkeyPatch) -> None:
    from server import client

    got: list[tuple[Any, ...]] = []
    monkeypatch.setattr(client, "main", lambda *a: got.append(a) or 3)
    url = "http://127.0.0.1:8000/?trial=t&token=x"
    assert main(["operate", url]) == 3
    given = ["--operator", "proportional:gain=0.5", "--duration", "2.5", "--json"]
    assert main(["operate", url, *given, "--answers", '{"mental": 30}']) == 3
    # No --operator: the client picks (a trial: proportional; a session: each condition's).
    assert got == [
        (url, None, None, False, None),
        (url, "proportional:gain=0.5", 2.5, True, '{"mental": 30}'),
    ]


DOCS = Path(__file__).resolve().parent.parent / "docs" / "server.md"


def _options_table() -> list[tuple[str, str, str, str]]:
    """docs/server.md's table of ``hrn serve`` options: (option, placeholder, environment
    variable, default) for each row that names an option."""
    rows = []
    for line in DOCS.read_text(encoding="utf-8").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 3 and cells[0].startswith("`--"):
            option, _, placeholder = cells[0].split("`")[1].partition(" ")
            env = cells[1].split("`")[1]
            default = cells[2].replace("`", "")
            rows.append((option, placeholder, env, default))
    return rows


def _help(args: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as done:
        main([*args, "--help"])
    assert done.value.code == 0
    return " ".join(capsys.readouterr().out.split())  # argparse wraps lines


def test_serve_help_says_what_the_docs_table_says(capsys: pytest.CaptureFixture[str]) -> None:
    table = _options_table()
    assert [row[0] for row in table] == [
        "--host",
        "--port",
        "--scenarios",
        "--studies",
        "--db",
        "--shipped",
        "--public-url",
        "--allowed-host",
        "--workers",
        "--max-trials",
        "--fanout",
    ]
    text = _help(["serve"], capsys)
    for option, placeholder, env, default in table:
        assert option in text and env in text, option
        if len(placeholder) > 1:  # the docs spell out DIR, FILE, URL, HOST; H and P stand in
            assert f"{option} {placeholder}" in text, option
        if default != "none":
            assert f"default {default}" in text, (option, default)
    assert "the experimenter token comes from HRN_TOKEN" in text
    assert "--log-level LOG_LEVEL uvicorn log level (default info)" in text
    assert (
        "--fanout {process,loop} who writes the observers' frames: the server's event loop "
        "(loop) or a fan-out process (process)"
    ) in text


def test_every_option_of_serve_and_operate_says_what_it_is() -> None:
    from server.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name in ("serve", "operate"):
        command = sub.choices[name]
        assert command.description, name
        for action in command._actions:
            assert action.help, (name, action.dest)
    helps = {c.dest: c.help for c in sub._choices_actions}
    assert helps["serve"] and helps["operate"]


def test_operate_help_names_its_url_and_model(capsys: pytest.CaptureFixture[str]) -> None:
    text = _help(["operate"], capsys)
    assert "url the trial's participant_url (or its ws:// URL), or a study session's link" in text
    assert "--operator MODEL operator model, e.g. proportional:gain=0.5" in text
    assert "(default: for a trial proportional; for a session each condition's operator)" in text
    assert "--answers FILE_OR_JSON" in text
    assert "--duration DURATION" in text and "--json" in text


def test_a_second_sigint_forces_the_exit(
    served: list[uvicorn.Server], console: logging.Logger, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(app_module, "halt_robots_soon", lambda app: None)
    assert main(["serve"]) == 0
    (server,) = served
    server.handle_exit(signal.SIGINT, None)
    assert not server.force_exit
    server.handle_exit(signal.SIGINT, None)
    assert server.force_exit  # uvicorn's rule, kept: the second Ctrl-C does not wait


#: What ``hrn serve --help`` and ``hrn operate --help`` say of each option, in full (the
#: user's only documentation at the prompt; docs/server.md's table says it shorter).
SERVE_HELP = {
    "--host": "interface to listen on (HRN_HOST; default 127.0.0.1)",
    "--port": "port (HRN_PORT; default 8000)",
    "--db": "SQLite trial database (HRN_DB; default ~/.local/share/hrn-testbed/hrn.db)",
    "--public-url": "where browsers reach the server, e.g. https://lab.example/hrn: every link "
    "(participant_url...) is built on it (HRN_PUBLIC_URL; default: the request's Host when "
    "allowed, else the bind address)",
    "--allowed-host": "a host name whose Host header links may use and whose pages may open "
    "websockets, beside the bind address, localhost and 127.0.0.1 (repeatable; "
    "HRN_ALLOWED_HOSTS, comma-separated)",
    "--workers": "worker processes that step the trials (HRN_WORKERS; default one per core; "
    "0: every trial in the server's own process, for debugging)",
    "--max-trials": "how many trials may run or be paused at once; starting one more answers "
    "503 (HRN_MAX_TRIALS; default measured at start-up, see docs/server.md)",
}
OPERATE_HELP = {
    "url": "the trial's participant_url (or its ws:// URL), or a study session's link "
    "(?session=ID&token=T): then the whole session is walked",
    "--answers": "a session's questionnaire answers: a JSON object from item name to value, "
    "or a file holding one (default: every item at its midpoint)",
    "--duration": "give up after this many seconds",
    "--json": "print the report as JSON",
}


def test_serve_and_operate_say_what_they_do_and_each_option_in_full() -> None:
    from server.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    helps = {c.dest: c.help for c in sub._choices_actions}
    assert helps["serve"] == "run the live server (REST, websocket, web pages)"
    assert helps["operate"] == "drive a live trial with an operator model over the websocket"
    serve, operate = sub.choices["serve"], sub.choices["operate"]
    assert serve.description == (
        "Run the live server. Every option also has an environment variable; the "
        "experimenter token comes from HRN_TOKEN or is generated and printed."
    )
    assert operate.description == (
        "Join a trial as its participant, answer every frame with an operator model's "
        "command, and report the command-to-frame round trip. With a study session's link, "
        "walk the whole session as a participant would (consent, every step, each trial, "
        "the answers), marked scripted; one JSON line per step."
    )
    for command, expected in ((serve, SERVE_HELP), (operate, OPERATE_HELP)):
        said = {(a.option_strings or [a.dest])[0]: a for a in command._actions}
        for option, text in expected.items():
            assert said[option].help == text, option
    said = {(a.option_strings or [a.dest])[0]: a for a in serve._actions}
    assert said["--workers"].metavar == said["--max-trials"].metavar == "N"
