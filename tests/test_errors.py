"""The server's errors: the HTTP status each answers with, and the body it carries."""

from __future__ import annotations

import pytest

from server.api.app import error_response
from server.errors import (
    Conflict,
    Forbidden,
    HrnError,
    Invalid,
    NotFound,
    StorageFull,
    TooLarge,
    Unauthorized,
    Unavailable,
)


@pytest.mark.parametrize(
    ("cls", "status"),
    [
        (HrnError, 500),
        (Invalid, 422),
        (Unauthorized, 401),
        (Forbidden, 403),
        (NotFound, 404),
        (Conflict, 409),
        (TooLarge, 413),
        (Unavailable, 503),
        (StorageFull, 507),
    ],
)
def test_each_error_answers_its_status_with_its_sentence(cls: type[HrnError], status: int) -> None:
    exc = cls("expected a finished trial, got one that is running")
    assert exc.status == status
    assert exc.detail() == "expected a finished trial, got one that is running"
    r = error_response(exc)
    assert r.status_code == status
    body = r.body.decode()
    if status == 422:  # a 422's detail is always a list of problems
        assert body == (
            '{"detail":[{"field":"body","value":null,'
            '"message":"expected a finished trial, got one that is running"}]}'
        )
    else:
        assert body == '{"detail":"expected a finished trial, got one that is running"}'


def test_only_unauthorized_asks_for_a_bearer_token() -> None:
    assert error_response(Unauthorized("no token")).headers["www-authenticate"] == "Bearer"
    assert "www-authenticate" not in error_response(Forbidden("wrong token")).headers


def test_the_errors_are_also_the_builtin_kinds_callers_catch() -> None:
    assert isinstance(Invalid("x"), ValueError) and isinstance(NotFound("x"), LookupError)
