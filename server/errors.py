"""Every error the server answers with, in one hierarchy; ``server.api.app`` maps it to HTTP
in one handler (``HrnError.status``), and the websocket layer to an ``error`` message.

Each error says what was expected and what arrived. Modules raise these (or subclasses with
more fields, such as :class:`server.scenario.ScenarioError`), never ``HTTPException``, so the
rules stay testable without a server and the status codes live here.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any, ClassVar


class HrnError(Exception):
    """Base of the server's errors: ``status`` is the HTTP status code it answers with,
    ``headers`` any HTTP headers the answer carries besides."""

    status: ClassVar[int] = 500
    headers: ClassVar[Mapping[str, str]] = MappingProxyType({})

    def detail(self) -> Any:
        """The JSON ``detail`` of the error body: the message, unless a subclass has more."""
        return str(self)

    def extra(self) -> Mapping[str, Any]:
        """Machine-readable fields of the error body beside ``detail`` (none by default)."""
        return {}


class Invalid(HrnError, ValueError):
    """Input that breaks a rule (HTTP 422)."""

    status = 422


class Unauthorized(HrnError):
    """No credentials, or not the kind asked for (HTTP 401, ``WWW-Authenticate: Bearer``)."""

    status = 401
    headers = MappingProxyType({"WWW-Authenticate": "Bearer"})


class Forbidden(HrnError):
    """Credentials that do not allow the request (HTTP 403)."""

    status = 403


class NotFound(HrnError, LookupError):
    """No such trial, scenario or figure (HTTP 404)."""

    status = 404


class Conflict(HrnError):
    """A request that the current state does not allow (HTTP 409)."""

    status = 409


class TooLarge(HrnError):
    """A body, a nesting or an allocation over a named limit (HTTP 413)."""

    status = 413


class Unavailable(HrnError):
    """Something the request needs cannot be had now: robots, a read-only store (HTTP 503)."""

    status = 503


class StorageFull(HrnError):
    """The database cannot store more: the disk (or its quota) is full (HTTP 507)."""

    status = 507
