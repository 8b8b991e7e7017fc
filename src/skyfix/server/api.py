"""The JSON API (prefix ``/api/v1``); see docs/server.md for every endpoint."""

from __future__ import annotations

import json
import math

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse

from skyfix.server.auth import (get_server, require_reader, require_site_writer,
                                require_token)
from skyfix.server.storage import UploadRefused, check_segment_name, check_site

__all__ = ["router"]

router = APIRouter(prefix="/api/v1")


async def _read_body(request: Request, limit: int, what: str) -> bytes:
    cl = request.headers.get("content-length")
    if cl is not None:
        try:
            n = int(cl)
        except ValueError:
            raise HTTPException(400, "bad Content-Length") from None
        if n > limit:
            raise HTTPException(413, f"{what}: {n} bytes is over the limit of {limit}")
    buf = bytearray()
    async for part in request.stream():
        buf += part
        if len(buf) > limit:
            raise HTTPException(413, f"{what}: over the limit of {limit} bytes")
    return bytes(buf)


async def _json_body(request: Request, limit: int, what: str):
    raw = await _read_body(request, limit, what)
    try:
        return json.loads(raw)
    except (ValueError, UnicodeDecodeError) as exc:
        raise HTTPException(400, f"{what}: expected a JSON body ({exc})") from None


def _names(site: str, segment: str | None = None):
    try:
        check_site(site)
        if segment is not None:
            check_segment_name(segment)
    except UploadRefused as exc:
        raise HTTPException(exc.status, exc.detail) from None


def _refused(exc: UploadRefused) -> JSONResponse:
    return JSONResponse({"detail": exc.detail, **exc.extra}, status_code=exc.status)


@router.get("/health")
def health(server=Depends(get_server)):
    """Liveness (no token)."""
    from skyfix import __version__
    return {"status": "ok", "version": __version__, "api": 1}


@router.put("/sites/{site}/segments/{segment}")
async def put_manifest(site: str, segment: str, request: Request, server=Depends(get_server),
                       token=Depends(require_token)):
    _names(site, segment)
    require_site_writer(site, token)
    body = await _json_body(request, server.limits.max_manifest_bytes, "manifest")
    try:
        status, answer = await run_in_threadpool(server.storage.start, site, segment, body)
    except UploadRefused as exc:
        return _refused(exc)
    return JSONResponse(answer, status_code=status)


@router.get("/sites/{site}/segments/{segment}")
def get_segment(site: str, segment: str, server=Depends(get_server),
                token=Depends(require_reader)):
    _names(site, segment)
    try:
        return server.storage.status(site, segment)
    except UploadRefused as exc:
        return _refused(exc)


@router.put("/sites/{site}/segments/{segment}/files/{filename}")
async def put_chunk(site: str, segment: str, filename: str, request: Request,
                    offset: int = Query(..., ge=0), server=Depends(get_server),
                    token=Depends(require_token)):
    _names(site, segment)
    require_site_writer(site, token)
    data = await _read_body(request, server.limits.max_chunk_bytes, "chunk")
    try:
        return await run_in_threadpool(server.storage.write_chunk, site, segment, filename,
                                       offset, data, request.headers.get("x-chunk-sha256"))
    except UploadRefused as exc:
        return _refused(exc)


@router.post("/sites/{site}/segments/{segment}/complete")
async def complete(site: str, segment: str, server=Depends(get_server),
                   token=Depends(require_token)):
    _names(site, segment)
    require_site_writer(site, token)
    try:
        return await run_in_threadpool(server.storage.complete, site, segment)
    except UploadRefused as exc:
        return _refused(exc)


@router.get("/sites/{site}/segments/{segment}/files/{filename}")
def get_file(site: str, segment: str, filename: str, server=Depends(get_server),
             token=Depends(require_reader)):
    _names(site, segment)
    try:
        path = server.storage.file_path(site, segment, filename)
    except UploadRefused as exc:
        return _refused(exc)
    return FileResponse(path, filename=filename)


