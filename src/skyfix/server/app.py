"""``create_app(data_dir, ...)``: the collection server's FastAPI application.

The app is built from routers: :data:`skyfix.server.api.router` (the JSON API) and any
``extra_routers`` given. A module ``skyfix.server.web`` (the web page, issue 10), when it
exists, is included automatically: it must define ``register(app)``. Everything a router
needs is in ``request.app.state.skyfix`` (a :class:`ServerState`), reached with
``Depends(skyfix.server.auth.get_server)``.
"""

from __future__ import annotations

import importlib
import logging
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from skyfix.errors import SkyfixError
from skyfix.server.catalogue import Catalogue, open_catalogue
from skyfix.server.storage import Limits, Storage

log = logging.getLogger(__name__)

__all__ = ["create_app", "ServerState"]


@dataclass
class ServerState:
    """What every endpoint shares: the data folder, catalogue, storage, options."""

    data_dir: Path
    catalogue: Catalogue
    storage: Storage
    limits: Limits
    public_read: bool = False
    stale_after_s: float = 300.0


def _include_web(app: FastAPI) -> None:
    """Include ``skyfix.server.web`` when it exists and defines ``register(app)``.

    A broken web module is logged as an error but does not take the upload API down: the
    nodes' uploads matter more than the page.
    """
    try:
        web = importlib.import_module("skyfix.server.web")
    except ModuleNotFoundError as exc:
        if exc.name == "skyfix.server.web":
            return
        log.exception("skyfix.server.web not loaded (the upload API runs without it)")
        return
    except Exception:  # noqa: BLE001
        log.exception("skyfix.server.web not loaded (the upload API runs without it)")
        return
    register = getattr(web, "register", None)
    if register is None:
        log.debug("skyfix.server.web has no register(app); not included")
        return
    try:
        register(app)
    except Exception:  # noqa: BLE001
        log.exception("skyfix.server.web.register failed (the upload API runs without it)")


def create_app(data_dir: str | Path, *, db_url: str | None = None, public_read: bool = False,
               limits: Limits | None = None, stale_after_s: float = 300.0,
               extra_routers=(), include_web: bool = True) -> FastAPI:
    """Build the server app for ``data_dir``.

    Parameters
    ----------
    data_dir : the server's data folder (created)
    db_url : catalogue URL (``sqlite:///PATH`` or ``postgresql://...``); default
        ``DATA/catalogue.sqlite``
    public_read : read endpoints without a token (trusted networks only)
    limits : upload size limits
    stale_after_s : a node whose last heartbeat is older than this (and than 3 of its
        intervals) is flagged stale
    extra_routers : more ``fastapi.APIRouter`` to include
    include_web : include ``skyfix.server.web`` when that module exists
    """
    from skyfix import __version__
    from skyfix.server.api import router as api_router

    data_dir = Path(data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    limits = limits or Limits()
    cat = open_catalogue(data_dir, db_url)
    state = ServerState(data_dir, cat, Storage(data_dir, cat, limits), limits, public_read,
                        stale_after_s)
    @asynccontextmanager
    async def lifespan(app):
        yield
        cat.close()

    app = FastAPI(title="skyfix collection server", version=__version__,
                  description="Receives camera-node segments; see docs/server.md",
                  lifespan=lifespan)
    app.state.skyfix = state

    @app.exception_handler(SkyfixError)
    async def _skyfix_error(request: Request, exc: SkyfixError):
        return JSONResponse({"detail": str(exc)}, status_code=400)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errs = [{"loc": list(e.get("loc", ())), "msg": e.get("msg")} for e in exc.errors()]
        return JSONResponse({"detail": "bad request parameters", "errors": errs},
                            status_code=400)

    app.include_router(api_router)
    for r in extra_routers:
        app.include_router(r)
    if include_web:
        _include_web(app)
    return app
