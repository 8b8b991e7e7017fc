"""Tracking of one site's detections on the sphere of viewing directions.

State of a track: unit ENU ray ``p`` (3) and its rate ``v`` (3, rad/s, tangent to the sphere),
constant-velocity model with white-noise acceleration. Measurements are the detections' unit
rays, compared in the tangent plane of the predicted direction (two angles, radians): an
extended Kalman filter with ``h(x) = p / |p|``. No azimuth anywhere, so nothing wraps at
north and nothing is singular at the zenith.

Each frame (time ``t_unix_s``): predict every live track to ``t``; gate detections with the
Mahalanobis distance (chi-square, 2 dof); assign with ``scipy.optimize.linear_sum_assignment``
on ``d^2 + ln det S`` (confirmed tracks first, then tentative ones); start tentative tracks
on what is left. A confirmed track coasts through gaps of up to ``max_gap_s`` (cloud, missed
detections); a tentative one dies after ``max_tentative_gap_s``. Tracks shorter than
``min_track_detections`` get ``track_id = -1``.

:func:`nearest_neighbour_tracks` is the simple baseline (greedy nearest neighbour on angular
distance, no motion model), kept for comparison in tests and benchmarks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment

from skyfix.errors import ConfigError, DataError

__all__ = ["TrackerConfig", "Tracker", "track_detections", "nearest_neighbour_tracks",
           "track_features", "rays_of"]

_BIG = 1e9


@dataclass(frozen=True)
class TrackerConfig:
    """Tracker parameters (degrees and seconds at the edge; radians inside).

    sigma_meas_deg : measurement noise per axis (barycentre jitter + lens model), degrees
    accel_noise_deg_s15 : white-noise acceleration density sqrt(q), deg / s^1.5; the rate
        std grows by this much per sqrt(second)
    max_rate_deg_s : angular rates expected up to this (sets the gate of a track's 2nd point)
    gate_chi2 : Mahalanobis gate, chi-square with 2 dof (13.8 = 99.9 %)
    max_gap_s : a confirmed track coasts this long without detections
    max_tentative_gap_s : a tentative track dies after this long without detections
    min_hits : detections to confirm a track
    min_track_detections : shorter tracks are dropped (track_id -1)
    """

    sigma_meas_deg: float = 0.25
    accel_noise_deg_s15: float = 6.0
    max_rate_deg_s: float = 60.0
    gate_chi2: float = 13.8
    max_gap_s: float = 3.0
    max_tentative_gap_s: float = 0.5
    min_hits: int = 3
    min_track_detections: int = 3

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v <= 0:
                raise ConfigError(None, f"tracker.{f.name}", "a positive number", v)

    @classmethod
    def from_dict(cls, d: dict, file=None, where: str = "tracker") -> "TrackerConfig":
        known = {f.name: f for f in fields(cls)}
        kw = {}
        for k, v in d.items():
            if k not in known:
                raise ConfigError(file, f"{where}.{k}", f"one of {sorted(known)}", k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v <= 0:
                raise ConfigError(file, f"{where}.{k}", "a positive number", v)
            kw[k] = int(v) if known[k].type in ("int", int) else float(v)
        return cls(**kw)


def rays_of(df: pd.DataFrame, file=None) -> np.ndarray:
    """Unit ENU rays (N, 3) from ``ray_e, ray_n, ray_u`` (or from azimuth/elevation)."""
    if {"ray_e", "ray_n", "ray_u"} <= set(df.columns):
        r = df[["ray_e", "ray_n", "ray_u"]].to_numpy(float)
    elif {"azimuth_deg", "elevation_deg"} <= set(df.columns):
        az, el = np.radians(df["azimuth_deg"].to_numpy(float)), np.radians(df["elevation_deg"].to_numpy(float))
        r = np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], axis=-1)
    else:
        raise DataError(file, "detections need columns ray_e, ray_n, ray_u "
                        "(or azimuth_deg, elevation_deg)")
    n = np.linalg.norm(r, axis=-1, keepdims=True)
    if not np.all(np.isfinite(r)) or np.any(n < 0.5):
        raise DataError(file, "ray_e, ray_n, ray_u must be finite unit vectors")
    return r / n


def _tangent_basis(u: np.ndarray) -> np.ndarray:
    """Orthonormal tangent basis (N, 3, 2) at unit vectors u (N, 3); smooth, no pole issue
    in use because a fresh basis is built at every prediction."""
    a = np.where(np.abs(u[:, 2:3]) < 0.9, np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    e1 = np.cross(a, u)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(u, e1)
    return np.stack([e1, e2], axis=-1)


class Tracker:
    """Multi-target tracker on viewing directions (see module docstring).

    Use :meth:`step` once per frame with that frame's unit rays, then :meth:`finish`; or
    :func:`track_detections` on a whole detection table.
    """

    def __init__(self, config: TrackerConfig | None = None):
        self.config = config or TrackerConfig()
        c = self.config
        self._r2 = math.radians(c.sigma_meas_deg) ** 2
        self._q = math.radians(c.accel_noise_deg_s15) ** 2
        self._v0 = (math.radians(c.max_rate_deg_s) / 3.0) ** 2
        self.x = np.zeros((0, 6))
        self.P = np.zeros((0, 6, 6))
        self.t_last = np.zeros(0)
        self.hits = np.zeros(0, np.int64)
        self.tid = np.zeros(0, np.int64)  # internal ids
        self._next = 0
        self.t_seen = np.zeros(0)  # time of the last detection of each track
        self.assoc: list[tuple[int, int]] = []  # (detection index, internal track id)

    # -- Kalman filter pieces, vectorized over tracks ------------------------------------
    def _predict(self, t: float) -> None:
        if len(self.x) == 0:
            return
        dt = (t - self.t_last)[:, None, None]
        I3 = np.eye(3)[None]
        F = np.block([[np.ones_like(dt) * I3, dt * I3], [np.zeros_like(dt) * I3, np.ones_like(dt) * I3]])
        Q = self._q * np.block([[dt ** 3 / 3 * I3, dt ** 2 / 2 * I3], [dt ** 2 / 2 * I3, dt * I3]])
        self.x = np.einsum("nij,nj->ni", F, self.x)
        self.P = F @ self.P @ F.transpose(0, 2, 1) + Q
        self.t_last = np.full(len(self.x), t)

    def _innovation(self, idx: np.ndarray, z: np.ndarray):
        """Tangent-plane residuals (n, m, 2), S (n, 2, 2), Sinv, H (n, 2, 6), cos angle (n, m)."""
        p = self.x[idx, :3]
        norm = np.linalg.norm(p, axis=1)
        u = p / norm[:, None]
        B = _tangent_basis(u)  # (n, 3, 2)
        H = np.zeros((len(idx), 2, 6))
        H[:, :, :3] = B.transpose(0, 2, 1) / norm[:, None, None]
        S = H @ self.P[idx] @ H.transpose(0, 2, 1) + self._r2 * np.eye(2)[None]
        y = np.einsum("nki,mk->nmi", B, z)  # B^T z: tangent components of the measurement
        cosang = u @ z.T
        return y, S, np.linalg.inv(S), H, cosang

    def _cost(self, idx: np.ndarray, z: np.ndarray):
        y, S, Sinv, H, cosang = self._innovation(idx, z)
        d2 = np.einsum("nmi,nij,nmj->nm", y, Sinv, y)
        d2 = np.where(cosang > 0, d2, _BIG)
        logdet = np.log(np.linalg.det(S))[:, None]
        return d2, d2 + logdet, (y, Sinv, H)

    def _update(self, k: int, zk: np.ndarray, y: np.ndarray, Sinv: np.ndarray, H: np.ndarray):
        P = self.P[k]
        K = P @ H.T @ Sinv
        x = self.x[k] + K @ y
        P = (np.eye(6) - K @ H) @ P
        # back onto the sphere: unit p, tangent v
        n = np.linalg.norm(x[:3])
        p = x[:3] / n
        v = x[3:] - p * (x[3:] @ p)
        self.x[k] = np.concatenate([p, v])
        self.P[k] = 0.5 * (P + P.T)

    def _spawn(self, z: np.ndarray, t: float) -> np.ndarray:
        n = len(z)
        if n == 0:
            return np.zeros(0, np.int64)
        tan = np.eye(3)[None] - z[:, :, None] * z[:, None, :]
        P = np.zeros((n, 6, 6))
        P[:, :3, :3] = self._r2 * tan + 1e-12 * np.eye(3)
        P[:, 3:, 3:] = self._v0 * tan + 1e-12 * np.eye(3)
        ids = np.arange(self._next, self._next + n)
        self._next += n
        self.x = np.concatenate([self.x, np.concatenate([z, np.zeros_like(z)], axis=1)])
        self.P = np.concatenate([self.P, P])
        self.t_last = np.concatenate([self.t_last, np.full(n, t)])
        self.hits = np.concatenate([self.hits, np.ones(n, np.int64)])
        self.tid = np.concatenate([self.tid, ids])
        self.t_seen = np.concatenate([self.t_seen, np.full(n, t)])
        return ids

    def _assign(self, idx: np.ndarray, z: np.ndarray, free: np.ndarray) -> list[tuple[int, int]]:
        """Assign free detections (indices into z) to tracks idx; returns (track row, det)."""
        if len(idx) == 0 or len(free) == 0:
            return []
        d2, cost, (y, Sinv, H) = self._cost(idx, z[free])
        gated = d2 <= self.config.gate_chi2
        if not gated.any():
            return []
        c = np.where(gated, cost, _BIG)
        rows, cols = linear_sum_assignment(c)
        out = []
        for r, cc in zip(rows, cols):
            if gated[r, cc]:
                k = idx[r]
                self._update(k, z[free[cc]], y[r, cc], Sinv[r], H[r])
                out.append((k, free[cc]))
        return out

    # -- public -----------------------------------------------------------------------------
    def step(self, t_unix_s: float, rays: np.ndarray, det_index: np.ndarray | None = None) -> None:
        """Process one frame: unit ENU rays (m, 3) at time ``t_unix_s``.

        ``det_index`` (m,) are caller's indices recorded in :attr:`assoc` (default 0..m-1).
        """
        c = self.config
        z = np.asarray(rays, float).reshape(-1, 3)
        det_index = np.arange(len(z)) if det_index is None else np.asarray(det_index)
        if len(self.x):
            alive = np.where(self.hits >= c.min_hits, c.max_gap_s, c.max_tentative_gap_s)
            keep = (t_unix_s - self.t_seen) <= alive + 1e-9
            if not keep.all():
                self.x, self.P, self.t_last = self.x[keep], self.P[keep], self.t_last[keep]
                self.hits, self.tid, self.t_seen = self.hits[keep], self.tid[keep], self.t_seen[keep]
        self._predict(t_unix_s)
        free = np.arange(len(z))
        confirmed = np.nonzero(self.hits >= c.min_hits)[0]
        tentative = np.nonzero(self.hits < c.min_hits)[0]
        matched = self._assign(confirmed, z, free)
        used = {d for _, d in matched}
        free = np.array([i for i in free if i not in used], np.int64)
        matched2 = self._assign(tentative, z, free)
        used |= {d for _, d in matched2}
        for k, d in matched + matched2:
            self.hits[k] += 1
            self.t_seen[k] = t_unix_s
            self.assoc.append((int(det_index[d]), int(self.tid[k])))
        rest = np.array([i for i in range(len(z)) if i not in used], np.int64)
        ids = self._spawn(z[rest], t_unix_s)
        for d, i in zip(rest, ids):
            self.assoc.append((int(det_index[d]), int(i)))

    def labels(self, n_detections: int) -> np.ndarray:
        """track_id per detection index (0..n-1): consecutive ids from 0 in order of first
        detection for tracks with >= min_track_detections, -1 otherwise."""
        out = np.full(n_detections, -1, np.int64)
        if not self.assoc:
            return out
        a = np.asarray(self.assoc, np.int64)
        ids, counts = np.unique(a[:, 1], return_counts=True)
        good = set(ids[counts >= self.config.min_track_detections].tolist())
        remap: dict[int, int] = {}
        for d, i in a:
            if i in good:
                if i not in remap:
                    remap[i] = len(remap)
                out[d] = remap[i]
        return out


def _frames(df: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """Row order sorted by time and the start of each time group."""
    t = df["t_unix_s"].to_numpy(float)
    if not np.all(np.isfinite(t)):
        raise DataError(None, "t_unix_s must be finite in every detection")
    order = np.argsort(t, kind="stable")
    ts = t[order]
    starts = np.concatenate([[0], np.nonzero(np.diff(ts) > 0)[0] + 1, [len(ts)]])
    return order, starts


def track_detections(df: pd.DataFrame, config: TrackerConfig | dict | None = None) -> pd.DataFrame:
    """Link one site's detections into tracks.

    Parameters
    ----------
    df : detection table (needs ``t_unix_s`` and ``ray_e, ray_n, ray_u`` or azimuth/elevation)
    config : TrackerConfig (or a dict of its fields)

    Returns
    -------
    A copy of ``df`` (same row order) with ``track_id`` (int64, -1 for no track).
    """
    if isinstance(config, dict):
        config = TrackerConfig.from_dict(config)
    out = df.copy()
    if len(df) == 0:
        out["track_id"] = np.zeros(0, np.int64)
        return out
    rays = rays_of(df)
    order, starts = _frames(df)
    t = df["t_unix_s"].to_numpy(float)
    trk = Tracker(config)
    for a, b in zip(starts[:-1], starts[1:]):
        rows = order[a:b]
        trk.step(float(t[rows[0]]), rays[rows], rows)
    out["track_id"] = trk.labels(len(df))
    return out


def nearest_neighbour_tracks(df: pd.DataFrame, *, gate_deg: float = 3.0, max_gap_s: float = 3.0,
                             min_track_detections: int = 3) -> pd.DataFrame:
    """Baseline: greedy nearest neighbour on angular distance to each track's last detection.

    No motion model; a detection joins the nearest track end within ``gate_deg`` (closest
    pairs first); tracks end after ``max_gap_s`` without detections.
    """
    out = df.copy()
    n = len(df)
    labels = np.full(n, -1, np.int64)
    if n == 0:
        out["track_id"] = labels
        return out
    rays = rays_of(df)
    order, starts = _frames(df)
    t = df["t_unix_s"].to_numpy(float)
    cos_gate = math.cos(math.radians(gate_deg))
    ends = np.zeros((0, 3))
    end_t = np.zeros(0)
    end_id = np.zeros(0, np.int64)
    raw = np.full(n, -1, np.int64)
    nxt = 0
    for a, b in zip(starts[:-1], starts[1:]):
        rows = order[a:b]
        tt = t[rows[0]]
        live = (tt - end_t) <= max_gap_s
        ends, end_t, end_id = ends[live], end_t[live], end_id[live]
        z = rays[rows]
        taken_t, taken_d = set(), set()
        if len(ends):
            cosm = ends @ z.T
            pairs = np.argwhere(cosm >= cos_gate)
            pairs = pairs[np.argsort(-cosm[pairs[:, 0], pairs[:, 1]])]
            for i, j in pairs:
                if i in taken_t or j in taken_d:
                    continue
                taken_t.add(i)
                taken_d.add(j)
                raw[rows[j]] = end_id[i]
                ends[i], end_t[i] = z[j], tt
        new = [j for j in range(len(rows)) if j not in taken_d]
        for j in new:
            raw[rows[j]] = nxt
            nxt += 1
        if new:
            ends = np.concatenate([ends, z[new]])
            end_t = np.concatenate([end_t, np.full(len(new), tt)])
            end_id = np.concatenate([end_id, raw[rows[new]]])
    ids, counts = np.unique(raw, return_counts=True)
    good = ids[counts >= min_track_detections]
    remap = {}
    for r in order:
        if raw[r] in good:
            labels[r] = remap.setdefault(int(raw[r]), len(remap))
    out["track_id"] = labels
    return out


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (rad) between unit vectors, accurate at small angles."""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def track_features(df: pd.DataFrame, *, min_step_s: float = 0.2) -> pd.DataFrame:
    """One row per track (``track_id >= 0``) with motion and appearance features.

    Columns: track_id, n_detections, t_start_unix_s, t_end_unix_s, duration_s,
    entry/exit azimuth_deg and elevation_deg, min/max elevation_deg, path_deg (summed
    great-circle steps), chord_deg (start to end), straightness (chord / path),
    rate_median_deg_s, rate_cv (std / median of the step rates: smoothness),
    curvature_deg_per_deg (mean absolute geodesic turning per degree travelled),
    gc_residual_deg (RMS distance of the rays to their best-fit great circle: a straight
    flight line projects to a great circle), area_median_px, size_trend_per_s (slope of
    ln area over time), contrast_median. Rates use steps of at least ``min_step_s``.
    """
    cols = ["track_id", "n_detections", "t_start_unix_s", "t_end_unix_s", "duration_s",
            "entry_azimuth_deg", "entry_elevation_deg", "exit_azimuth_deg",
            "exit_elevation_deg", "min_elevation_deg", "max_elevation_deg", "path_deg",
            "chord_deg", "straightness", "rate_median_deg_s", "rate_cv",
            "curvature_deg_per_deg", "gc_residual_deg", "area_median_px",
            "size_trend_per_s", "contrast_median"]
    d = df[df["track_id"] >= 0]
    if len(d) == 0:
        return pd.DataFrame({c: pd.Series(dtype="int64" if c in ("track_id", "n_detections")
                                          else "float64") for c in cols})
    rays_all = rays_of(d)
    t_all = d["t_unix_s"].to_numpy(float)
    area_all = d["area_px"].to_numpy(float) if "area_px" in d else np.full(len(d), np.nan)
    con_all = d["contrast"].to_numpy(float) if "contrast" in d else np.full(len(d), np.nan)
    rows = []
    tid_all = d["track_id"].to_numpy()
    order = np.lexsort((t_all, tid_all))
    bounds = np.concatenate([[0], np.nonzero(np.diff(tid_all[order]))[0] + 1, [len(order)]])
    for a, b in zip(bounds[:-1], bounds[1:]):
        ix = order[a:b]
        r, t = rays_all[ix], t_all[ix]
        # merge same-time detections (split blobs) by averaging
        ut, inv = np.unique(t, return_inverse=True)
        if len(ut) < len(t):
            rr = np.zeros((len(ut), 3))
            np.add.at(rr, inv, r)
            r = rr / np.linalg.norm(rr, axis=1, keepdims=True)
            t = ut
        az = np.degrees(np.mod(np.arctan2(r[:, 0], r[:, 1]), 2 * np.pi))
        el = np.degrees(np.arcsin(np.clip(r[:, 2], -1, 1)))
        steps = _angle(r[:-1], r[1:]) if len(r) > 1 else np.zeros(0)
        path = float(np.degrees(steps.sum()))
        chord = float(np.degrees(_angle(r[0], r[-1])))
        # subsample to >= min_step_s for rates and turning
        keep = [0]
        for i in range(1, len(t)):
            if t[i] - t[keep[-1]] >= min_step_s:
                keep.append(i)
        rs, tsub = r[keep], t[keep]
        if len(rs) >= 2:
            rate = np.degrees(_angle(rs[:-1], rs[1:])) / np.diff(tsub)
            med = float(np.median(rate))
            cv = float(np.std(rate) / med) if med > 0 and len(rate) >= 2 else np.nan
        else:
            med, cv = np.nan, np.nan
        if len(rs) >= 3:
            m1 = np.cross(np.cross(rs[:-2], rs[1:-1]), rs[1:-1])  # incoming direction at mid
            m2 = np.cross(np.cross(rs[1:-1], rs[2:]), rs[1:-1])   # outgoing direction at mid
            n1 = np.linalg.norm(m1, axis=1)
            n2 = np.linalg.norm(m2, axis=1)
            ok = (n1 > 1e-12) & (n2 > 1e-12)
            if ok.any():
                turn = np.arctan2(np.einsum("ij,ij->i", np.cross(m1[ok], m2[ok]), rs[1:-1][ok]),
                                  np.einsum("ij,ij->i", m1[ok], m2[ok]))
                travelled = np.degrees(_angle(rs[:-1], rs[1:])).sum()
                curv = float(np.degrees(np.abs(turn)).sum() / max(travelled, 1e-9))
            else:
                curv = np.nan
        else:
            curv = np.nan
        if len(r) >= 3:
            _, _, vt = np.linalg.svd(r, full_matrices=False)
            nrm = vt[-1]
            gc = float(np.degrees(np.sqrt(np.mean(np.arcsin(np.clip(r @ nrm, -1, 1)) ** 2))))
        else:
            gc = np.nan
        ar = area_all[ix]
        okA = np.isfinite(ar) & (ar > 0)
        if okA.sum() >= 3 and np.ptp(t_all[ix][okA]) > 0:
            trend = float(np.polyfit(t_all[ix][okA] - t_all[ix][okA][0], np.log(ar[okA]), 1)[0])
        else:
            trend = np.nan
        rows.append([int(tid_all[ix[0]]), int(len(ix)), float(t[0]), float(t[-1]),
                     float(t[-1] - t[0]), az[0], el[0], az[-1], el[-1], float(el.min()),
                     float(el.max()), path, chord, chord / path if path > 0 else np.nan,
                     med, cv, curv, gc,
                     float(np.median(ar[okA])) if okA.any() else np.nan, trend,
                     float(np.nanmedian(con_all[ix])) if np.isfinite(con_all[ix]).any() else np.nan])
    out = pd.DataFrame(rows, columns=cols)
    return out.astype({"track_id": "int64", "n_detections": "int64"})
