"""Synthetic per-site identify tables with known truth, for tests and benchmarks of fusion.

True 3D trajectories are projected through :class:`skyfix.camera.Camera` at each site's own
frame times; pixel noise, site clock offsets and jitter, dropped frames, detection gaps,
several simultaneous aircraft and one-site false tracks (birds classified as aircraft) are
added. The tables have the identify stage's columns, so they exercise the same path as real
runs. Independent of :mod:`skyfix.simulate` (which renders whole videos).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from skyfix.camera import Camera, Equidistant
from skyfix.frames import Geodetic, Runway, enu_to_geodetic, unit_enu_to_az_el
from skyfix.survey import Site, Survey

__all__ = ["Aircraft", "SceneSpec", "make_scene", "synthetic_survey", "T0_UNIX_S"]

T0_UNIX_S = 1_700_000_000.0


@dataclass(frozen=True)
class Aircraft:
    """A straight (optionally turning, constant speed) flight: ENU position at true time
    ``T0_UNIX_S + t_start_s`` is ``p0_enu``; horizontal turn rate ``turn_deg_s``."""

    p0_enu: tuple[float, float, float]
    v_enu: tuple[float, float, float]
    t_start_s: float = 0.0
    t_end_s: float = 60.0
    turn_deg_s: float = 0.0
    wingspan_m: float = 30.0

    def position(self, t_rel_s: np.ndarray) -> np.ndarray:
        """ENU positions (..., 3) at times relative to T0 (s)."""
        tau = np.asarray(t_rel_s, float) - self.t_start_s
        v = np.asarray(self.v_enu, float)
        p0 = np.asarray(self.p0_enu, float)
        if self.turn_deg_s == 0.0:
            return p0 + tau[..., None] * v
        w = np.radians(self.turn_deg_s)
        # integrate a horizontal velocity rotating clockwise at w
        ve, vn = v[0], v[1]
        de = (ve * np.sin(w * tau) - vn * (np.cos(w * tau) - 1)) / w
        dn = (vn * np.sin(w * tau) + ve * (np.cos(w * tau) - 1)) / w
        return p0 + np.stack([de, dn, v[2] * tau], axis=-1)


@dataclass
class SceneSpec:
    """What :func:`make_scene` renders (all optional but ``sites_enu``)."""

    sites_enu: dict[str, tuple[float, float, float]]
    aircraft: list[Aircraft] = field(default_factory=list)
    duration_s: float = 60.0
    fps: float = 30.0
    clock_offsets_s: dict[str, float] = field(default_factory=dict)
    clock_jitter_s: float = 0.0005
    sigma_px: float = 0.5
    drop_fraction: float = 0.02
    gap_s: dict = field(default_factory=dict)       # (site, aircraft index) -> (t0, t1) rel
    false_tracks_per_site: int = 1
    outlier_fraction: float = 0.0                   # rays replaced by a gross error
    centroid_wander_fraction: float = 0.0           # extended object: the visual centroid
    #   wanders over the body by this fraction of the blob size, slowly, differently per site
    extended_body: bool = False                     # the camera sees the centroid of the
    #   aircraft's silhouette (flat plates of its real size, perspective), not its
    #   reference point: different points of the body from different sites on a close
    #   pass (see _visual_centroid)
    max_range_m: float = 3000.0
    headings_deg: dict[str, float] = field(default_factory=dict)


def _camera(heading_deg: float) -> Camera:
    return Camera(Equidistant(px_per_deg=4.8, cx_px=479.5, cy_px=479.5, max_theta_deg=100.0),
                  width_px=960, height_px=960, heading_deg=heading_deg)


def _body_points(span_m: float):
    """Flat-plate body model, body frame (x forward, y left, z up): points (P, 3), plate
    normals (P, 3) and areas (P,) of a fuselage (top and side outlines), wings and a fin."""
    L, b = span_m, span_m
    x = np.linspace(-0.5 * L, 0.5 * L, 9)
    y = np.linspace(-0.5 * b, 0.5 * b, 10)
    pts, nrm, area = [], [], []
    for nv in ((0, 0, 1), (0, 1, 0)):                      # fuselage top and side
        pts.append(np.column_stack([x, 0 * x, 0 * x]))
        nrm.append(np.tile(nv, (len(x), 1)))
        area.append(np.full(len(x), 0.1 * L * L / len(x)))
    pts.append(np.column_stack([0 * y - 0.05 * L, y, 0 * y]))  # wings
    nrm.append(np.tile((0, 0, 1), (len(y), 1)))
    area.append(np.full(len(y), 0.15 * L * b / len(y)))
    pts.append(np.array([[-0.45 * L, 0, 0.1 * L]]))           # fin
    nrm.append(np.array([[0, 1, 0]]))
    area.append(np.array([0.03 * L * L]))
    return np.concatenate(pts), np.concatenate(nrm).astype(float), np.concatenate(area)


def _visual_centroid(ac: Aircraft, t_rel_s: np.ndarray, d_enu: np.ndarray) -> np.ndarray:
    """Site-to-visual-centroid vectors (n, 3) for site-to-reference-point vectors ``d_enu``.

    The aircraft as flat plates (``_body_points``, its real size): the image centroid of
    its silhouette is the mean of the rays to the plates' points weighted by their solid
    angle (area x |cos| / range^2, perspective). Far away every site sees about the same
    (orthographic) centroid; on a close pass the near parts weigh more and the sites'
    views differ: each sees a different point of the body, as real cameras do.
    """
    h = 1e-2
    fwd = ac.position(t_rel_s + h) - ac.position(t_rel_s - h)
    fwd /= np.linalg.norm(fwd, axis=-1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    zb = up - (fwd @ up)[:, None] * fwd
    zb /= np.linalg.norm(zb, axis=-1, keepdims=True)
    yb = np.cross(zb, fwd)
    R = np.stack([fwd, yb, zb], axis=-1)                      # (n, 3, 3) body -> ENU
    pts, nrm, area = _body_points(ac.wingspan_m)
    P = d_enu[:, None, :] + np.einsum("nij,pj->npi", R, pts)  # site -> body points
    N = np.einsum("nij,pj->npi", R, nrm)
    r = np.linalg.norm(P, axis=-1)
    u = P / r[..., None]
    w = area * np.abs(np.sum(u * N, -1)) / r ** 2
    c = np.sum(w[..., None] * u, axis=1)
    c /= np.linalg.norm(c, axis=-1, keepdims=True)
    return c * np.linalg.norm(d_enu, axis=-1, keepdims=True)


def make_scene(spec: SceneSpec, seed: int = 0):
    """Render identify tables.

    Returns (tables: site -> DataFrame, truth: DataFrame object_id, t_unix_s (true time),
    east_m, north_m, up_m; cameras: site -> Camera).
    """
    rng = np.random.default_rng(seed)
    tables, cameras = {}, {}
    truth_rows = []
    t_true = np.arange(0, spec.duration_s, 1 / spec.fps)
    for j, ac in enumerate(spec.aircraft):
        tt = t_true[(t_true >= ac.t_start_s) & (t_true <= ac.t_end_s)]
        p = ac.position(tt)
        truth_rows.append(pd.DataFrame({"object_id": j, "t_unix_s": T0_UNIX_S + tt,
                                        "east_m": p[:, 0], "north_m": p[:, 1], "up_m": p[:, 2]}))
    for si, (name, pos) in enumerate(spec.sites_enu.items()):
        cam = _camera(spec.headings_deg.get(name, float(rng.uniform(0, 360))))
        cameras[name] = cam
        o = np.asarray(pos, float)
        phase = rng.uniform(0, 1 / spec.fps)
        tt = t_true + phase
        stamps = tt + spec.clock_offsets_s.get(name, 0.0) + rng.normal(0, spec.clock_jitter_s, tt.shape)
        stamps = np.maximum.accumulate(stamps + 1e-6 * np.arange(len(tt)))
        kept = rng.random(len(tt)) >= spec.drop_fraction
        rows = []
        next_tid = 0
        objects = [("aircraft", ac, j) for j, ac in enumerate(spec.aircraft)]
        for f in range(spec.false_tracks_per_site):
            # a bird 40-120 m away, wandering, seen by this site only
            c = o + np.array([*rng.uniform(-80, 80, 2), rng.uniform(30, 80)])
            t0 = rng.uniform(0, max(spec.duration_s - 15, 1))
            objects.append(("bird", (c, t0, rng.uniform(0, 2 * np.pi)), -1 - f))
        for kind, obj, oid in objects:
            if kind == "aircraft":
                m = (tt >= obj.t_start_s) & (tt <= obj.t_end_s)
                p = obj.position(tt)
                size = obj.wingspan_m
            else:
                c, t0, ph = obj
                m = (tt >= t0) & (tt <= t0 + 12)
                tau = tt - t0
                p = c + np.stack([15 * np.sin(0.5 * tau + ph), 12 * np.cos(0.4 * tau),
                                  3 * np.sin(0.9 * tau)], axis=-1)
                size = 0.6
            d = p - o
            if spec.extended_body and kind == "aircraft":
                d = _visual_centroid(obj, tt, d)
            rng_m = np.linalg.norm(d, axis=-1)
            m &= kept & cam.in_view(d) & (rng_m < spec.max_range_m)
            g = spec.gap_s.get((name, oid))
            if g is not None:
                m &= ~((tt >= g[0]) & (tt <= g[1]))
            idx = np.flatnonzero(m)
            if len(idx) < 2:
                continue
            u, v = cam.enu_to_pixel(d[idx])
            u = u + rng.normal(0, spec.sigma_px, len(idx))
            v = v + rng.normal(0, spec.sigma_px, len(idx))
            size_px = np.maximum(size / rng_m[idx] * 275.0, 1.0)
            if spec.centroid_wander_fraction and kind == "aircraft":
                phi = rng.uniform(0, 2 * np.pi) + rng.uniform(0.1, 0.4) * tt[idx]
                amp = spec.centroid_wander_fraction * size_px  # of the extent (bbox side)
                u = u + amp * np.cos(phi)
                v = v + amp * np.sin(phi)
            if spec.outlier_fraction and kind == "aircraft":
                bad = rng.random(len(idx)) < spec.outlier_fraction
                u[bad] += rng.choice([-1, 1], bad.sum()) * rng.uniform(8, 20, bad.sum())
            ray = cam.pixel_to_ray_enu(u, v)
            az, el = unit_enu_to_az_el(ray)
            rows.append(pd.DataFrame({
                "site": name, "video": "synthetic.mp4", "frame_index": idx.astype(np.int64),
                "t_unix_s": T0_UNIX_S + stamps[idx], "u_px": u, "v_px": v,
                "bbox_x_px": (u - size_px / 2).astype(np.int32),
                "bbox_y_px": (v - size_px / 2).astype(np.int32),
                "bbox_w_px": np.ceil(size_px).astype(np.int32),
                "bbox_h_px": np.ceil(size_px).astype(np.int32),
                # no area_px: these blobs are points (or flat plates), not the silhouettes
                # fuse's aspect correction renders, which it sizes from the blob areas
                "contrast": 40.0,
                "azimuth_deg": np.degrees(az), "elevation_deg": np.degrees(el),
                "ray_e": ray[:, 0], "ray_n": ray[:, 1], "ray_u": ray[:, 2],
                "track_id": np.int64(next_tid), "class": "aircraft",
                "confidence": 0.95 if kind == "aircraft" else 0.6,
                "object_id": oid}))
            next_tid += 1
        # one non-aircraft track that fusion must ignore
        df = pd.concat(rows, ignore_index=True) if rows else pd.DataFrame()
        if len(df):
            df = df.sort_values(["frame_index", "track_id"]).reset_index(drop=True)
            df.insert(4, "det_id", np.arange(len(df), dtype=np.int64))
        tables[name] = df
    truth = pd.concat(truth_rows, ignore_index=True) if truth_rows else pd.DataFrame()
    return tables, truth, cameras


def synthetic_survey(sites_enu: dict[str, tuple[float, float, float]],
                     cameras: dict[str, Camera], origin: Geodetic | None = None,
                     runway_heading_deg: float | None = None,
                     path: str | Path = "synthetic/survey.toml") -> Survey:
    """An in-memory :class:`Survey` for synthetic tables (no videos)."""
    origin = origin or Geodetic(35.4546, 139.4500, 60.0)
    sites = []
    for name, pos in sites_enu.items():
        p = np.asarray(pos, float)
        lat, lon, alt = enu_to_geodetic(p, origin)
        cam = cameras[name]
        sites.append(Site(name, float(lat), float(lon), float(alt), p,
                          Path(f"synthetic/{name}/camera.toml"), cam.to_dict(), cam, ()))
    runway = Runway((0.0, 0.0, 0.0), runway_heading_deg) if runway_heading_deg is not None else None
    return Survey("synthetic", Path(path), origin, tuple(sites), runway)
