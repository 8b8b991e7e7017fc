"""The web page of ``skyfix server`` (issue 10): node status, surveys and runs, 3D tracks and
crop labelling; its JSON endpoints. See docs/web.md.

``register(app)`` is called by :func:`skyfix.server.app.create_app`. The page is static
(``static/index.html``, ``app.js``, ``style.css``: plain JS + SVG/Canvas, no external URL)
and needs no token; every data endpoint follows the upload API's rules
(:mod:`skyfix.server.auth`): reads need a token unless the server runs ``--public-read``,
labels always need a valid token.
"""

from __future__ import annotations

import base64
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import APIRouter, Body, Depends, HTTPException, Query, Request
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response

from skyfix.errors import DataError
from skyfix.server.auth import get_server, require_reader, require_token, require_writer
from skyfix.server.web.labels import LABELS, LabelConflict, LabelStore
from skyfix.server.web.runs import (RUN_FILES, CropIndex, NotFound, list_runs, list_surveys,
                                    run_dir, run_view)

__all__ = ["register", "router", "STATIC_DIR"]

STATIC_DIR = Path(__file__).parent / "static"
router = APIRouter()


class WebState:
    """The page's own state: the crop index and the label store (``DATA/labels``)."""

    def __init__(self, data_dir: Path):
        self.crops = CropIndex(data_dir)
        self.labels = LabelStore(Path(data_dir) / "labels")


def _web(request: Request) -> WebState:
    return request.app.state.skyfix_web


def _user(info) -> str:
    who = info.label or info.site or "-"
    return f"{info.role}:{who}:{info.token_id}"


def _run(server, run: str) -> Path:
    try:
        return run_dir(server.data_dir, run)
    except ValueError as exc:
        raise HTTPException(400, str(exc)) from None
    except NotFound as exc:
        raise HTTPException(404, str(exc)) from None


def _data_error(exc: DataError) -> HTTPException:
    return HTTPException(422, f"run data: {exc}")


# --- the page ------------------------------------------------------------------------

def _index() -> HTMLResponse:
    return HTMLResponse((STATIC_DIR / "index.html").read_text(encoding="utf-8"),
                        headers={"Cache-Control": "no-cache"})


@router.get("/", include_in_schema=False)
def page_root():
    return _index()


@router.get("/web", include_in_schema=False)
@router.get("/web/", include_in_schema=False)
def page_web():
    return _index()


_STATIC_TYPES = {".js": "text/javascript", ".css": "text/css", ".html": "text/html",
                 ".json": "application/json"}


@router.get("/web/static/{name}", include_in_schema=False)
def static_file(name: str):
    p = STATIC_DIR / name
    if "/" in name or name.startswith(".") or p.suffix not in _STATIC_TYPES or not p.is_file():
        raise HTTPException(404, f"no static file {name[:80]!r}")
    return FileResponse(p, media_type=_STATIC_TYPES[p.suffix],
                        headers={"Cache-Control": "no-cache"})


# --- JSON ----------------------------------------------------------------------------

@router.get("/api/v1/web/info")
def web_info(server=Depends(get_server)):
    """No token: what the page needs before asking for one."""
    from skyfix import __version__
    return {"version": __version__, "public_read": bool(server.public_read),
            "stale_after_s": server.stale_after_s, "labels": list(LABELS)}


@router.get("/api/v1/whoami")
def whoami(token=Depends(require_token)):
    """The token's role and owner (401 for a missing, unknown or revoked token)."""
    return {"token_id": token.token_id, "role": token.role, "site": token.site,
            "label": token.label, "can_label": True,
            "can_upload": "all sites" if token.role == "admin" else (token.site or None)}


@router.get("/api/v1/nodes")
def nodes(hours: float = Query(24.0, gt=0, le=24 * 31),
          min_gap_s: float = Query(2.0, ge=0), server=Depends(get_server),
          token=Depends(require_reader)):
    from skyfix.server.web.nodes import node_status
    return node_status(server, hours, min_gap_s)


@router.get("/api/v1/surveys")
def surveys(server=Depends(get_server), token=Depends(require_reader)):
    return {"surveys": list_surveys(server.data_dir)}


@router.get("/api/v1/runs")
def runs(server=Depends(get_server), token=Depends(require_reader)):
    return {"runs": list_runs(server.data_dir)}


@router.get("/api/v1/runs/{run}")
def run(run: str, server=Depends(get_server), token=Depends(require_reader)):
    _run(server, run)
    try:
        # straight to JSON: FastAPI's encoder walks 20 000-point arrays slowly
        return JSONResponse(run_view(server.data_dir, run, server.catalogue))
    except DataError as exc:
        raise _data_error(exc) from None


@router.get("/api/v1/runs/{run}/files/{name}")
def run_file(run: str, name: str, server=Depends(get_server), token=Depends(require_reader)):
    d = _run(server, run)
    if name not in RUN_FILES:
        raise HTTPException(404, f"{name[:80]!r} is not a run file that can be downloaded "
                            f"(expected one of {sorted(RUN_FILES)})")
    p = d / name
    if not p.is_file():
        raise HTTPException(404, f"run {run} has no {name}")
    return FileResponse(p, media_type=RUN_FILES[name], filename=name if name != "report.html"
                        else None)


