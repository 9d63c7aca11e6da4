"""Who may do what: bearer-token dependencies for mutating and reading endpoints.

Rules (docs/api.md, "Auth"):
- demo mode opens everything (the demo binds loopback only);
- mutating endpoints need the admin token; with no admin token configured they answer 401
  (``bodycap serve`` starts that way: reads work, nothing can be changed);
- reads and streams are open unless a read token is configured; then the read token or the
  admin token is required;
- no credentials → 401 with ``WWW-Authenticate: Bearer``; wrong credentials → 403.

Tokens come as ``Authorization: Bearer <token>``; reads and streams also accept ``?token=``
because browsers cannot set headers on WebSocket/EventSource.  Tokens are compared with
:func:`hmac.compare_digest`.  This module must never log or echo a token.
"""

from __future__ import annotations

import hmac
from dataclasses import dataclass

from fastapi import Request, Security
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from api.errors import ApiError

bearer = HTTPBearer(auto_error=False, description="admin token (mutations) or read token (reads)")


@dataclass(frozen=True)
class AuthSettings:
    admin_token: str | None = None
    read_token: str | None = None
    demo: bool = False


def _same(given: str, expected: str | None) -> bool:
    if not expected:
        return False
    return hmac.compare_digest(given.encode("utf-8", "surrogateescape"),
                               expected.encode("utf-8", "surrogateescape"))


def token_from(headers, query_params) -> str | None:
    """The presented token: bearer header first, then the ``token`` query parameter."""
    value = headers.get("authorization")
    if value:
        scheme, _, credentials = value.partition(" ")
        if scheme.lower() == "bearer" and credentials.strip():
            return credentials.strip()
        return ""  # present but not a bearer credential: counts as wrong, not as absent
    token = query_params.get("token")
    return token if token else None


_CHALLENGE = {"WWW-Authenticate": "Bearer"}


def check_read(settings: AuthSettings, token: str | None) -> ApiError | None:
    """``None`` when a read is allowed with ``token``, else the error to answer."""
    if settings.demo or not settings.read_token:
        return None
    if token is None:
        return ApiError(401, "unauthorized",
                        "this server requires a read token: send 'Authorization: Bearer <token>' "
                        "(or ?token= on streams); the token is BODYCAP_READ_TOKEN on the server",
                        headers=_CHALLENGE)
    read_ok = _same(token, settings.read_token)
    admin_ok = _same(token, settings.admin_token)
    if read_ok or admin_ok:
        return None
    return ApiError(403, "forbidden", "the token is not valid for reading on this server")


def check_admin(settings: AuthSettings, token: str | None) -> ApiError | None:
    """``None`` when a mutation is allowed with ``token``, else the error to answer."""
    if settings.demo:
        return None
    if not settings.admin_token:
        return ApiError(401, "unauthorized",
                        "changes are disabled on this server because no admin token is configured; "
                        "start it with BODYCAP_ADMIN_TOKEN set and send "
                        "'Authorization: Bearer <token>'",
                        headers=_CHALLENGE)
    if token is None:
        return ApiError(401, "unauthorized",
                        "this endpoint changes server state: send 'Authorization: Bearer <admin token>'",
                        headers=_CHALLENGE)
    if _same(token, settings.admin_token):
        return None
    return ApiError(403, "forbidden", "the token is not the admin token of this server")


def settings_of(request) -> AuthSettings:
    return request.app.state.auth


async def require_read(request: Request,
                       _credentials: HTTPAuthorizationCredentials | None = Security(bearer)) -> None:
    """Dependency of every read endpoint."""
    error = check_read(settings_of(request), token_from(request.headers, request.query_params))
    if error is not None:
        raise error


async def require_admin(request: Request,
                        _credentials: HTTPAuthorizationCredentials | None = Security(bearer)) -> None:
    """Dependency of every mutating endpoint (admin token only, header only)."""
    error = check_admin(settings_of(request), token_from(request.headers, {}))
    if error is not None:
        raise error