@router.post("/sites/{site}/heartbeat")
async def heartbeat(site: str, request: Request, server=Depends(get_server),
                    token=Depends(require_token)):
    _names(site)
    require_site_writer(site, token)
    body = await _json_body(request, server.limits.max_heartbeat_bytes, "heartbeat")
    if not isinstance(body, dict):
        raise HTTPException(400, "heartbeat: expected a JSON object")
    await run_in_threadpool(server.catalogue.add_heartbeat, site, body)
    return {"ok": True}


@router.put("/sites/{site}/calibration")
async def put_calibration(site: str, request: Request, server=Depends(get_server),
                          token=Depends(require_token)):
    """Register a site's position and (optionally) its camera.toml."""
    from skyfix.camera import camera_from_dict
    from skyfix.errors import ConfigError
    import tomllib

    _names(site)
    require_site_writer(site, token)
    body = await _json_body(request, server.limits.max_camera_toml_bytes + 4096, "calibration")
    if not isinstance(body, dict):
        raise HTTPException(400, "calibration: expected a JSON object")
    vals = {}
    for k, lo, hi in (("lat_deg", -90, 90), ("lon_deg", -180, 360), ("alt_m", -1000, 20000)):
        v = body.get(k)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                or not lo <= v <= hi:
            raise HTTPException(400, f"calibration.{k}: expected a number in [{lo}, {hi}], "
                                f"got {v!r}")
        vals[k] = float(v)
    cam = body.get("camera_toml")
    if cam is not None:
        if not isinstance(cam, str):
            raise HTTPException(400, "calibration.camera_toml: expected the camera.toml text")
        try:
            d = tomllib.loads(cam)
            camera_from_dict(d, "camera.toml", center_px=None if "center_px" in d else (0, 0))
        except tomllib.TOMLDecodeError as exc:
            raise HTTPException(400, f"camera.toml: expected valid TOML ({exc})") from None
        except ConfigError as exc:
            raise HTTPException(400, str(exc)) from None
    source = body.get("source") if isinstance(body.get("source"), str) else "api"
    await run_in_threadpool(server.catalogue.add_calibration, site, vals["lat_deg"],
                            vals["lon_deg"], vals["alt_m"], cam, source[:32])
    return {"ok": True, "site": site, "camera": cam is not None}


@router.get("/sites/{site}/calibration")
def get_calibration(site: str, server=Depends(get_server), token=Depends(require_reader)):
    _names(site)
    cal = server.catalogue.calibration(site)
    if cal is None:
        raise HTTPException(404, f"no calibration registered for site {site}")
    return cal


@router.get("/sites")
def list_sites(server=Depends(get_server), token=Depends(require_reader)):
    """Every site with its segment counts, last segment, latest heartbeat and staleness."""
    import time

    now = time.time()
    out = []
    for s in server.catalogue.sites():
        d = server.catalogue.site_summary(s)
        hb = d["health"]
        interval = (hb or {}).get("interval_s") or 60.0
        d["stale"] = hb is None or now - hb["received_unix_s"] > max(
            server.stale_after_s, 3 * float(interval))
        out.append(d)
    return {"sites": out, "t_unix_s": now}


@router.get("/sites/{site}/segments")
def list_segments(site: str, t_from: float | None = Query(None, alias="from"),
                  t_to: float | None = Query(None, alias="to"),
                  limit: int = Query(1000, ge=1, le=100000), server=Depends(get_server),
                  token=Depends(require_reader)):
    _names(site)
    segs = server.catalogue.segments(site, t_from, t_to, limit)
    for s in segs:
        s["files"] = s.pop("manifest")["files"]
    return {"site": site, "segments": segs}


@router.get("/sites/{site}/gaps")
def list_gaps(site: str, t_from: float | None = Query(None, alias="from"),
              t_to: float | None = Query(None, alias="to"),
              min_gap_s: float = Query(1.0, ge=0), server=Depends(get_server),
              token=Depends(require_reader)):
    _names(site)
    return {"site": site, "gaps": server.catalogue.gaps(site, t_from, t_to, min_gap_s)}


@router.get("/sites/{site}/health")
def site_health(site: str, limit: int = Query(100, ge=1, le=10000),
                server=Depends(get_server), token=Depends(require_reader)):
    _names(site)
    return {"site": site, "heartbeats": server.catalogue.heartbeats(site, limit)}