def _crop_item(r, labels: dict, with_png: bytes | None) -> dict:
    def f(k, nd=3):
        v = r.get(k)
        try:
            v = float(v)
        except (TypeError, ValueError):
            return None
        return None if v != v else round(v, nd)

    item = {"crop_id": r["crop_id"], "site": r.get("site") or None,
            "det_id": int(r["det_id"]) if int(r["det_id"]) >= 0 else None,
            "t_unix_s": f("t_unix_s"), "frame_index": None if f("frame_index") is None
            else int(r["frame_index"]), "azimuth_deg": f("azimuth_deg", 2),
            "elevation_deg": f("elevation_deg", 2),
            "track_id": int(r["track_id"]) if "track_id" in r and r["track_id"] == r["track_id"]
            else None,
            "class": r.get("class") if isinstance(r.get("class"), str) else None,
            "confidence": f("confidence", 3)}
    lab = labels.get(r["crop_id"])
    item["label"] = lab["label"] if lab else None
    item["rev"] = lab["rev"] if lab else 0
    item["labelled_by"] = lab["user"] if lab else None
    if with_png is not None:
        item["png_b64"] = base64.b64encode(with_png).decode("ascii")
    return item


@router.get("/api/v1/runs/{run}/crops")
def crops(run: str, request: Request, offset: int = Query(0, ge=0),
          limit: int = Query(60, ge=1, le=500), unlabelled: bool = False,
          images: bool = False, server=Depends(get_server), token=Depends(require_reader)):
    _run(server, run)
    web = _web(request)
    try:
        idx = web.crops.index(run)
    except DataError as exc:
        raise _data_error(exc) from None
    labels = web.labels.labels(run)
    if unlabelled and len(idx):
        idx = idx[~idx["crop_id"].isin(list(labels))]
    page = idx.iloc[offset:offset + limit]
    items = []
    for r in page.to_dict("records"):
        png = None
        if images:
            try:
                png = web.crops.png_at(r["source"], int(r["rg"]), int(r["row"]))
            except (NotFound, OSError):
                png = b""
        items.append(_crop_item(r, labels, png))
    total = len(web.crops.index(run))
    counts = web.labels.counts(run)
    return {"run": run, "total": total, "matching": int(len(idx)), "offset": offset,
            "labelled": sum(counts.values()), "counts": counts, "crops": items}


@router.get("/api/v1/runs/{run}/crops/{crop_id}.png")
def crop_png(run: str, crop_id: str, request: Request, server=Depends(get_server),
             token=Depends(require_reader)):
    _run(server, run)
    try:
        data = _web(request).crops.png(run, crop_id)
    except ValueError as exc:
        raise HTTPException(400, str(exc)) from None
    except NotFound as exc:
        raise HTTPException(404, str(exc)) from None
    return Response(data, media_type="image/png")


@router.get("/api/v1/runs/{run}/labels")
def get_labels(run: str, request: Request, server=Depends(get_server),
               token=Depends(require_reader)):
    _run(server, run)
    web = _web(request)
    return {"run": run, "counts": web.labels.counts(run), "labels": web.labels.labels(run),
            "crops_dir": "labels"}


def _label_answer(web, run, row, status=200):
    counts = web.labels.counts(run)
    return JSONResponse({**(row or {}), "run": run, "counts": counts,
                         "labelled": sum(counts.values())}, status_code=status)


@router.put("/api/v1/runs/{run}/labels/{crop_id}")
def put_label(run: str, crop_id: str, request: Request, body=Body(None),
              server=Depends(get_server), token=Depends(require_writer)):
    """Label one crop: body ``{"label": "aircraft"|"other", "if_rev": N?}``."""
    _run(server, run)
    web = _web(request)
    if not isinstance(body, dict):
        raise HTTPException(400, 'label: expected a JSON object {"label": "aircraft" or '
                            '"other", "if_rev": optional revision}')
    label = body.get("label")
    if label not in LABELS:
        raise HTTPException(400, f"label: expected one of {list(LABELS)}, got {label!r}")
    if_rev = body.get("if_rev")
    if if_rev is not None and (isinstance(if_rev, bool) or not isinstance(if_rev, int)
                               or if_rev < 0):
        raise HTTPException(400, f"if_rev: expected a non-negative integer, got {if_rev!r}")
    try:
        png = web.crops.png(run, crop_id)
    except ValueError as exc:
        raise HTTPException(400, str(exc)) from None
    except NotFound as exc:
        raise HTTPException(404, str(exc)) from None
    try:
        row = web.labels.set(run, crop_id, label, png, _user(token), if_rev)
    except LabelConflict as exc:
        return JSONResponse({"detail": exc.detail, "current": exc.current}, status_code=409)
    return _label_answer(web, run, row)


@router.delete("/api/v1/runs/{run}/labels/{crop_id}")
def delete_label(run: str, crop_id: str, request: Request,
                 if_rev: int | None = Query(None, ge=0), server=Depends(get_server),
                 token=Depends(require_writer)):
    """Remove a crop's label (undo); ``if_rev``: only if still at that revision."""
    _run(server, run)
    web = _web(request)
    from skyfix.server.web.runs import CROP_ID_RE
    if not CROP_ID_RE.match(crop_id):
        raise HTTPException(400, f"bad crop id {crop_id[:80]!r}: expected SITE.DET_ID or "
                            "png.NAME")
    try:
        old = web.labels.delete(run, crop_id, if_rev)
    except LabelConflict as exc:
        return JSONResponse({"detail": exc.detail, "current": exc.current}, status_code=409)
    if old is None:
        raise HTTPException(404, f"crop {crop_id} of run {run} has no label")
    return _label_answer(web, run, {"crop_id": crop_id, "deleted": old})


def register(app) -> None:
    """Add the page and its endpoints to ``app`` (called by ``create_app``)."""
    app.state.skyfix_web = WebState(app.state.skyfix.data_dir)
    app.include_router(router)
    inner = app.router.lifespan_context

    @asynccontextmanager
    async def lifespan(a):
        async with inner(a) as st:
            yield st
        web = getattr(a.state, "skyfix_web", None)
        if web is not None:
            web.labels.close()

    app.router.lifespan_context = lifespan
