"""Aspect correction: where an aircraft's visual centroid falls on its body, seen from a site.

A camera's blob centroid is the area centroid of the aircraft's silhouette in the image, and
which body point that is depends on the view: from below it is near the planform's centroid
(the reference point, see :mod:`skyfix.simulate.shapes`); from the side the side outline's,
pulled back and up by the fin; head-on the near parts are magnified. Two sites see two
aspects, so their rays miss the reference point by different offsets, and at the small
convergence angle of a short baseline the triangulated point moves by the difference over
the convergence angle: on the atsugi simulation (seed 1) the rendered silhouettes' own
centroids, triangulated without any detection error, are 1.3-1.7 m RMS off the reference
point within 250-1000 m, more than all other errors together.

The correction renders a generic silhouette of the aircraft kind (jet, prop or helicopter:
fuselage, wing, tailplane, fin) through each site's camera, at the located position, flying
along the located velocity without bank, scaled so that its image area matches the blobs'
(one length per aircraft), and moves each ray by the rendered centroid's offset from the
rendered reference point. The offsets are smoothed along the track (a running median):
what is corrected is the slowly varying aspect offset, not a render's sub-pixel flicker.
"""

from __future__ import annotations

import functools

import numpy as np

from skyfix.camera import Camera
from skyfix.frames import body_axes

__all__ = ["ASPECT_MODELS", "seen_centroid_offsets_px", "aspect_corrected_rays"]

# nominal wingspan and length (m) of the generic silhouettes (the simulator's default
# dimensions); the length is then measured from the blobs
ASPECT_MODELS = {"jet": (34.0, 35.7), "prop": (20.0, 15.0), "helicopter": (14.0, 15.4)}
SMOOTH_SAMPLES = 9          # running median of the offsets along a track
MIN_AREA_PX = 4.0           # blobs smaller than this are not used to size the aircraft
SIZE_STRIDE = 4             # every 4th sample is rendered to measure the length
MIN_SPEED_MPS = 10.0        # slower (hovering): the nose direction is unknown, no correction
LENGTH_RANGE_M = (3.0, 90.0)  # a measured length outside: blobs not of one aircraft, none


@functools.lru_cache(maxsize=4)
def _silhouette(kind: str):
    from skyfix.simulate.shapes import aircraft_silhouette

    if kind not in ASPECT_MODELS:
        raise ValueError(f"aspect model {kind!r}: expected one of {sorted(ASPECT_MODELS)}")
    span, length = ASPECT_MODELS[kind]
    return aircraft_silhouette(kind, span / length, 1.0)   # unit length


