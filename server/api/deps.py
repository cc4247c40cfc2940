"""What every endpoint depends on: the server's settings and state, as ``Annotated`` aliases.

The state lives on ``app.state.server`` (made by the lifespan in ``app.py``), never in a
module global, so two apps (two tests) in one process never share a trial.
"""

from __future__ import annotations

import os
import re
import secrets
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated
from urllib.parse import urlsplit

from fastapi import Depends
from starlette.requests import HTTPConnection

from server.api.priority import Priority
from server.errors import NotFound
from server.fanout import Fanout
from server.library import Library
from server.recorder import Recorder
from server.registry import Trials
from server.scenario import Scenario
from server.sessions import Sessions
from server.studylib import StudyLibrary

#: The repository's shipped scenarios (read-only through the server).
SHIPPED = Path(__file__).resolve().parents[2] / "scenarios"
#: The repository's web pages.
WEB = Path(__file__).resolve().parents[2] / "web"
#: Where user data goes unless told otherwise (XDG_DATA_HOME, else ~/.local/share).
DATA = Path(os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share") / "hrn-testbed"


@dataclass(frozen=True)
class Settings:
    """How ``hrn serve`` runs. Every field has an environment variable (see ``from_env``)."""

    host: str = "127.0.0.1"
    port: int = 8000
    scenarios: Path = DATA / "scenarios"
    """Writable folder for user scenarios (``HRN_SCENARIOS``)."""
    studies: Path = DATA / "studies"
    """Writable folder for user studies (``HRN_STUDIES``); the shipped ones are the
    repository's ``studies/``."""
    db: Path = DATA / "hrn.db"
    """The SQLite trial database (``HRN_DB``)."""
    token: str = field(default_factory=lambda: secrets.token_hex(24))
    """The experimenter token (``HRN_TOKEN``); a fresh random one by default."""
    shipped: Path = SHIPPED
    """Read-only folder of shipped scenarios (``HRN_SHIPPED``)."""
    web: Path = WEB
    """The web pages (``HRN_WEB``)."""
    public_url: str | None = None
    """Where browsers reach this server (``HRN_PUBLIC_URL``, e.g. ``https://lab.example/hrn``):
    every link the server gives is built on it, and pages from it may open websockets."""
    sweeps: Path | None = None
    """Folder of the sweeps run on the server (``HRN_SWEEPS``); None: ``sweeps/`` beside
    the database (see ``sweeps_folder``)."""
    allowed_hosts: tuple[str, ...] = ()
    """Host names (beside the bind address, localhost, 127.0.0.1 and ::1) whose ``Host``
    header links may be built on and whose pages may open websockets
    (``HRN_ALLOWED_HOSTS``, comma-separated)."""
    collector: bool = False
    """Keep the garbage collector off the live trials' objects while any trial holds a place
    (``server.collector``): ``hrn serve`` sets it; a test's in-process app does not, since it
    would freeze the test process's objects too."""
    workers: int | None = None
    """Worker processes that step the trials (``HRN_WORKERS``, ``--workers``); None: one
    per core (``os.cpu_count()``); 0: every trial steps in the API process, as before."""
    max_trials: int | None = None
    """How many trials may run (or be paused) at once (``HRN_MAX_TRIALS``,
    ``--max-trials``); None: measured at start-up (``server.capacity``)."""
    fanout: str = "process"
    """Who writes the observers' frames (``HRN_FANOUT``, ``--fanout``): ``process`` (the
    default), a fan-out process (``server.fanout``); ``loop``, the API process's event
    loop, as before it (docs/server.md, "Fan-out process")."""

    def __post_init__(self) -> None:
        if self.workers is not None and (
            isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 0
        ):
            raise ValueError(
                f"workers (--workers, HRN_WORKERS) = {self.workers!r}: expected 0 (every "
                "trial in the API process) or a positive number of worker processes"
            )
        if self.max_trials is not None and (
            isinstance(self.max_trials, bool)
            or not isinstance(self.max_trials, int)
            or self.max_trials < 1
        ):
            raise ValueError(
                f"max_trials (--max-trials, HRN_MAX_TRIALS) = {self.max_trials!r}: expected "
                "a positive number of trials that may run at once (omit it to measure)"
            )
        if self.fanout not in FANOUTS:
            raise ValueError(
                f"fanout (--fanout, HRN_FANOUT) = {self.fanout!r}: expected one of "
                + ", ".join(FANOUTS)
            )
        if self.public_url is not None:
            url = urlsplit(self.public_url)
            if url.scheme not in ("http", "https") or not url.hostname or url.query:
                raise ValueError(
                    f"public URL {self.public_url!r}: expected http(s)://host[:port][/path]"
                )

    def worker_count(self) -> int:
        """The number of worker processes: ``workers``, else the core count (0: in-process)."""
        return self.workers if self.workers is not None else (os.cpu_count() or 1)

    def sweeps_folder(self) -> Path:
        """Where the server's sweeps go: ``sweeps``, else ``sweeps/`` beside the database."""
        return self.sweeps if self.sweeps is not None else self.db.parent / "sweeps"

    def hosts(self) -> frozenset[str]:
        """Every allowed host name, lower case (see ``allowed_hosts``)."""
        names = {"localhost", "127.0.0.1", "::1", *self.allowed_hosts}
        if self.host not in WILDCARDS:
            names.add(self.host)
        if self.public_url is not None:
            names.add(urlsplit(self.public_url).hostname or "")
        return frozenset(n.strip().strip("[]").lower() for n in names if n.strip())

    def link_base(self, scheme: str, host_header: str | None) -> str:
        """The base (ending in ``/``) of every link the server gives: the public URL when
        set; else the request's ``Host`` when its name is allowed; else the bind address."""
        if self.public_url is not None:
            return self.public_url.rstrip("/") + "/"
        if host_header and HOST.fullmatch(host_header) and host_name(host_header) in self.hosts():
            return f"{scheme}://{host_header}/"
        host = "127.0.0.1" if self.host in WILDCARDS else self.host
        host = f"[{host}]" if ":" in host else host
        return f"{scheme}://{host}:{self.port}/"

    @classmethod
    def from_env(cls, **given: object) -> Settings:
        """Settings from ``HRN_HOST``, ``HRN_PORT``, ``HRN_SCENARIOS``, ``HRN_STUDIES``,
        ``HRN_DB``, ``HRN_SWEEPS``,
        ``HRN_TOKEN``, ``HRN_SHIPPED``, ``HRN_WEB``, ``HRN_PUBLIC_URL``,
        ``HRN_ALLOWED_HOSTS``, ``HRN_WORKERS``, ``HRN_MAX_TRIALS``, ``HRN_FANOUT``; keyword
        arguments that are not None win over the environment."""
        env = os.environ
        values: dict[str, object] = {}
        for name, conv in (
            ("host", str),
            ("port", int),
            ("scenarios", Path),
            ("studies", Path),
            ("db", Path),
            ("token", str),
            ("shipped", Path),
            ("web", Path),
            ("public_url", str),
            ("sweeps", Path),
            ("allowed_hosts", _names),
            ("workers", int),
            ("max_trials", int),
            ("fanout", str),
        ):
            raw = env.get(f"HRN_{name.upper()}")
            if raw:
                try:
                    values[name] = conv(raw)
                except ValueError:
                    raise ValueError(
                        f"HRN_{name.upper()}={raw!r}: expected {conv.__name__}"
                    ) from None
        values.update({k: v for k, v in given.items() if v is not None})
        return cls(**values)  # type: ignore[arg-type]


#: Who may write the observers' frames (``Settings.fanout``).
FANOUTS = ("process", "loop")

#: A Host header that may go into a link: a name or an IP address, and a port.
HOST = re.compile(r"(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+)(:[0-9]{1,5})?")
#: Bind addresses that mean "every interface": never a host to put in a link.
WILDCARDS = frozenset({"0.0.0.0", "::", ""})


def host_name(host_header: str) -> str:
    """The name part of a ``Host`` header (``[::1]:8000`` -> ``::1``), lower case."""
    h = host_header.strip().lower()
    if h.startswith("["):
        return h[1 : h.find("]")] if "]" in h else h
    return h.rsplit(":", 1)[0] if h.count(":") == 1 else h


def _names(raw: str) -> tuple[str, ...]:
    return tuple(n.strip() for n in raw.split(",") if n.strip())


@dataclass
class Server:
    """One running server's state."""

    settings: Settings
    recorder: Recorder
    trials: Trials
    library: Library
    studies: StudyLibrary
    sessions: Sessions
    priority: Priority = field(default_factory=Priority)
    """The experimenter's urgent requests in flight (``server.api.priority``)."""
    fanout: Fanout | None = None
    """The fan-out process's handle (``settings.fanout == "process"``), else None."""


def scenario_resolver(library: Library) -> Callable[[str], Scenario]:
    """``name -> Scenario`` from ``library`` (NotFound naming the scenarios on offer), as
    studies resolve their conditions' scenarios."""

    def resolve(name: str) -> Scenario:
        try:
            return library.load(name)
        except KeyError:
            names = ", ".join(e.name for e in library.entries()) or "none"
            raise NotFound(f"no scenario named {name!r}; available: {names}") from None

    return resolve


def get_server(conn: HTTPConnection) -> Server:
    server: Server = conn.app.state.server
    return server


async def _server(conn: HTTPConnection) -> Server:
    # A coroutine: FastAPI runs a plain function dependency in a worker thread, and every
    # request (an emergency stop first) would wait for one at load.
    return get_server(conn)


ServerDep = Annotated[Server, Depends(_server)]
