"""Tokens on the wire (``Authorization: Bearer TOKEN``) and the FastAPI dependencies.

Roles: a ``site`` token may upload, heartbeat and register calibration for its own site and
read everything; an ``admin`` token may do all of that for every site. With
``public_read=True`` (a trusted network) the read endpoints need no token. Revocation takes
effect on the next request (tokens are looked up in the catalogue every time).

For pages and endpoints added in other modules (issue 10):
``Depends(require_reader)``, ``Depends(require_writer)``, ``Depends(require_admin)`` and
``Depends(get_server)`` give the token and the :class:`ServerState`.
"""

from __future__ import annotations

from fastapi import Depends, HTTPException, Request

from skyfix.server.catalogue import TokenInfo

__all__ = ["get_server", "bearer_token", "require_token", "require_reader", "require_writer",
           "require_admin", "require_site_writer"]


def get_server(request: Request):
    """The :class:`skyfix.server.app.ServerState` of this app."""
    return request.app.state.skyfix


def _unauthorized(detail: str) -> HTTPException:
    return HTTPException(401, detail, headers={"WWW-Authenticate": "Bearer"})


def bearer_token(request: Request) -> str | None:
    h = request.headers.get("authorization")
    if not h:
        return None
    scheme, _, value = h.partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        raise _unauthorized("malformed Authorization header: expected 'Bearer TOKEN'")
    return value.strip()


def require_token(request: Request, server=Depends(get_server)) -> TokenInfo:
    """Any valid, unrevoked token (401 otherwise)."""
    token = bearer_token(request)
    if token is None:
        raise _unauthorized("missing token: send 'Authorization: Bearer TOKEN' "
                            "(skyfix server tokens add SITE makes one)")
    if len(token) > 200:
        raise _unauthorized("invalid token")
    info = server.catalogue.lookup_token(token)
    if info is None:
        raise _unauthorized("invalid token")
    if info.revoked:
        raise _unauthorized(f"token {info.token_id} was revoked")
    return info


def require_reader(request: Request, server=Depends(get_server)) -> TokenInfo | None:
    """Read access: any valid token, or nothing at all when the server runs --public-read."""
    if server.public_read and request.headers.get("authorization") is None:
        return None
    return require_token(request, server)


def require_writer(info: TokenInfo = Depends(require_token)) -> TokenInfo:
    """Any write (labels, uploads): a valid site, user or admin token (uploads also check the site)."""
    return info


def require_admin(info: TokenInfo = Depends(require_token)) -> TokenInfo:
    if info.role != "admin":
        raise HTTPException(403, "this needs an admin token (skyfix server tokens add --admin)")
    return info


def require_site_writer(site: str, info: TokenInfo) -> None:
    """403 unless ``info`` may write for ``site``."""
    if info.role == "admin":
        return
    if info.site != site:
        raise HTTPException(403, f"token {info.token_id} is for site {info.site!r}, "
                            f"not {site!r}")