def seen_centroid_offsets_px(kind: str, camera: Camera, site_enu, points_enu, vel_enu,
                             length_m) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Render the silhouette at each point and measure its image centroid.

    Parameters
    ----------
    kind : key of :data:`ASPECT_MODELS`
    camera : the site's camera; ``site_enu`` (3,) its position, ENU metres
    points_enu : (n, 3) the aircraft's reference point; ``vel_enu`` (n, 3) its velocity
    length_m : scalar or (n,) aircraft length, m

    Returns
    -------
    du_px, dv_px : (n,) image centroid minus the reference point's pixel (NaN off the image)
    area_px : (n,) image area of the silhouette, px
    ref_uv : (n, 2) the reference point's pixel
    """
    from skyfix.simulate.shapes import coverage_raster

    sil = _silhouette(kind)
    P = np.asarray(points_enu, float).reshape(-1, 3)
    n = len(P)
    axes = body_axes(np.asarray(vel_enu, float).reshape(-1, 3))
    L = np.broadcast_to(np.asarray(length_m, float), (n,))
    rel = P - np.asarray(site_enu, float)
    pts = rel[:, None, :] + np.einsum("tij,pj->tpi", axes, sil.points) * L[:, None, None]
    u, v = camera.enu_to_pixel(pts.reshape(-1, 3))
    uv = np.stack([u, v], -1).reshape(n, -1, 2)
    u0, v0 = camera.enu_to_pixel(rel)
    du = np.full(n, np.nan)
    dv = np.full(n, np.nan)
    area = np.full(n, np.nan)
    W, H = camera.width_px, camera.height_px
    for i in range(n):
        q = uv[i]
        if not np.isfinite(q).all():
            continue
        lo = np.floor(q.min(0)).astype(int) - 1
        hi = np.ceil(q.max(0)).astype(int) + 2
        if (hi - lo).max() > 2 * max(W, H):
            continue
        # rasterized as skyfix simulate draws an aircraft (4x supersampled); see the module
        # docstring on parts seen edge-on
        a = coverage_raster(np.split(q, sil.splits), sil.alphas, lo[0], lo[1],
                            hi[0] - lo[0], hi[1] - lo[1])
        tot = float(a.sum())
        if tot <= 0:
            continue
        du[i] = float((a.sum(0) * np.arange(lo[0], hi[0])).sum()) / tot - u0[i]
        dv[i] = float((a.sum(1) * np.arange(lo[1], hi[1])).sum()) / tot - v0[i]
        area[i] = tot
    return du, dv, area, np.stack([u0, v0], -1)


def _running_median(x: np.ndarray, k: int) -> np.ndarray:
    import pandas as pd

    return pd.Series(x).rolling(k, center=True, min_periods=1).median().to_numpy()


def aspect_corrected_rays(kind: str, tracks: list, sites_enu: list, points_enu: list,
                          vel_enu: list, inside: list) -> tuple[list[np.ndarray], float]:
    """Rays of one aircraft's site tracks moved from the seen centroid to the reference point.

    Parameters
    ----------
    kind : key of :data:`ASPECT_MODELS`
    tracks : the aircraft's RayTracks (one per site), each with ``camera`` and ``area_px``
    sites_enu : (3,) position of each track's site
    points_enu, vel_enu : (n_k, 3) the located position and velocity at each track's samples
    inside : (n_k,) bool, the samples to correct (within the located epochs)

    Returns
    -------
    rays : list of (n_k, 3) unit ENU rays (unchanged where not corrected: samples slower
        than ``MIN_SPEED_MPS``, whose nose direction is unknown)
    length_m : the aircraft's length measured from the blobs' areas (NaN: nothing corrected,
        also when it lies outside ``LENGTH_RANGE_M``)
    """
    # size: every SIZE_STRIDE-th sample rendered at the nominal length, then at the length
    # that implies; a render's edge pixels make its area grow slower than the length
    # squared, so the second render's growth sets the exponent of the final step
    samples = [(tr, s, P[sub], V[sub], tr.area_px[sub]) for tr, s, P, V, ins in
               zip(tracks, sites_enu, points_enu, vel_enu, inside)
               if tr.camera is not None and len(sub := np.flatnonzero(ins)[::SIZE_STRIDE])]
    if not samples:
        return [tr.rays_enu for tr in tracks], float("nan")
    meas = np.concatenate([m for *_, m in samples])

    def areas(length):
        return np.concatenate([seen_centroid_offsets_px(kind, tr.camera, s, P, V, length)[2]
                               for tr, s, P, V, _ in samples])

    L0 = ASPECT_MODELS[kind][1]
    A0 = areas(L0)
    ok = (meas >= MIN_AREA_PX) & np.isfinite(A0) & (A0 > 0)
    if not ok.any():
        return [tr.rays_enu for tr in tracks], float("nan")
    L1 = L0 * float(np.median(np.sqrt(meas[ok] / A0[ok])))
    A1 = areas(L1)
    ok &= np.isfinite(A1) & (A1 > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        alpha = np.log(A1[ok] / A0[ok]) / np.log(L1 / L0) if abs(np.log(L1 / L0)) > 1e-3 else 2.0
        alpha = np.clip(alpha, 1.0, 2.5)
    length_m = float(np.median(L1 * (meas[ok] / A1[ok]) ** (1.0 / alpha)))
    if not LENGTH_RANGE_M[0] <= length_m <= LENGTH_RANGE_M[1]:
        return [tr.rays_enu for tr in tracks], float("nan")
    out = []
    for tr, s, P, V, ins in zip(tracks, sites_enu, points_enu, vel_enu, inside):
        rays = tr.rays_enu.copy()
        if tr.camera is not None and ins.any():
            du, dv, _, ref = seen_centroid_offsets_px(kind, tr.camera, s, P[ins], V[ins],
                                                      length_m)
            du = _running_median(du, SMOOTH_SAMPLES)
            dv = _running_median(dv, SMOOTH_SAMPLES)
            good = (np.isfinite(du) & np.isfinite(dv)
                    & (np.linalg.norm(V[ins], axis=-1) >= MIN_SPEED_MPS))
            # the ray's shift: from the rendered centroid's direction to the reference's
            c = tr.camera
            shift = (c.pixel_to_ray_enu(ref[:, 0], ref[:, 1])
                     - c.pixel_to_ray_enu(ref[:, 0] + du, ref[:, 1] + dv))
            idx = np.flatnonzero(ins)[good]
            d = rays[idx] + shift[good]
            rays[idx] = d / np.linalg.norm(d, axis=-1, keepdims=True)
        out.append(rays)
    return out, length_m
