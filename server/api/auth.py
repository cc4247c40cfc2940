"""Access: one experimenter token for REST and the experimenter role, per-trial tokens for
the participant link (and a per-trial observer link).

REST calls send ``Authorization: Bearer TOKEN``: none (or not a Bearer one) is 401, a token
that is not the experimenter's (a participant link's, a wrong one) is 403. Websockets carry
the token as ``?token=`` because browsers cannot set headers on them.
"""

from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import Depends, HTTPException
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from server.api.deps import ServerDep
from server.protocol import Role
from server.recorder import TrialRecord

_bearer = HTTPBearer(
    auto_error=False,
    description="The experimenter token: printed by `hrn serve` at start, or HRN_TOKEN.",
)


def require_experimenter(
    server: ServerDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """Refuse a request without the experimenter token (401 without one, 403 with another)."""
    if credentials is None or credentials.scheme.lower() != "bearer":
        raise HTTPException(
            401,
            "this endpoint needs the experimenter token: send 'Authorization: Bearer TOKEN' "
            "(hrn serve prints it at start; HRN_TOKEN sets it)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    token = credentials.credentials
    if secrets.compare_digest(token.encode(), server.settings.token.encode()):
        return
    # One text whatever the token is: the answer must not tell a valid link token from a
    # wrong one.
    raise HTTPException(
        403,
        "the token sent is not the experimenter token (a participant or observer link's "
        "token opens only its own trial's websocket)",
    )


Experimenter = Depends(require_experimenter)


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
