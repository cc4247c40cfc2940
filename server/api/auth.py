"""Access: one experimenter token for REST and the experimenter role, per-trial tokens for
the participant link (and a per-trial observer link), and per-session tokens for a study
session's link (its own routes only: ``require_session``).

REST calls send ``Authorization: Bearer TOKEN``: none (or not a Bearer one) is 401, a token
that is not the experimenter's (a participant link's, a wrong one) is 403. Websockets carry
the token as ``?token=`` because browsers cannot set headers on them. A browser also sends
``Origin`` with every websocket: one from a page that is not this server's (another site a
participant has open) is refused (``origin_refusal``); clients that send none, such as
``hrn operate``, are not browsers and pass.
"""

from __future__ import annotations

import secrets
from collections.abc import Mapping
from typing import Annotated, Literal
from urllib.parse import urlsplit

from fastapi import Depends, Query
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from server.api.deps import ServerDep, Settings
from server.errors import Forbidden, Unauthorized
from server.protocol import Role
from server.recorder import TrialRecord

_bearer = HTTPBearer(
    auto_error=False,
    description="The experimenter token: printed by `hrn serve` at start, or HRN_TOKEN.",
)


async def require_experimenter(
    server: ServerDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """Refuse a request without the experimenter token (401 without one, 403 with another).
    A coroutine, so that no request waits for a worker thread to be checked."""
    if credentials is None or credentials.scheme.lower() != "bearer":
        raise Unauthorized(
            "this endpoint needs the experimenter token: send 'Authorization: Bearer TOKEN' "
            "(hrn serve prints it at start; HRN_TOKEN sets it)"
        )
    token = credentials.credentials
    if secrets.compare_digest(token.encode(), server.settings.token.encode()):
        return
    # One text whatever the token is: the answer must not tell a valid link token from a
    # wrong one.
    raise Forbidden(
        "the token sent is not the experimenter token (a participant or observer link's "
        "token opens only its own trial's websocket)",
    )


Experimenter = Depends(require_experimenter)

SessionAccess = Literal["experimenter", "participant"]


def require_session(
    session: str,
    server: ServerDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    token: Annotated[
        str | None,
        Query(description="the session link's token (or send it as Authorization: Bearer)"),
    ] = None,
) -> SessionAccess:
    """Who may use a session's routes: the session link's token (``Authorization: Bearer``
    or ``?token=`` from the link) or the experimenter token. None is 401, another is 403
    (one text whatever the token: the answer must not tell which sessions exist)."""
    # HTTPBearer gives None for another scheme: the link's ?token= counts then.
    given = credentials.credentials if credentials is not None else token
    if not given:
        raise Unauthorized(
            "this endpoint needs the session link's token (?token= from the link, or "
            "'Authorization: Bearer TOKEN') or the experimenter token"
        )
    if secrets.compare_digest(given.encode(), server.settings.token.encode()):
        return "experimenter"
    expected = server.sessions.token_of(session)
    if expected is not None and secrets.compare_digest(given.encode(), expected.encode()):
        return "participant"
    raise Forbidden(
        f"the token sent opens neither session {session[:40]!r} nor the experimenter's "
        "routes: a session's routes take its link's token or the experimenter token"
    )


SessionToken = Annotated[SessionAccess, Depends(require_session)]


def websocket_refusal(
    server: ServerDep, rec: TrialRecord, role: str, token: str | None
) -> str | None:
    """Why a websocket may not open with this role and token, or None if it may."""
    expected: dict[str, str] = {
        "participant": "the trial's participant link token",
        "observer": "the experimenter token or the trial's observer link token",
        "experimenter": "the experimenter token",
    }
    if role not in expected:
        return f"role must be participant, observer or experimenter, got {role!r}"
    if not token:
        return f"role {role} needs ?token=: {expected[role]}"
    is_exp = secrets.compare_digest(token.encode(), server.settings.token.encode())
    allowed: dict[Role, bool] = {
        "participant": secrets.compare_digest(token.encode(), rec.token.encode()),
        "observer": is_exp or secrets.compare_digest(token.encode(), rec.observer_token.encode()),
        "experimenter": is_exp,
    }
    if not allowed[role]:  # type: ignore[index]
        return f"the token does not open role {role} of trial {rec.id}: it needs {expected[role]}"
    return None


_DEFAULT_PORTS = {"http": 80, "https": 443}


def origin_refusal(settings: Settings, headers: Mapping[str, str]) -> str | None:
    """Why a websocket with these request headers may not open, or None if it may.

    No ``Origin``: not a browser, allowed. Otherwise the origin must be the public URL's,
    or an allowed host's (``Settings.hosts``) on the port this server is reached at (its
    bind port or the one of the request's ``Host``)."""
    origin = headers.get("origin")
    if origin is None:
        return None
    allowed = "this server's pages (hrn serve --public-url, --allowed-host)"
    url = urlsplit(origin.strip())
    try:
        port = url.port or _DEFAULT_PORTS.get(url.scheme)
    except ValueError:
        port = None
    if url.scheme not in _DEFAULT_PORTS or not url.hostname or port is None:
        return f"Origin {origin[:60]!r} is not allowed: only {allowed} may open this websocket"
    if settings.public_url is not None:
        public = urlsplit(settings.public_url)
        if (url.scheme, url.hostname, port) == (
            public.scheme,
            public.hostname,
            public.port or _DEFAULT_PORTS[public.scheme],
        ):
            return None
    ports = {settings.port}
    host = headers.get("host", "")
    if host.rsplit(":", 1)[-1].isdigit() and not host.endswith("]"):
        ports.add(int(host.rsplit(":", 1)[-1]))
    elif host:
        ports.add(_DEFAULT_PORTS[url.scheme])
    if url.hostname in settings.hosts() and port in ports:
        return None
    return f"Origin {origin[:60]!r} is not allowed: only {allowed} may open this websocket"
