"""What every endpoint depends on: the server's settings and state, as ``Annotated`` aliases.

The state lives on ``app.state.server`` (made by the lifespan in ``app.py``), never in a
module global, so two apps (two tests) in one process never share a trial.
"""

from __future__ import annotations

import os
import secrets
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

from fastapi import Depends
from starlette.requests import HTTPConnection

from server.library import Library
from server.recorder import Recorder
from server.registry import Trials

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
    db: Path = DATA / "hrn.db"
    """The SQLite trial database (``HRN_DB``)."""
    token: str = field(default_factory=lambda: secrets.token_hex(24))
    """The experimenter token (``HRN_TOKEN``); a fresh random one by default."""
    shipped: Path = SHIPPED
    """Read-only folder of shipped scenarios (``HRN_SHIPPED``)."""
    web: Path = WEB
    """The web pages (``HRN_WEB``)."""

    @classmethod
    def from_env(cls, **given: object) -> Settings:
        """Settings from ``HRN_HOST``, ``HRN_PORT``, ``HRN_SCENARIOS``, ``HRN_DB``,
        ``HRN_TOKEN``, ``HRN_SHIPPED``, ``HRN_WEB``; keyword arguments that are not None
        win over the environment."""
        env = os.environ
        values: dict[str, object] = {}
        for name, conv in (
            ("host", str),
            ("port", int),
            ("scenarios", Path),
            ("db", Path),
            ("token", str),
            ("shipped", Path),
            ("web", Path),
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


@dataclass
class Server:
    """One running server's state."""

    settings: Settings
    recorder: Recorder
    trials: Trials
    library: Library


def get_server(conn: HTTPConnection) -> Server:
    server: Server = conn.app.state.server
    return server


ServerDep = Annotated[Server, Depends(get_server)]
