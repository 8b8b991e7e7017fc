"""Per-site ray tracks: one identified aircraft track at one site, as unit ENU rays in time.

A :class:`RayTrack` holds the site-clock stamps, the unit rays and each ray's 1-sigma angular
error. It interpolates onto arbitrary times with a C1 (Akima) interpolant of the ray's
Cartesian components, renormalized: no azimuth wrap, no pole at the zenith. Dropped frames
are bridged; gaps longer than ``max_gap_s`` give invalid samples.

Per-ray noise is measured from the track itself (plus ``sigma_size_fraction`` of the blob's
linear extent, the larger side of its box, for extended objects whose visual centroid wanders over the body): the robust scatter of each pixel sample
about the line through its two neighbours (second differences; the aircraft's own motion
curves a 30 fps track by hundredths of a pixel), in a sliding window, so a ray's sigma
follows the detection quality along the track (small far blobs, clouds, large near blobs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.interpolate import Akima1DInterpolator, make_smoothing_spline
from scipy.signal import savgol_filter

from skyfix.camera import Camera
from skyfix.errors import DataError
from skyfix.fuse.config import FuseConfig

__all__ = ["RayTrack", "pixel_noise_px", "tracks_from_table", "merge_tracks"]


@dataclass
class RayTrack:
    """One site's track of one object.

    Attributes
    ----------
    site : site name
    track_id : the identify stage's track id at that site (a list for merged fragments)
    t_s : (n,) site-clock stamps, strictly increasing, UTC POSIX seconds
    rays_enu : (n, 3) unit ENU rays
    sigma_rad : (n,) 1-sigma angular error of each ray (all of it)
    sigma_corr_rad : (n,) the part of sigma_rad that is correlated in time (an extended
        object's centroid wander), which smoothing does not average away
    extent_rad : (n,) angular extent of the blob (larger bbox side), 0 when unknown; the
        clock fit's aspect-difference error model scales with it
    px_rad : (n,) angular size of one pixel at each sample (rad), 0 when unknown (the
        extent-consistency test's pixel tolerance, skyfix.fuse.core)
    sigma_extent_rad : (n,) the part of sigma_rad added by the extent-consistency test
        (:func:`skyfix.fuse.core.extent_consistency`): a blob larger than the object it
        should be (merged with something, smeared) has its centroid off by up to half the
        excess; correlated in time like the centroid wander
    area_px : (n,) the blob's area in pixels, 0 when unknown; ``camera`` the site's camera
        (None when unknown). The aspect correction (:mod:`skyfix.fuse.aspect`) renders the
        aircraft's silhouette through the camera and sizes it from the areas
    """

    site: str
    track_id: int | tuple
    t_s: np.ndarray
    rays_enu: np.ndarray
    sigma_rad: np.ndarray
    sigma_corr_rad: np.ndarray | None = None
    extent_rad: np.ndarray | None = None
    px_rad: np.ndarray | None = None
    sigma_extent_rad: np.ndarray | None = None
    area_px: np.ndarray | None = None
    camera: Camera | None = None

    def __post_init__(self) -> None:
        order = np.argsort(self.t_s, kind="stable")
        t = np.asarray(self.t_s, float)[order]
        keep = np.concatenate([[True], np.diff(t) > 0])
        self.t_s = t[keep]
        r = np.asarray(self.rays_enu, float)[order][keep]
        self.rays_enu = r / np.linalg.norm(r, axis=-1, keepdims=True)
        self.sigma_rad = np.broadcast_to(np.asarray(self.sigma_rad, float),
                                         (len(order),))[order][keep].copy()
        sc = 0.0 if self.sigma_corr_rad is None else self.sigma_corr_rad
        self.sigma_corr_rad = np.broadcast_to(np.asarray(sc, float),
                                              (len(order),))[order][keep].copy()
        ex = 0.0 if self.extent_rad is None else self.extent_rad
        self.extent_rad = np.broadcast_to(np.asarray(ex, float),
                                          (len(order),))[order][keep].copy()
        pr = 0.0 if self.px_rad is None else self.px_rad
        self.px_rad = np.broadcast_to(np.asarray(pr, float), (len(order),))[order][keep].copy()
        se = 0.0 if self.sigma_extent_rad is None else self.sigma_extent_rad
        self.sigma_extent_rad = np.broadcast_to(np.asarray(se, float),
                                                (len(order),))[order][keep].copy()
        ar = 0.0 if self.area_px is None else self.area_px
        self.area_px = np.broadcast_to(np.asarray(ar, float), (len(order),))[order][keep].copy()
        self._segments = None
        self._seg_gap = None

    @property
    def t_start_s(self) -> float:
        return float(self.t_s[0])

    @property
    def t_end_s(self) -> float:
        return float(self.t_s[-1])

    def __len__(self) -> int:
        return len(self.t_s)

    def subset(self, keep: np.ndarray) -> "RayTrack":
        """The track at the samples where ``keep`` (n,) is True."""
        return RayTrack(self.site, self.track_id, self.t_s[keep], self.rays_enu[keep],
                        self.sigma_rad[keep], self.sigma_corr_rad[keep], self.extent_rad[keep],
                        self.px_rad[keep], self.sigma_extent_rad[keep], self.area_px[keep],
                        self.camera)

    def with_rays(self, rays_enu: np.ndarray) -> "RayTrack":
        """The same track with other rays (n, 3) at its samples."""
        return RayTrack(self.site, self.track_id, self.t_s, rays_enu, self.sigma_rad,
                        self.sigma_corr_rad, self.extent_rad, self.px_rad,
                        self.sigma_extent_rad, self.area_px, self.camera)

    def _build(self, max_gap_s: float):
        if self._segments is not None and self._seg_gap == max_gap_s:
            return self._segments
        t = self.t_s
        cuts = np.flatnonzero(np.diff(t) > max_gap_s) + 1
        segs = []
        for a, b in zip(np.concatenate([[0], cuts]), np.concatenate([cuts, [len(t)]])):
            if b - a >= 3:
                f = Akima1DInterpolator(t[a:b], self.rays_enu[a:b], axis=0)
            elif b - a == 2:
                f = None  # linear
            else:
                continue
            segs.append((a, b, f))
        self._segments, self._seg_gap = segs, max_gap_s
        return segs

    def sample(self, t_query_s, max_gap_s: float, method: str = "akima"
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rays (m, 3), sigma_rad (m,) and valid (m,) at site-clock times ``t_query_s`` (m,).

        Invalid (NaN rays) outside the track and inside gaps longer than ``max_gap_s``.
        ``method="akima"``: C1 interpolant, sigma of the nearest raw samples (see
        skyfix.fuse.core on why). ``method="linear"``: normalized linear interpolation
        between the two neighbouring frames with the interpolated ray's own sigma,
        ``sigma sqrt((1 - a)^2 + a^2)``, so that a chi-square of interpolated rays has the
        same expectation whatever the interpolation phase ``a`` (the clock fit needs that).
        """
        tq = np.asarray(t_query_s, float)
        t = self.t_s
        if method == "linear":
            i1 = np.clip(np.searchsorted(t, tq, side="right"), 1, len(t) - 1)
            i0 = i1 - 1
            dt = t[i1] - t[i0]
            a = (tq - t[i0]) / dt
            valid = (a >= 0) & (a <= 1) & (dt <= max_gap_s)
            a = np.clip(a, 0, 1)
            rays = (1 - a)[:, None] * self.rays_enu[i0] + a[:, None] * self.rays_enu[i1]
            rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
            sig = np.sqrt(((1 - a) * self.sigma_rad[i0]) ** 2 + (a * self.sigma_rad[i1]) ** 2)
            return (np.where(valid[:, None], rays, np.nan), np.where(valid, sig, np.nan), valid)
        rays = np.full(tq.shape + (3,), np.nan)
        valid = np.zeros(tq.shape, bool)
        for a, b, f in self._build(max_gap_s):
            m = (tq >= t[a]) & (tq <= t[b - 1])
            if not m.any():
                continue
            if f is None:
                w = ((tq[m] - t[a]) / (t[a + 1] - t[a]))[:, None]
                rays[m] = (1 - w) * self.rays_enu[a] + w * self.rays_enu[a + 1]
            else:
                rays[m] = f(tq[m])
            valid |= m
        n = np.linalg.norm(rays, axis=-1, keepdims=True)
        rays = rays / np.where(valid[..., None], n, 1.0)
        sigma = np.interp(tq, t, self.sigma_rad)
        return rays, np.where(valid, sigma, np.nan), valid

    def ray_rate(self, t_query_s, max_gap_s: float, bandwidth_s: float = 0.3) -> np.ndarray:
        """Smoothed time derivative of the unit ray (m, 3), 1/s (0 where unknown).

        From a cubic smoothing spline of each component (``lam = density * bandwidth^4``),
        so that it carries the motion, not the frame-to-frame noise.
        """
        if getattr(self, "_rate", None) is None:
            t = self.t_s
            cuts = np.flatnonzero(np.diff(t) > max_gap_s) + 1
            segs = []
            for a, b in zip(np.concatenate([[0], cuts]), np.concatenate([cuts, [len(t)]])):
                if b - a < 8:
                    continue
                ts = t[a:b] - t[a]
                lam = (b - a) / max(ts[-1], 1e-9) * bandwidth_s ** 4
                fs = [make_smoothing_spline(ts, self.rays_enu[a:b, c], lam=lam).derivative()
                      for c in range(3)]
                segs.append((t[a], t[b - 1], fs))
            self._rate = segs
        tq = np.asarray(t_query_s, float)
        out = np.zeros(tq.shape + (3,))
        for t0, t1, fs in self._rate:
            m = (tq >= t0) & (tq <= t1)
            if m.any():
                out[m] = np.stack([f(tq[m] - t0) for f in fs], axis=-1)
        return out

    def angular_rate_rad_s(self, t_query_s, max_gap_s: float) -> np.ndarray:
        """|d ray / dt| (rad/s) at ``t_query_s`` by central differences (NaN where invalid)."""
        tq = np.asarray(t_query_s, float)
        h = 0.05
        r0, _, v0 = self.sample(tq - h, max_gap_s)
        r1, _, v1 = self.sample(tq + h, max_gap_s)
        rate = np.linalg.norm(r1 - r0, axis=-1) / (2 * h)
        return np.where(v0 & v1, rate, np.nan)


def pixel_noise_px(t_s: np.ndarray, u_px: np.ndarray, v_px: np.ndarray, window: int,
                   floor_px: float, default_px: float, lowfreq_window: int = 0) -> np.ndarray:
    """Per-sample 1-sigma pixel noise (isotropic, px) measured from the track itself.

    Each interior sample's deviation from the straight line through its neighbours has
    variance ``sigma^2 (1 + a^2 + (1 - a)^2)`` (``a`` its time fraction between them, 1/2
    for a uniform track); the robust (MAD) scale over a sliding window of ``window`` samples
    gives a local sigma. Tracks shorter than 5 samples get ``default_px``.

    Second differences see only the part of the noise that changes from frame to frame. A
    centroid that sticks for a few frames and then jumps (a compressed video's skipped
    blocks, a sub-pixel blob on a slow approach) has most of its error at lower frequency:
    with ``lowfreq_window`` (odd, >= 5 samples) the deviations from a local quadratic
    (Savitzky-Golay, that many samples; scaled to be unbiased for white noise) give a second
    estimate, which a sample takes where it is clearly (1.5x) the larger.
    """
    t = np.asarray(t_s, float)
    n = len(t)
    if n < 5:
        return np.full(n, float(default_px))
    a = (t[1:-1] - t[:-2]) / (t[2:] - t[:-2])
    scale = np.sqrt(1 + a ** 2 + (1 - a) ** 2)
    du = (u_px[1:-1] - ((1 - a) * u_px[:-2] + a * u_px[2:])) / scale
    dv = (v_px[1:-1] - ((1 - a) * v_px[:-2] + a * v_px[2:])) / scale
    dev = np.concatenate([np.abs(du), np.abs(dv)])
    # |N(0, s)| has median 0.6745 s; per sample, pool u and v in the window
    s = pd.Series(np.abs(du) + np.abs(dv))
    w = max(5, min(window, n - 2))
    med = s.rolling(w, center=True, min_periods=3).median().to_numpy()
    med_global = np.median(dev) / 0.6745
    # median of |X| + |Y| for independent X, Y ~ N(0, 1) is 1.4863 (computed numerically)
    local = med / 1.4863
    local = np.where(np.isfinite(local), local, med_global)
    out = np.concatenate([[local[0]], local, [local[-1]]])
    W = int(lowfreq_window)
    if W >= 5 and n >= W + 2:
        W |= 1
        h0 = savgol_filter(np.eye(W)[W // 2], W, 2)[W // 2]  # the fit's own weight
        k = 1.0 / np.sqrt(1.0 - h0)
        uu, vv = np.asarray(u_px, float), np.asarray(v_px, float)
        # twice: the second time with wild samples (a blob on clutter) replaced by their
        # neighbours, so that one does not raise the estimate of the samples around it
        for _ in range(2):
            ru = (uu - savgol_filter(uu, W, 2, mode="interp")) * k
            rv = (vv - savgol_filter(vv, W, 2, mode="interp")) * k
            bad = np.abs(ru) + np.abs(rv) > 8.0 * np.maximum(out, floor_px) * 1.4863
            if not bad.any() or bad.all():
                break
            idx = np.arange(n)
            uu = np.where(bad, np.interp(idx, idx[~bad], uu[~bad]), uu)
            vv = np.where(bad, np.interp(idx, idx[~bad], vv[~bad]), vv)
        wl = max(5, min(window, n))
        lf = (pd.Series(np.abs(ru) + np.abs(rv)).rolling(wl, center=True, min_periods=3)
              .median().bfill().ffill().to_numpy() / 1.4863)
        # only where clearly larger: on white noise the two estimates agree within their
        # scatter, and the larger of two noisy estimates would bias sigma up
        out = np.where(np.isfinite(lf) & (lf > 1.5 * out), lf, out)
    return np.maximum(out, floor_px)


def tracks_from_table(df: pd.DataFrame, site: str, camera: Camera | None,
                      config: FuseConfig, file=None) -> list[RayTrack]:
    """Ray tracks of one site from an identify table (detection columns + track_id, class).

    Keeps rows with ``class == config.aircraft_class``, ``confidence >= min_confidence`` and
    ``track_id >= 0``; tracks with fewer than ``min_track_detections`` rows are dropped.
    ``camera`` converts the measured pixel noise to angles (``Camera.angular_sigma_rad``);
    without one, 1 px is taken as 1/275 rad (a 960 px, 200 degree fish-eye).
    """
    need = {"t_unix_s", "track_id", "class", "u_px", "v_px"}
    missing = need - set(df.columns)
    if missing:
        raise DataError(file, f"identify table is missing columns {sorted(missing)}")
    if not {"ray_e", "ray_n", "ray_u"} <= set(df.columns):
        if not {"azimuth_deg", "elevation_deg"} <= set(df.columns):
            raise DataError(file, "identify table has neither ray_e/ray_n/ray_u nor "
                                  "azimuth_deg/elevation_deg columns")
    sel = (df["class"] == config.aircraft_class) & (df["track_id"] >= 0)
    if "confidence" in df.columns:
        sel &= df["confidence"].fillna(0) >= config.min_confidence
    d = df.loc[sel]
    if config.occluded_frac_max < 1 and "occluded_frac" in d.columns:
        occ = _occluded(d, config.occluded_frac_max, config.occluded_hold_s)
        if config.occluded_sigma_fraction > 0:
            d = d.assign(_occluded=occ.astype(float))
        else:
            d = d.loc[~occ]
    out = []
    for tid, g in d.groupby("track_id", sort=True):
        g = g.sort_values("t_unix_s")
        g = g.groupby("t_unix_s", sort=True).mean(numeric_only=True).reset_index()
        if len(g) < config.min_track_detections:
            continue
        if {"ray_e", "ray_n", "ray_u"} <= set(g.columns):
            rays = g[["ray_e", "ray_n", "ray_u"]].to_numpy(float)
        else:
            az = np.radians(g["azimuth_deg"].to_numpy(float))
            el = np.radians(g["elevation_deg"].to_numpy(float))
            rays = np.column_stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)])
        t = g["t_unix_s"].to_numpy(float)
        u = g["u_px"].to_numpy(float)
        v = g["v_px"].to_numpy(float)
        if not (np.isfinite(rays).all() and np.isfinite(t).all()):
            raise DataError(file, f"track {tid} has non-finite rays or times")
        spx = pixel_noise_px(t, u, v, config.noise_window, config.sigma_px_floor,
                             config.sigma_px_default, config.noise_lowfreq_window)
        size = _blob_size_px(g)
        corr_px = np.zeros_like(spx)
        if size is not None and config.sigma_size_fraction > 0:
            # an extended object's visual centroid is not a fixed point of its body: it
            # moves over the body as the aspect changes and differs between sites
            corr_px = config.sigma_size_fraction * size
        px_rad = camera.angular_sigma_rad(u, v, 1.0) if camera is not None else 1 / 275.0
        occ_px = 0.0
        if "_occluded" in g.columns and size is not None:
            # a partly hidden blob: its centroid is off by a fraction of its extent, in
            # runs (kept as the slowly varying extent term, as extent_consistency does)
            occ_px = np.where(g["_occluded"].to_numpy(float) > 0,
                              config.occluded_sigma_fraction * size, 0.0)
        area = g["area_px"].to_numpy(float) if "area_px" in g.columns else 0.0
        out.append(RayTrack(site, int(tid), t, rays, px_rad * np.hypot(np.hypot(spx, corr_px),
                                                                        occ_px),
                            px_rad * corr_px, px_rad * (size if size is not None else 0.0),
                            px_rad, px_rad * occ_px, area, camera))
    return out


OCCLUDED_RUN_FRACTION = 0.25  # see _occluded


def _occluded(d: pd.DataFrame, frac_max: float, hold_s: float) -> np.ndarray:
    """Rows of ``d`` (track_id, t_unix_s, occluded_frac) whose blob is partly hidden.

    With ``hold_s`` = 0: ``occluded_frac`` above ``frac_max``. Else a row is flagged when at
    least ``OCCLUDED_RUN_FRACTION`` of its track's rows within ``hold_s`` of it are above
    ``frac_max``: an aircraft going behind a tree stays partly hidden for a while and some
    of its blobs escape the test, while a single blob over the limit in a free pass is a
    faint edge of a far aircraft, not static structure.
    """
    occ = d["occluded_frac"].fillna(0).to_numpy(float) > frac_max
    if hold_s <= 0 or not occ.any():
        return occ
    out = np.zeros(len(d), bool)
    tid = d["track_id"].to_numpy()
    t = d["t_unix_s"].to_numpy(float)
    for k in np.unique(tid[occ]):
        rows = np.nonzero(tid == k)[0]
        rows = rows[np.argsort(t[rows], kind="stable")]
        tk = t[rows]
        c = np.concatenate([[0], np.cumsum(occ[rows])])
        lo = np.searchsorted(tk, tk - hold_s, side="left")
        hi = np.searchsorted(tk, tk + hold_s, side="right")
        out[rows] = (c[hi] - c[lo]) >= OCCLUDED_RUN_FRACTION * (hi - lo)
    return out


def _blob_size_px(g: pd.DataFrame) -> np.ndarray | None:
    """Linear extent of each detection's blob, px: the larger side of its bounding box.

    The visual centroid of an extended object wanders over the object's extent (its length
    or span, as the aspect changes), not over ``sqrt(area)``: a thin airframe seen from
    below fills ~15 % of its box, so ``sqrt(area)`` understates its extent 2-3 times.
    Measured on the atsugi simulation (2026-12-12): blobs 170-180 px across at 45-100 m had
    their centroid 11-17 px (6-9 % of the extent) from the aircraft's reference point.
    Falls back to ``sqrt(area_px)`` when the table has no bounding box.
    """
    if {"bbox_w_px", "bbox_h_px"} <= set(g.columns):
        return np.maximum(g["bbox_w_px"].to_numpy(float), g["bbox_h_px"].to_numpy(float))
    if "area_px" in g.columns:
        return np.sqrt(np.clip(g["area_px"].to_numpy(float), 0, None))
    return None


def merge_tracks(parts: list[RayTrack]) -> RayTrack:
    """One RayTrack from fragments of the same object at one site (by time); its
    ``track_id`` is the flat tuple of the fragments' ids (merged fragments included)."""
    if len(parts) == 1:
        return parts[0]
    return RayTrack(parts[0].site, tuple(int(i) for p in parts for i in
                                         (p.track_id if isinstance(p.track_id, tuple)
                                          else (p.track_id,))),
                    np.concatenate([p.t_s for p in parts]),
                    np.concatenate([p.rays_enu for p in parts]),
                    np.concatenate([p.sigma_rad for p in parts]),
                    np.concatenate([p.sigma_corr_rad for p in parts]),
                    np.concatenate([p.extent_rad for p in parts]),
                    np.concatenate([p.px_rad for p in parts]),
                    np.concatenate([p.sigma_extent_rad for p in parts]),
                    np.concatenate([p.area_px for p in parts]), parts[0].camera)
