"""Tracking of one site's detections on the sphere of viewing directions.

State of a track: unit ENU ray ``p`` (3) and its rate ``v`` (3, rad/s, tangent to the sphere),
constant-velocity model with white-noise acceleration. Measurements are the detections' unit
rays, compared in the tangent plane of the predicted direction (two angles, radians): an
extended Kalman filter with ``h(x) = p / |p|``. No azimuth anywhere, so nothing wraps at
north and nothing is singular at the zenith.

Each frame (time ``t_unix_s``): predict every live track to ``t``; gate detections with the
Mahalanobis distance (chi-square, 2 dof) and a blob-size ratio gate; assign with
``scipy.optimize.linear_sum_assignment`` on ``d^2 + ln det S + (ln size ratio / sigma)^2``
(confirmed tracks first, then tentative ones); start tentative tracks
on what is left. A confirmed track coasts ``coast_s``; a tentative one dies after
``max_tentative_gap_s``; pieces are joined across gaps of up to ``max_gap_s`` (cloud, missed
detections) afterwards (:meth:`Tracker.stitch`). Measurement noise grows with the blob size;
a second blob inside the extent of a moving track's blob is absorbed, tracks that move
together inside each other's extent are merged, and per frame the largest blob is the
track's detection, the others its parts (``part_of_track``). Tracks shorter than
``min_track_detections`` get ``track_id = -1``.
With ``split_depth > 0`` (6 by default; 0 = off) tracks are then cut where their motion changes
(:func:`split_where_motion_changes`: a bird that took over an aircraft's track at a crossing).
With ``stop_min_s > 0`` (1 s by default) a moving track whose end (or start) stands still on
one place is cut there (:func:`cut_where_it_stops`: an aircraft's track left on the treeline
blob the aircraft descended into), and with ``ghost_frozen_px > 0`` (0.4 px) a track's end
frozen to the pixel after it moved, the lag-difference ghost of an aircraft gone behind the
skyline, is cut the same way.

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
           "track_features", "rays_of", "rad_per_px", "blob_size_rad",
           "split_where_motion_changes", "cut_where_it_stops"]

_BIG = 1e9
_EYE3 = np.eye(3)[None]
_EPS6 = 1e-14 * np.eye(6)[None]
_I1, _I2 = np.array([1, 2, 0]), np.array([2, 0, 1])
_Z_AXIS, _X_AXIS = np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]])
# TrackerConfig fields where 0 (off) is allowed
_ZERO_OK = {"rate_accel_factor", "split_depth", "max_size_ratio", "stop_min_s",
            "size_cost_sigma_ln", "ghost_frozen_px", "ghost_min_occluded"}


def _expected(name: str) -> str:
    return "a number >= 0 (0: off)" if name in _ZERO_OK else "a positive number"


@dataclass(frozen=True)
class TrackerConfig:
    """Tracker parameters (degrees and seconds at the edge; radians inside).

    sigma_meas_deg : measurement noise per axis (barycentre jitter + lens model), degrees
    accel_noise_deg_s15 : white-noise acceleration density sqrt(q), deg / s^1.5; the rate
        std grows by this much per sqrt(second)
    rate_accel_factor, turn_ref_fps : the prediction's acceleration noise also allows, over
        each step, an angular acceleration of ``rate_accel_factor`` times the track's angular
        rate squared (rad/s^2 from rad/s; 0 = off): a straight pass at closest distance d
        turns the line of sight at 2 rate^2 tan(angle from the closest point), 2 rate^2 at
        45 deg. The rest of the model was tuned at 30 frames/s, where a step's share of
        that turn is under the noise; the term adds what a longer frame interval misses, a
        fraction ``1 - (dt_ref / dt)^4`` of it (dt: the video's median frame interval,
        dt_ref = 1 / ``turn_ref_fps``; none at or above that rate: 30 and 29.97 frames/s
        video with jittered stamps stays exactly as tuned; 45 % at 25 frames/s, 99 % at
        10). At 10 frames/s the filter's rate lagged an overhead pass (32 against 75
        deg/s) until the pass fell out of the gate and its track broke in three
        (docs/identify.md)
    max_rate_deg_s : angular rates expected up to this (sets the gate of a track's 2nd point)
    gate_chi2 : Mahalanobis gate, chi-square with 2 dof (13.8 = 99.9 %)
    coast_s : a confirmed track coasts this long without detections before it ends
    max_gap_s : track pieces separated by up to this gap (clouds, missed detections) are
        joined afterwards when their end states agree (4-dof chi-square gate ``stitch_chi2``)
    max_tentative_gap_s : a tentative track dies after this long without detections
    min_hits : detections to confirm a track
    min_track_detections : shorter tracks are dropped (track_id -1)
    size_sigma_factor : a blob's barycentre wanders with its size: the measurement noise of
        a detection is hypot(sigma_meas, size_sigma_factor * blob size), angles
    absorb_factor : a detection closer than absorb_factor * (mean half size of the two blobs)
        to a detection just assigned to a confirmed track joins that track without
        updating it (an aircraft split into several blobs stays one track), when that
        track moves at least ``absorb_min_rate_deg_s``
    merge_fraction : two tracks are merged when, at more than this fraction of their common
        frames (at least 2), they lie within each other's blob extent (the same rule as
        absorbing) and move together there (summed |step A - step B| <= 0.6 x the mean
        summed step): a large, close aircraft seen as several blobs becomes one track
    split_depth : rounds of splitting tracks where their motion changes (default 6; 0 = off):
        a track is cut in two where two great circles fit its rays far better than one
        (RMS residual >= ``split_gc_min_deg`` and both pieces together <= ``split_gc_ratio``
        of it), or where it turns back (the chords before and after the cut point more than
        ``split_reversal_deg`` apart, each > 2 deg; 120: a straight path's chords, on one
        great circle, are at most half its arc apart, < 100 deg even for a 200 deg fish-eye);
        pieces are at least ``split_min_s`` and
        ``split_min_detections`` long. Undoes identity switches where a bird crosses an
        aircraft (a track that is a bird, then the aircraft). On by default since the
        decision's climb term rejects the straight bird pieces it frees (docs/identify.md)
    max_size_ratio : a detection whose angular blob size (sizes below
        ``size_ratio_floor_deg`` count as that) differs from the size of the last blob a
        track took by more than this factor, either way, is not assigned to that track
        (0 = off). A position gate that widens with blob size otherwise lets a 15 000 px
        aircraft passing overhead join a 4 px bird's track 18 deg away, or a 17 deg blob a
        0.25 deg track 4 deg away (docs/identify.md)
    size_ratio_floor_deg : see ``max_size_ratio``
    size_cost_sigma_ln : the assignment cost (``d^2 + ln det S``) adds ``(ln(size ratio) /
        size_cost_sigma_ln)^2`` (sizes floored as for ``max_size_ratio``; 0 = off): among the
        detections and tracks the position gate lets pair, the blob of the track's size wins.
        A coasting 2 px bird's track next to a 140 px aircraft otherwise takes the
        aircraft's blob when it lies a hair closer to the bird's prediction (docs/identify.md)
    stop_min_s : a moving track whose last (or first) ``stop_min_s`` or more stand still is
        cut there (0 = off; :func:`cut_where_it_stops`): an aircraft that descends behind
        trees leaves its track on the treeline blob it merged with. The still piece
        (at least ``stop_min_detections``) has an RMS spread about its mean direction of
        at most ``stop_spread_px`` pixels; over ``stop_window_s`` before the stop the
        track moved at least ``stop_min_rate_px_s`` (the window holds at least 5
        detections, reaching back up to 2 ``stop_window_s``) and over ``stop_window_s`` after it
        at most ``stop_rate_ratio`` of that rate (a step, not the smooth deceleration of a
        helicopter coming to a hover). The still piece becomes its own track and is never
        an aircraft's (docs/identify.md)
    stop_min_detections, stop_spread_px, stop_window_s, stop_min_rate_px_s,
    stop_rate_ratio : see ``stop_min_s``
    ghost_frozen_px : the frame-difference ghost at a track's end (0 = off; needs
        ``stop_min_s > 0``): a tail of at least ``ghost_min_s`` and ``ghost_min_detections``
        (a ghost lasts about one lag period, so it may be shorter than ``stop_min_s``) of
        which at least ``ghost_frozen_fraction`` lie within ``ghost_frozen_px`` pixels of
        the tail's median direction, ``ghost_moved_px`` or more away from where the track was
        ``ghost_lookback_s`` before the tail began (or, where the track was lost for
        ``GHOST_GAP_S`` just before the tail, moving at ``ghost_moved_px / ghost_lookback_s``
        over its last detections before the gap), is cut off as a still piece. In lag mode the
        reference frame still shows an aircraft that went behind the skyline for one lag
        period: the changed region stays, the blob measured there is the static structure,
        fixed to a fraction of a pixel; a slow far aircraft's centroid drifts and wanders by
        its noise (docs/identify.md)
    ghost_min_s, ghost_min_detections, ghost_frozen_fraction, ghost_moved_px,
    ghost_lookback_s : see ``ghost_frozen_px``
    ghost_min_occluded : the tail's mean ``occluded_frac`` (the fraction of the blob's outer
        ring that is masked, cut or static structure) must be at least this (where the
        detections have that column; 0 = no such condition): a ghost sits on the structure
    """

    sigma_meas_deg: float = 0.25
    accel_noise_deg_s15: float = 4.0
    rate_accel_factor: float = 2.0
    turn_ref_fps: float = 29.0
    max_rate_deg_s: float = 60.0
    gate_chi2: float = 13.8
    coast_s: float = 0.5
    max_gap_s: float = 3.0
    stitch_chi2: float = 18.5
    max_tentative_gap_s: float = 0.5
    min_hits: int = 3
    min_track_detections: int = 3
    size_sigma_factor: float = 0.1
    absorb_factor: float = 1.0
    absorb_min_rate_deg_s: float = 2.0
    merge_fraction: float = 0.5
    split_depth: int = 6
    split_gc_min_deg: float = 1.5
    split_gc_ratio: float = 0.3
    split_reversal_deg: float = 120.0
    split_min_s: float = 3.0
    split_min_detections: int = 15
    max_size_ratio: float = 10.0
    size_ratio_floor_deg: float = 1.0
    size_cost_sigma_ln: float = 1.0
    stop_min_s: float = 1.0
    stop_min_detections: int = 20
    stop_spread_px: float = 1.5
    stop_window_s: float = 0.5
    stop_min_rate_px_s: float = 10.0
    stop_rate_ratio: float = 0.2
    ghost_frozen_px: float = 0.4
    ghost_min_s: float = 0.5
    ghost_min_detections: int = 6
    ghost_frozen_fraction: float = 0.9
    ghost_moved_px: float = 5.0
    ghost_lookback_s: float = 2.0
    ghost_min_occluded: float = 0.2

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v < 0 or (v == 0 and f.name not in _ZERO_OK):
                raise ConfigError(None, f"tracker.{f.name}", _expected(f.name), v)
        if self.ghost_frozen_fraction > 1:
            raise ConfigError(None, "tracker.ghost_frozen_fraction", "a fraction in (0, 1]",
                              self.ghost_frozen_fraction)
        if self.ghost_min_occluded > 1:
            raise ConfigError(None, "tracker.ghost_min_occluded", "a fraction in [0, 1]",
                              self.ghost_min_occluded)

    @classmethod
    def from_dict(cls, d: dict, file=None, where: str = "tracker") -> "TrackerConfig":
        known = {f.name: f for f in fields(cls)}
        kw = {}
        for k, v in d.items():
            if k not in known:
                raise ConfigError(file, f"{where}.{k}", f"one of {sorted(known)}", k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v < 0 or (v == 0 and k not in _ZERO_OK):
                raise ConfigError(file, f"{where}.{k}", _expected(k), v)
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
    a = np.where(np.abs(u[:, 2:3]) < 0.9, _Z_AXIS, _X_AXIS)
    e1 = _cross(a, u)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = _cross(u, e1)
    return np.stack([e1, e2], axis=-1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of (..., 3) arrays: np.cross's formula without its per-call overhead."""
    # component i: a[i+1] b[i+2] - a[i+2] b[i+1], the same products as the formula
    # (C order, as np.stack gives: einsum over the result sums in memory order)
    a, b = np.broadcast_arrays(a, b)
    return np.ascontiguousarray(a[..., _I1] * b[..., _I2] - a[..., _I2] * b[..., _I1])


class Tracker:
    """Multi-target tracker on viewing directions (see module docstring).

    Use :meth:`step` once per frame with that frame's unit rays, then :meth:`finish`; or
    :func:`track_detections` on a whole detection table.
    """

    def __init__(self, config: TrackerConfig | None = None,
                 frame_interval_s: float | None = None):
        self.config = config or TrackerConfig()
        c = self.config
        # share of the pass-turning term (TrackerConfig.rate_accel_factor) at this video's
        # frame interval: 0 at turn_ref_fps or faster (and when unknown)
        self.frame_interval_s = frame_interval_s
        self._turn_f = (float(np.clip(1.0 - (1.0 / (c.turn_ref_fps * frame_interval_s)) ** 4,
                                      0.0, 1.0))
                        if frame_interval_s and frame_interval_s > 0 else 0.0)
        self._r2 = math.radians(c.sigma_meas_deg) ** 2
        self._q = math.radians(c.accel_noise_deg_s15) ** 2
        self._k_acc = c.rate_accel_factor
        self._v0 = (math.radians(c.max_rate_deg_s) / 3.0) ** 2
        self._absorb_rate = math.radians(c.absorb_min_rate_deg_s)
        self.x = np.zeros((0, 6))
        self.P = np.zeros((0, 6, 6))
        self.t_last = np.zeros(0)
        self.hits = np.zeros(0, np.int64)
        self.tid = np.zeros(0, np.int64)  # internal ids
        self._next = 0
        self.t_seen = np.zeros(0)  # time of the last detection of each track
        self.size = np.zeros(0)  # angular size of the last blob each track took, rad
        self.last_state: dict[int, tuple[np.ndarray, np.ndarray, float]] = {}
        self.assoc: list[tuple[int, int]] = []  # (detection index, internal track id)

    # -- Kalman filter pieces, vectorized over tracks ------------------------------------
    def _predict(self, t) -> None:
        """Predict every track to time ``t`` (a float, or one time per track)."""
        if len(self.x) == 0:
            return
        dt1 = t - self.t_last
        n = len(dt1)
        # F = [[I, dt I], [0, I]], Q = q [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]], filled in
        # place (np.block per call cost more than the filter itself)
        d3 = np.arange(3)
        F = np.zeros((n, 6, 6))
        F[:, d3, d3] = 1.0
        F[:, d3 + 3, d3 + 3] = 1.0
        F[:, d3, d3 + 3] = dt1[:, None]
        Q = np.zeros((n, 6, 6))
        q3, q2, q1 = (self._q * (dt1 ** 3 / 3))[:, None], (self._q * (dt1 ** 2 / 2))[:, None], \
            (self._q * dt1)[:, None]
        # the line of sight's own turning (a pass's, k rate^2) as a piecewise-constant
        # acceleration over the step, the part of it that the video's frame interval
        # leaves beyond the one the rest of this model was tuned at (_turn_f)
        w = np.linalg.norm(self.x[:, 3:], axis=1)
        if self._turn_f > 0:
            qa = self._turn_f * (self._k_acc * w ** 2) ** 2
            q3 = q3 + (qa * dt1 ** 4 / 4)[:, None]
            q2 = q2 + (qa * dt1 ** 3 / 2)[:, None]
            q1 = q1 + (qa * dt1 ** 2)[:, None]
        Q[:, d3, d3] = q3
        Q[:, d3, d3 + 3] = q2
        Q[:, d3 + 3, d3] = q2
        Q[:, d3 + 3, d3 + 3] = q1
        # the mean moves along the great circle at constant angular rate (exact on the sphere)
        p, v = self.x[:, :3], self.x[:, 3:]
        a = (w * dt1)[:, None]
        safe = np.where(w > 0, w, 1.0)[:, None]
        sinc = np.where(w[:, None] > 0, np.sin(a) / safe, dt1[:, None])
        p_new = p * np.cos(a) + v * sinc
        v_new = -p * (w[:, None] * np.sin(a)) + v * np.cos(a)
        p_new /= np.linalg.norm(p_new, axis=1, keepdims=True)
        self.x = np.concatenate([p_new, v_new], axis=1)
        self.P = self._tangent_only(F @ self.P @ F.transpose(0, 2, 1) + Q, p_new)
        self.t_last = np.full(len(self.x), t)

    @staticmethod
    def _tangent_only(P: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Project covariances (n, 6, 6) onto the tangent plane at unit u (n, 3): the
        radial direction is neither observed nor part of the state's freedom."""
        Pi = _EYE3 - u[:, :, None] * u[:, None, :]
        T = np.zeros((len(u), 6, 6))
        T[:, :3, :3] = Pi
        T[:, 3:, 3:] = Pi
        P = T @ P @ T.transpose(0, 2, 1)
        return 0.5 * (P + P.transpose(0, 2, 1)) + _EPS6

    def _innovation(self, idx: np.ndarray, z: np.ndarray, r2: np.ndarray | None = None):
        """Tangent-plane residuals (n, m, 2), S (n, m, 2, 2), Sinv, H (n, 2, 6), cos (n, m)."""
        p = self.x[idx, :3]
        norm = np.linalg.norm(p, axis=1)
        u = p / norm[:, None]
        B = _tangent_basis(u)  # (n, 3, 2)
        H = np.zeros((len(idx), 2, 6))
        H[:, :, :3] = B.transpose(0, 2, 1) / norm[:, None, None]
        S0 = H @ self.P[idx] @ H.transpose(0, 2, 1)
        r2 = np.full(len(z), self._r2) if r2 is None else r2
        S = S0[:, None] + r2[None, :, None, None] * np.eye(2)
        det = S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] * S[..., 1, 0]
        Sinv = np.empty_like(S)
        Sinv[..., 0, 0], Sinv[..., 0, 1] = S[..., 1, 1], -S[..., 0, 1]
        Sinv[..., 1, 0], Sinv[..., 1, 1] = -S[..., 1, 0], S[..., 0, 0]
        Sinv /= det[..., None, None]
        y = np.einsum("nki,mk->nmi", B, z)  # B^T z: tangent components of the measurement
        cosang = u @ z.T
        return y, S, Sinv, H, cosang, det

    def _cost(self, idx: np.ndarray, z: np.ndarray, r2: np.ndarray | None = None):
        y, S, Sinv, H, cosang, det = self._innovation(idx, z, r2)
        d2 = np.einsum("nmi,nmij,nmj->nm", y, Sinv, y)
        d2 = np.where(cosang > 0, d2, _BIG)
        return d2, d2 + np.log(det), (y, Sinv, H)

    def _update(self, k: int, y: np.ndarray, Sinv: np.ndarray, H: np.ndarray):
        self._update_many(np.array([k]), y[None], Sinv[None], H[None])

    def _update_many(self, ks: np.ndarray, y: np.ndarray, Sinv: np.ndarray, H: np.ndarray):
        """Kalman update of tracks ``ks`` (distinct rows) with residuals y (n, 2), Sinv
        (n, 2, 2), H (n, 2, 6). Per track the arithmetic of a one-track update: batched
        matmuls run the same BLAS kernel per matrix, and the 1-D dot products are
        (1, 3) @ (3, 1) matmuls (BLAS dot, as ``a @ b`` and ``np.linalg.norm`` of a vector)."""
        P = self.P[ks]
        K = P @ H.transpose(0, 2, 1) @ Sinv
        x = self.x[ks] + (K @ y[:, :, None])[:, :, 0]
        P = (np.eye(6) - K @ H) @ P
        # back onto the sphere: unit p, tangent v
        n = np.sqrt((x[:, None, :3] @ x[:, :3, None])[:, 0, 0])
        p = x[:, :3] / n[:, None]
        v = x[:, 3:] - p * (x[:, None, 3:] @ p[:, :, None])[:, 0]
        self.x[ks] = np.concatenate([p, v], axis=1)
        self.P[ks] = self._tangent_only(P, p)

    def _spawn(self, z: np.ndarray, t: float, r2: np.ndarray | None = None) -> np.ndarray:
        n = len(z)
        if n == 0:
            return np.zeros(0, np.int64)
        r2 = np.full(n, self._r2) if r2 is None else r2
        tan = np.eye(3)[None] - z[:, :, None] * z[:, None, :]
        P = np.zeros((n, 6, 6))
        P[:, :3, :3] = r2[:, None, None] * tan + 1e-12 * np.eye(3)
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

    def _assign(self, idx: np.ndarray, z: np.ndarray, free: np.ndarray,
                r2: np.ndarray, size: np.ndarray | None = None) -> list[tuple[int, int]]:
        """Assign free detections (indices into z) to tracks idx; returns (track row, det)."""
        if len(idx) == 0 or len(free) == 0:
            return []
        d2, cost, (y, Sinv, H) = self._cost(idx, z[free], r2[free])
        gated = d2 <= self.config.gate_chi2
        if size is not None and self.config.max_size_ratio > 0:
            lo = math.radians(self.config.size_ratio_floor_deg)
            a = np.maximum(self.size[idx], lo)[:, None]
            b = np.maximum(size[free], lo)[None, :]
            gated &= np.maximum(a, b) <= self.config.max_size_ratio * np.minimum(a, b)
        if not gated.any():
            return []
        if size is not None and self.config.size_cost_sigma_ln > 0:
            lo = math.radians(self.config.size_ratio_floor_deg)
            a = np.maximum(self.size[idx], lo)[:, None]
            b = np.maximum(size[free], lo)[None, :]
            cost = cost + (np.log(a / b) / self.config.size_cost_sigma_ln) ** 2
        c = np.where(gated, cost, _BIG)
        rows, cols = linear_sum_assignment(c)
        ok = gated[rows, cols]
        rows, cols = rows[ok], cols[ok]
        if len(rows):  # distinct tracks: all updates at once
            self._update_many(idx[rows], y[rows, cols], Sinv[rows, cols], H[rows])
        return [(idx[r], free[cc]) for r, cc in zip(rows, cols)]

    # -- public -----------------------------------------------------------------------------
    def step(self, t_unix_s: float, rays: np.ndarray, det_index: np.ndarray | None = None,
             sigma_rad: np.ndarray | None = None, size_rad: np.ndarray | None = None) -> None:
        """Process one frame: unit ENU rays (m, 3) at time ``t_unix_s``.

        ``det_index`` (m,) are caller's indices recorded in :attr:`assoc` (default 0..m-1);
        ``sigma_rad`` (m,) per-detection measurement noise (default ``sigma_meas_deg``);
        ``size_rad`` (m,) angular blob sizes (for absorbing split blobs; default 0).
        """
        c = self.config
        z = np.asarray(rays, float).reshape(-1, 3)
        m = len(z)
        det_index = np.arange(m) if det_index is None else np.asarray(det_index)
        r2 = np.full(m, self._r2) if sigma_rad is None else np.asarray(sigma_rad, float) ** 2
        size = np.zeros(m) if size_rad is None else np.asarray(size_rad, float)
        if len(self.x):
            alive = np.where(self.hits >= c.min_hits, c.coast_s, c.max_tentative_gap_s)
            keep = (t_unix_s - self.t_seen) <= alive + 1e-9
            if not keep.all():
                self.x, self.P, self.t_last = self.x[keep], self.P[keep], self.t_last[keep]
                self.hits, self.tid, self.t_seen = self.hits[keep], self.tid[keep], self.t_seen[keep]
                self.size = self.size[keep]
        self._predict(t_unix_s)
        free = np.arange(m)
        confirmed = np.nonzero(self.hits >= c.min_hits)[0]
        tentative = np.nonzero(self.hits < c.min_hits)[0]
        matched = self._assign(confirmed, z, free, r2, size)
        used = {d for _, d in matched}
        free = np.array([i for i in free if i not in used], np.int64)
        # split blobs: what lies within the blob extent of a confirmed track's detection
        if len(matched) and len(free):
            md = np.array([d for _, d in matched])
            ang = np.arccos(np.clip(z[free] @ z[md].T, -1, 1))
            lim = c.absorb_factor * 0.5 * (size[free][:, None] + size[md][None, :]) \
                + 3 * np.sqrt(r2[free])[:, None]
            # only moving tracks absorb (a swaying tree must not swallow what passes it)
            k_rows = np.array([k for k, _ in matched])
            moving = np.linalg.norm(self.x[k_rows, 3:], axis=1) >= self._absorb_rate
            lim = np.where(moving[None, :], lim, -1.0)
            near = np.where(ang <= lim, ang, np.inf)
            best = np.argmin(near, axis=1)
            absorbed = []
            for j, b in enumerate(best):
                if np.isfinite(near[j, b]):
                    k = matched[b][0]
                    self.assoc.append((int(det_index[free[j]]), int(self.tid[k])))
                    absorbed.append(free[j])
            used |= set(absorbed)
            free = np.array([i for i in free if i not in used], np.int64)
        matched2 = self._assign(tentative, z, free, r2, size)
        used |= {d for _, d in matched2}
        for k, d in matched + matched2:
            self.hits[k] += 1
            self.t_seen[k] = t_unix_s
            self.size[k] = size[d]
            self.last_state[int(self.tid[k])] = (self.x[k].copy(), self.P[k].copy(), t_unix_s)
            self.assoc.append((int(det_index[d]), int(self.tid[k])))
        rest = np.array([i for i in range(m) if i not in used], np.int64)
        ids = self._spawn(z[rest], t_unix_s, r2[rest])
        self.size = np.concatenate([self.size, size[rest]])
        for d, i in zip(rest, ids):
            self.assoc.append((int(det_index[d]), int(i)))

    def labels(self, n_detections: int, rays: np.ndarray | None = None,
               t_unix_s: np.ndarray | None = None) -> np.ndarray:
        """track_id per detection index (0..n-1): consecutive ids from 0 in order of first
        detection for tracks with >= min_track_detections, -1 otherwise.

        With ``rays`` and ``t_unix_s`` of all detections (indexed like ``det_index``), track
        pieces are first joined across gaps of up to ``max_gap_s`` (:meth:`stitch`).
        """
        out = np.full(n_detections, -1, np.int64)
        if not self.assoc:
            return out
        a = np.asarray(self.assoc, np.int64)
        if rays is not None and t_unix_s is not None:
            join = self.stitch(a, rays, t_unix_s)
            a = a.copy()
            a[:, 1] = [join.get(int(i), int(i)) for i in a[:, 1]]
        ids, counts = np.unique(a[:, 1], return_counts=True)
        good = set(ids[counts >= self.config.min_track_detections].tolist())
        remap: dict[int, int] = {}
        for d, i in a:
            if i in good:
                if i not in remap:
                    remap[i] = len(remap)
                out[d] = remap[i]
        return out

    def _filter_backward(self, rays: np.ndarray, t: np.ndarray):
        """Filter one piece's detections backwards in time; state at its first detection,
        in reversed time (velocity points backwards)."""
        x, P = self._filter_backward_many([rays], [t])
        return x[0], P[0]

    def _filter_backward_many(self, rays_list, t_list) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_filter_backward` of several pieces at once: states (n, 6), P (n, 6, 6).

        The filters run in lockstep, one detection of every piece per round, with the
        arithmetic of the one-piece filter (the same matmul, dot and norm kernels per piece,
        so the states are bit for bit those of one filter per piece).
        """
        n = len(rays_list)
        seq_z, seq_t = [], []
        for rays, t in zip(rays_list, t_list):
            rt = -np.asarray(t, float)[::-1]  # reversed time, non-decreasing
            keep = np.r_[True, rt[1:] > rt[:-1]]  # same-time detections: the first is enough
            seq_z.append(np.asarray(rays, float)[::-1][keep])
            seq_t.append(rt[keep])
        lens = np.array([len(s) for s in seq_t])
        L = int(lens.max()) if n else 0
        Z = np.zeros((n, max(L, 1), 3))
        TT = np.zeros((n, max(L, 1)))
        for i, (z, tt) in enumerate(zip(seq_z, seq_t)):
            Z[i, :len(z)], TT[i, :len(tt)] = z, tt
        k = Tracker(self.config, self.frame_interval_s)
        k._spawn(Z[:, 0], TT[:, 0])
        eye2 = np.eye(2)
        for j in range(1, L):
            act = np.nonzero(lens > j)[0]
            w = Tracker(self.config, self.frame_interval_s)
            w.x, w.P, w.t_last = k.x[act], k.P[act], k.t_last[act]
            w._predict(TT[act, j])
            x, P, z = w.x, w.P, Z[act, j]
            m = len(act)
            # Tracker._innovation of one track and one measurement, per piece
            p = x[:, :3]
            norm = np.linalg.norm(p, axis=1)
            u = p / norm[:, None]
            B = _tangent_basis(u)
            H = np.zeros((m, 2, 6))
            H[:, :, :3] = B.transpose(0, 2, 1) / norm[:, None, None]
            S = H @ P @ H.transpose(0, 2, 1) + np.full(m, self._r2)[:, None, None] * eye2
            det = S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] * S[..., 1, 0]
            Sinv = np.empty_like(S)
            Sinv[:, 0, 0], Sinv[:, 0, 1] = S[:, 1, 1], -S[:, 0, 1]
            Sinv[:, 1, 0], Sinv[:, 1, 1] = -S[:, 1, 0], S[:, 0, 0]
            Sinv /= det[:, None, None]
            y = np.stack([np.einsum("nki,mk->nmi", B[i:i + 1], z[i:i + 1])[0, 0]
                          for i in range(m)])
            w._update_many(np.arange(m), y, Sinv, H)
            k.x[act], k.P[act], k.t_last[act] = w.x, w.P, w.t_last
        return k.x, k.P

    def stitch(self, assoc: np.ndarray, rays: np.ndarray, t_unix_s: np.ndarray) -> dict[int, int]:
        """Join confirmed track pieces across gaps: {internal id: id of the chain's head}.

        For pieces A (ends at tA) and B (starts at tB, 0 < tB - tA <= max_gap_s), A's last
        filtered state is predicted forward and B's backward-filtered first state backward
        to the middle of the gap; positions and velocities must agree within the 4-dof
        chi-square gate ``stitch_chi2``; two pieces that are both nearly still (at the faster
        one's speed the gap covers under a third of the jump between them, a jump over
        ``5 sigma_meas_deg + 1`` deg) are not joined. Pairs are chosen by
        linear_sum_assignment.
        """
        c = self.config
        ids, counts = np.unique(assoc[:, 1], return_counts=True)
        pieces = [int(i) for i, n in zip(ids, counts)
                  if n >= c.min_hits and int(i) in self.last_state]
        if len(pieces) < 2:
            return {}
        # detections of each piece: one sort by (track, detection index) instead of a scan
        # of the whole association table per piece
        o = np.lexsort((np.arange(len(assoc)), assoc[:, 1]))
        sa = assoc[o]
        lo_i = np.searchsorted(sa[:, 1], pieces, "left")
        hi_i = np.searchsorted(sa[:, 1], pieces, "right")
        det_of = {i: sa[a:b, 0] for i, a, b in zip(pieces, lo_i, hi_i)}
        t_start = {i: float(t_unix_s[det_of[i]].min()) for i in pieces}
        t_end = {i: self.last_state[i][2] for i in pieces}
        starts = sorted(pieces, key=t_start.get)
        cost = np.full((len(pieces), len(pieces)), _BIG)
        ts = np.array([t_start[i] for i in pieces])
        te = np.array([t_end[i] for i in pieces])
        first_ray = {i: rays[det_of[i][np.argmin(t_unix_s[det_of[i]])]] for i in pieces}
        end_p = np.array([self.last_state[i][0][:3] for i in pieces])
        by_start = np.argsort(ts, kind="stable")
        max_rate = math.radians(c.max_rate_deg_s)
        # candidate pairs (coarse gate: it cannot have moved faster than max_rate_deg_s in
        # the gap), then every pair's predictions to the middle of its gap at once
        pa_i, pb_i, jump = [], [], []   # jump: the angle from A's end to B's first ray
        slack = math.radians(5 * c.sigma_meas_deg + 1.0)
        for ia, A in enumerate(pieces):
            lo = np.searchsorted(ts[by_start], te[ia], side="right")
            hi = np.searchsorted(ts[by_start], te[ia] + c.max_gap_s, side="right")
            for ib in by_start[lo:hi]:
                B = pieces[ib]
                gap = ts[ib] - te[ia]
                if A == B or not (0 < gap <= c.max_gap_s):
                    continue
                ang = math.acos(min(1.0, float(end_p[ia] @ first_ray[B])))
                if ang > max_rate * gap + slack:
                    continue
                pa_i.append(ia)
                pb_i.append(int(ib))
                jump.append(ang)
        if not pa_i:
            return {}
        pa_i, pb_i = np.asarray(pa_i, np.int64), np.asarray(pb_i, np.int64)
        need = list(dict.fromkeys(pb_i.tolist()))  # first-use order
        sel = []
        for ib in need:
            d = det_of[pieces[ib]]
            sel.append(d[np.argsort(t_unix_s[d], kind="stable")][:40])
        xb_all, Pb_all = self._filter_backward_many([rays[d] for d in sel],
                                                     [t_unix_s[d] for d in sel])
        row_of = {ib: r for r, ib in enumerate(need)}
        rb = np.array([row_of[int(ib)] for ib in pb_i], np.int64)
        ta = np.array([self.last_state[pieces[ia]][2] for ia in pa_i], float)
        tb = ts[pb_i]
        tm = 0.5 * (ta + tb)
        ka = Tracker(c)
        ka.x = np.stack([self.last_state[pieces[ia]][0] for ia in pa_i])
        ka.P = np.stack([self.last_state[pieces[ia]][1] for ia in pa_i])
        ka.t_last = ta.copy()
        ka._predict(tm)
        kb = Tracker(c)
        kb.x, kb.P, kb.t_last = xb_all[rb], Pb_all[rb], -tb
        kb._predict(-tm)
        pa, va = ka.x[:, :3], ka.x[:, 3:]
        pb, vb = kb.x[:, :3], -kb.x[:, 3:]
        # the gate per pair, batched: (1, k) @ (k, 1) and (2, 3) @ (3, 1) matmuls run the
        # BLAS dot and gemv of the one-pair vector products, solve the same LAPACK gesv
        front = (pa[:, None, :] @ pb[:, :, None])[:, 0, 0] > 0
        Bt = _tangent_basis(np.ascontiguousarray(pa))  # (n, 3, 2)
        BtT = Bt.transpose(0, 2, 1)
        npair = len(pa_i)
        J = np.zeros((npair, 4, 6))
        J[:, :2, :3] = BtT
        J[:, 2:, 3:] = BtT
        r = np.concatenate([(BtT @ (pb - pa)[:, :, None])[:, :, 0],
                            (BtT @ (vb - va)[:, :, None])[:, :, 0]], axis=1)
        S = J @ (ka.P + kb.P) @ J.transpose(0, 2, 1) + 1e-12 * np.eye(4)
        sol = np.linalg.solve(S, r[:, :, None])[:, :, 0]
        d2 = (r[:, None, :] @ sol[:, :, None])[:, 0, 0]
        # two still pieces far apart are two objects (a tree crown, then another one): at
        # both of their speeds the gap covers under a third of the jump between them, which
        # the accelerations the gate allows over a long gap would otherwise bridge
        jump = np.asarray(jump)
        still = (3.0 * np.maximum(np.linalg.norm(va, axis=1), np.linalg.norm(vb, axis=1))
                 * (tb - ta) < jump) & (jump > slack)
        for j in np.nonzero(front & (d2 <= c.stitch_chi2) & ~still)[0]:
            cost[pa_i[j], pb_i[j]] = float(d2[j]) + math.log(np.linalg.det(S[j]))
        if not (cost < _BIG).any():
            return {}
        rows, cols = linear_sum_assignment(cost)
        nxt = {pieces[r]: pieces[cc] for r, cc in zip(rows, cols) if cost[r, cc] < _BIG}
        prev = {b: a for a, b in nxt.items()}
        join = {}
        for s0 in starts:
            if s0 in prev:
                continue
            cur = s0
            while cur in nxt:
                cur = nxt[cur]
                join[cur] = s0
        return join


def rad_per_px(df: pd.DataFrame, default: float = 1 / 275.0, seed: int = 0) -> float:
    """Typical angular size of a pixel (rad), measured from the table's own pixels and rays.

    Median of angle / pixel distance over pairs of detections 4-60 px apart in the same
    video; ``default`` (a 960 px, 200 degree fish-eye) when the table cannot tell.
    """
    if not {"u_px", "v_px"} <= set(df.columns) or len(df) < 2:
        return default
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(df), size=min(len(df), 400), replace=False)
    uv = df[["u_px", "v_px"]].to_numpy(float)[idx]
    r = rays_of(df.iloc[idx])
    vid = df["video"].to_numpy()[idx] if "video" in df else np.zeros(len(idx))
    dpx = np.hypot(uv[:, None, 0] - uv[None, :, 0], uv[:, None, 1] - uv[None, :, 1])
    ok = (dpx > 4) & (dpx < 60) & (vid[:, None] == vid[None, :])
    if ok.sum() < 10:
        return default
    ang = np.arccos(np.clip(r @ r.T, -1, 1))
    ratio = ang[ok] / dpx[ok]
    ratio = ratio[np.isfinite(ratio) & (ratio > 0)]
    return float(np.median(ratio)) if len(ratio) >= 10 else default


def blob_size_rad(df: pd.DataFrame) -> np.ndarray:
    """Angular size (N,) of each detection's blob: sqrt(bbox w * h) pixels times rad_per_px."""
    if not {"bbox_w_px", "bbox_h_px"} <= set(df.columns):
        return np.zeros(len(df))
    w = df["bbox_w_px"].to_numpy(float)
    h = df["bbox_h_px"].to_numpy(float)
    s = np.sqrt(np.clip(w, 0, None) * np.clip(h, 0, None))
    return np.where(np.isfinite(s), s, 0.0) * rad_per_px(df)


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
    A copy of ``df`` (same row order) with ``track_id`` (int64, -1 for no track) and
    ``part_of_track`` (int64): for a second blob of a tracked object in the same frame (a
    large aircraft split by frame differencing) the track it belongs to, with ``track_id``
    -1 (so that a track has one direction per frame); -1 otherwise.
    """
    return track_with_still_pieces(df, config)[0]


def track_with_still_pieces(df: pd.DataFrame, config: TrackerConfig | dict | None = None
                            ) -> tuple[pd.DataFrame, np.ndarray]:
    """:func:`track_detections`, plus a bool array (row order of ``df``) of the detections
    in still pieces cut off moving tracks (:func:`cut_where_it_stops`)."""
    if isinstance(config, dict):
        config = TrackerConfig.from_dict(config)
    out = df.copy()
    if len(df) == 0:
        out["track_id"] = np.zeros(0, np.int64)
        out["part_of_track"] = np.zeros(0, np.int64)
        return out, np.zeros(0, bool)
    config = config or TrackerConfig()
    rays = rays_of(df)
    order, starts = _frames(df)
    t = df["t_unix_s"].to_numpy(float)
    size_rad = blob_size_rad(df)
    sigma = np.hypot(math.radians(config.sigma_meas_deg), config.size_sigma_factor * size_rad)
    ft = t[order[starts[:-1]]]  # the frame times (_frames' groups)
    trk = Tracker(config, float(np.median(np.diff(ft))) if len(ft) > 2 else None)
    for a, b in zip(starts[:-1], starts[1:]):
        rows = order[a:b]
        trk.step(float(t[rows[0]]), rays[rows], rows, sigma[rows], size_rad[rows])
    labels = trk.labels(len(df), rays, t)
    labels = merge_overlapping(labels, rays, t, size_rad, sigma, config)
    tid, part = primary_and_parts(labels, t, size_rad)
    if config.split_depth > 0:
        tid, part = split_where_motion_changes(tid, part, t, rays, config)
    still = np.zeros(len(df), bool)
    if config.stop_min_s > 0:
        occ = df["occluded_frac"].to_numpy(float) if "occluded_frac" in df else None
        area = df["area_px"].to_numpy(float) if "area_px" in df else None
        tid, part, still = cut_where_it_stops(tid, part, t, rays, rad_per_px(df), config,
                                              occluded_frac=occ, area_px=area)
    out["track_id"], out["part_of_track"] = tid, part
    return out, still


def _split_time(t: np.ndarray, rays: np.ndarray, c: TrackerConfig) -> float | None:
    """Where to cut one track (its primary detections, sorted by time), or None."""
    n, m = len(t), c.split_min_detections
    if n < 2 * m or t[-1] - t[0] < 2 * c.split_min_s:
        return None
    k = np.arange(m, n - m + 1)  # cut before index k
    k = k[(t[k - 1] - t[0] >= c.split_min_s) & (t[-1] - t[k] >= c.split_min_s)]
    if len(k) == 0:
        return None
    # turns back: chords before and after the cut point (nearly) opposite
    c1, c2 = rays[k] - rays[0], rays[-1] - rays[k]
    l1, l2 = np.linalg.norm(c1, axis=1), np.linalg.norm(c2, axis=1)
    cos = np.sum(c1 * c2, axis=1) / np.maximum(l1 * l2, 1e-12)
    cos = np.where((l1 > math.radians(2.0)) & (l2 > math.radians(2.0)), cos, 2.0)
    j = int(np.argmin(cos))
    if cos[j] < math.cos(math.radians(c.split_reversal_deg)):
        return 0.5 * (t[k[j] - 1] + t[k[j]])
    # two great circles: smallest eigenvalue of the scatter sum(r r^T) is the sum of squared
    # distances (sines) to the best-fit great circle; prefix sums give every cut at once
    cum = np.concatenate([np.zeros((1, 3, 3)),
                          np.cumsum(rays[:, :, None] * rays[:, None, :], axis=0)])
    whole = math.sqrt(max(np.linalg.eigvalsh(cum[-1])[0], 0.0) / n)
    if whole < math.radians(c.split_gc_min_deg):
        return None
    l1 = np.maximum(np.linalg.eigvalsh(cum[k])[:, 0], 0.0)
    l2 = np.maximum(np.linalg.eigvalsh(cum[-1][None] - cum[k])[:, 0], 0.0)
    both = np.sqrt((l1 + l2) / n)
    j = int(np.argmin(both))
    if both[j] > c.split_gc_ratio * whole:
        return None
    return 0.5 * (t[k[j] - 1] + t[k[j]])


def split_where_motion_changes(track_id: np.ndarray, part_of_track: np.ndarray,
                               t: np.ndarray, rays: np.ndarray, config: TrackerConfig
                               ) -> tuple[np.ndarray, np.ndarray]:
    """Cut tracks where their motion changes (see ``TrackerConfig.split_depth``).

    ``track_id`` / ``part_of_track`` as from :func:`primary_and_parts` (one primary per
    track and time); ``rays`` unit ENU (N, 3), ``t`` seconds. Returns new ids, consecutive
    from 0 in order of first detection; parts follow their track's cut.
    """
    tid, part = np.asarray(track_id).copy(), np.asarray(part_of_track).copy()
    if not (tid >= 0).any():
        return tid, part
    nxt = int(max(tid.max(), part.max())) + 1
    todo = [int(k) for k in np.unique(tid[tid >= 0])]
    for _ in range(int(config.split_depth)):
        new = []
        for k in todo:
            r = np.nonzero(tid == k)[0]
            r = r[np.argsort(t[r], kind="stable")]
            ts = _split_time(t[r], rays[r], config)
            if ts is None:
                continue
            late = t > ts
            tid[(tid == k) & late] = nxt
            part[(part == k) & late] = nxt
            new += [k, nxt]
            nxt += 1
        todo = new
        if not todo:
            break
    return _renumber(t, tid, part)


def _renumber(t: np.ndarray, tid: np.ndarray, part: np.ndarray) -> tuple:
    """Track ids and part-of ids renumbered consecutively from 0 in order of first detection
    (a detection's own track is ``tid``, or ``part`` for a part); -1 kept."""
    own = np.where(tid >= 0, tid, part)
    remap: dict[int, int] = {}
    for i in np.argsort(t, kind="stable"):
        if own[i] >= 0:
            remap.setdefault(int(own[i]), len(remap))
    lut = lambda a: np.array([remap[int(v)] if v >= 0 else -1 for v in a], np.int64)  # noqa: E731
    return lut(tid), lut(part)


def _window_rates(t: np.ndarray, r: np.ndarray, a: np.ndarray, b: np.ndarray,
                  min_n: int) -> np.ndarray:
    """Tangential angular rate (rad/s) of a least-squares line through rays[a:b] against
    time, for every window (a, b) at once; NaN where a window has fewer than ``min_n``."""
    tc = t - t[0]
    c0 = np.arange(len(t) + 1, dtype=float)
    c1 = np.concatenate([[0.0], np.cumsum(tc)])
    c2 = np.concatenate([[0.0], np.cumsum(tc * tc)])
    cr = np.concatenate([np.zeros((1, 3)), np.cumsum(r, axis=0)])
    ctr = np.concatenate([np.zeros((1, 3)), np.cumsum(tc[:, None] * r, axis=0)])
    n = c0[b] - c0[a]
    st, stt = c1[b] - c1[a], c2[b] - c2[a]
    sr, str_ = cr[b] - cr[a], ctr[b] - ctr[a]
    den = n * stt - st * st
    ok = (n >= min_n) & (den > 1e-12 * np.maximum(n * n, 1))
    den = np.where(ok, den, 1.0)
    v = (n[:, None] * str_ - st[:, None] * sr) / den[:, None]
    m = sr / np.maximum(np.linalg.norm(sr, axis=1, keepdims=True), 1e-300)
    tang = v - np.sum(v * m, axis=1, keepdims=True) * m
    return np.where(ok, np.linalg.norm(tang, axis=1), np.nan)


def _still_tail(t: np.ndarray, r: np.ndarray, rad_px: float, c: TrackerConfig) -> int | None:
    """Index where a track's still tail starts (primaries sorted by time), or None.

    The earliest k such that rays[k:] last >= stop_min_s with >= stop_min_detections and an
    RMS spread about their mean <= stop_spread_px, the rate fitted over stop_window_s before
    k (at least 5 detections, reaching back up to 2 stop_window_s) >= stop_min_rate_px_s and
    the rate over stop_window_s from k <= stop_rate_ratio of it.
    """
    n = len(t)
    if n < c.stop_min_detections + 5 or t[-1] - t[0] < c.stop_min_s:
        return None
    k = np.arange(5, n - c.stop_min_detections + 1)
    k = k[t[-1] - t[k] >= c.stop_min_s]
    if len(k) == 0:
        return None
    # RMS chord distance of the tail's unit rays to their mean vector M: sqrt(1 - |M|^2)
    cr = np.concatenate([np.zeros((1, 3)), np.cumsum(r, axis=0)])
    mean = (cr[-1] - cr[k]) / (n - k)[:, None]
    spread = np.sqrt(np.clip(1.0 - np.sum(mean * mean, axis=1), 0.0, None))
    k = k[spread <= c.stop_spread_px * rad_px]
    if len(k) == 0:
        return None
    w = c.stop_window_s
    # the window before k holds at least 5 detections (reaching back up to 2 w): a track
    # that catches up with its blob after a few missed frames still has a rate before k
    a_in = np.minimum(np.searchsorted(t, t[k] - w, "left"), k - 5)
    b_out = np.searchsorted(t, t[k] + w, "right")
    v_in = np.where(t[k] - t[a_in] <= 2 * w, _window_rates(t, r, a_in, k, 5), np.nan)
    v_out = _window_rates(t, r, k, b_out, 5)
    ok = (v_in >= c.stop_min_rate_px_s * rad_px) & (v_out <= c.stop_rate_ratio * v_in)
    if not ok.any():
        return None
    return int(k[np.argmax(ok)])


GHOST_MAX_S = 10.0  # longest frozen tail _ghost_tail considers (s)
GHOST_GAP_S = 0.5  # a gap this long (s) before a frozen tail: the rate before it counts


def _ghost_tail(t: np.ndarray, r: np.ndarray, rad_px: float, c: TrackerConfig,
                occ: np.ndarray | None = None) -> int | None:
    """Index where a track's frozen frame-difference ghost starts (primaries sorted by
    time), or None (see ``TrackerConfig.ghost_frozen_px``).

    Going back from the end, the earliest k of the run of tails rays[k:] (at least
    ghost_min_s, ghost_min_detections) with a ``ghost_frozen_fraction`` of their rays within
    ``ghost_frozen_px`` of the tail's median direction (and a mean ``occ`` of at least
    ``ghost_min_occluded``); the track, ``ghost_lookback_s`` before k, was ``ghost_moved_px`` or
    more from that direction.
    """
    n = len(t)
    if c.ghost_frozen_px <= 0 or n < c.ghost_min_detections + 5 or t[-1] - t[0] < c.ghost_min_s:
        return None
    tol = c.ghost_frozen_px * rad_px
    ks = np.arange(5, n - c.ghost_min_detections + 1)
    # a ghost lasts about one lag period; a longer still end is the stop cut's (stop_min_s),
    # and scanning every tail of a long still track costs O(n^2) (1 s for 5000 detections)
    dt = t[-1] - t[ks]
    ks = ks[(dt >= c.ghost_min_s) & (dt <= GHOST_MAX_S)]
    best, med_best = None, None
    for k in ks[::-1]:
        tail = r[k:]
        med = np.median(tail, axis=0)
        med = med / max(float(np.linalg.norm(med)), 1e-300)
        if np.mean(np.linalg.norm(tail - med, axis=1) <= tol) < c.ghost_frozen_fraction:
            break
        if occ is not None and c.ghost_min_occluded > 0 \
                and not np.nanmean(occ[k:]) >= c.ghost_min_occluded:
            break
        best, med_best = int(k), med
    if best is None:
        return None
    j = int(np.searchsorted(t, t[best] - c.ghost_lookback_s, "left"))
    if j < best and np.linalg.norm(r[j] - med_best) >= c.ghost_moved_px * rad_px:
        return best
    # the track lost for GHOST_GAP_S before the frozen tail (the aircraft behind the skyline,
    # then its ghost, which sits where the aircraft was one lag period before, the place the
    # lookback lands on): it moved if it was moving at ghost_moved_px / ghost_lookback_s or
    # faster over its last detections before the gap
    if best >= 5 and t[best] - t[best - 1] >= GHOST_GAP_S:
        p0 = max(0, best - 6)
        dt = t[best - 1] - t[p0]
        if dt >= 0.3 and np.linalg.norm(r[best - 1] - r[p0]) >= \
                c.ghost_moved_px / c.ghost_lookback_s * dt * rad_px:
            return best
    return None


STILL_GAP_S = 0.5  # a track lost this long (s) after a still stretch ends its tail there


def _still_end(t: np.ndarray, r: np.ndarray, rad_px: float, c: TrackerConfig
               ) -> tuple[int, int] | None:
    """The still tail [j, e) of a track (primaries sorted by ``t``, which may be negated
    for the track's head), or None: :func:`_still_tail` of the whole track (e = n), else of
    the track up to a gap of at least ``STILL_GAP_S`` (the latest such end first).

    An aircraft that goes behind a treeline leaves its track on the tree's blob, which stands
    still; the tracker then coasts, and may take up a later blob (the aircraft seen again
    between the trees, another object) seconds later and elsewhere. The still stretch is a
    tail all the same: what follows the gap is a new acquisition, not the still blob moving.
    """
    n = len(t)
    j = _still_tail(t, r, rad_px, c)
    if j is not None:
        return j, n
    m = c.stop_min_detections
    ends = np.nonzero(np.abs(np.diff(t)) >= STILL_GAP_S)[0] + 1
    ends = ends[ends >= m + 5]
    if len(ends) == 0:
        return None
    # cheap screen: the last stop_min_detections before the gap stand still
    cr = np.concatenate([np.zeros((1, 3)), np.cumsum(r, axis=0)])
    mean = (cr[ends] - cr[ends - m]) / m
    spread = np.sqrt(np.clip(1.0 - np.sum(mean * mean, axis=1), 0.0, None))
    for e in ends[spread <= c.stop_spread_px * rad_px][::-1]:
        j = _still_tail(t[:e], r[:e], rad_px, c)
        if j is not None:
            return j, int(e)
    return None


MERGE_AREA_STEP = 2.0  # a merge: the blob's area at least doubles from one detection ...
MERGE_JUMP_SIZE = 0.5  # ... and its centroid jumps by half the merged blob's size or more
MERGE_KEEP_AREA = 1.5  # the tail stays merged: its median area this times the area before
MERGE_SPREAD_SIZE = 0.25  # ... and stands on the structure: RMS spread <= this x its size


def _merged_tail(t: np.ndarray, r: np.ndarray, area: np.ndarray, rad_px: float,
                 c: TrackerConfig) -> int | None:
    """Index where a track's tail merged with static structure starts (primaries sorted by
    ``t``), or None.

    The earliest k where the blob's area at least doubles (``MERGE_AREA_STEP``, against the
    median of the 5 detections before) while its centroid jumps by at least
    ``MERGE_JUMP_SIZE`` times the merged blob's linear size (sqrt of its area) and five times
    the track's motion per detection before; the tail rays[k:] (at least ``ghost_min_s`` and
    ``ghost_min_detections``) stays merged (median area at least ``MERGE_KEEP_AREA`` times
    the median of the 10 detections before k) and stands still on the structure (RMS spread
    about its mean direction at most ``MERGE_SPREAD_SIZE`` times its linear size).

    An aircraft that goes behind a treeline or a building leaves its track on the blob of
    the aircraft merged with the structure: that blob's centroid is the structure's as much
    as the aircraft's, it stays where the structure is while the aircraft goes on (atsugi
    seed 1, site A, frames 524-556: the area 174 -> 371 px, the centroid 25 px toward the
    trees, then still within 2.5 px for 1 s). An object's own image does not grow twofold and
    move by half its size between two frames.
    """
    n = len(t)
    m = c.ghost_min_detections
    if n < m + 5 or area is None:
        return None
    a = np.asarray(area, float)
    ks = np.arange(5, n - m + 1)
    ks = ks[t[-1] - t[ks] >= c.ghost_min_s]
    if len(ks) == 0:
        return None
    # the area steps (vectorized: a long clutter track has thousands of detections; a NaN
    # area makes no step)
    before = np.median(np.lib.stride_tricks.sliding_window_view(a, 5)[ks - 5], axis=1)
    ks = ks[a[ks] >= MERGE_AREA_STEP * before]
    cr = np.concatenate([np.zeros((1, 3)), np.cumsum(r, axis=0)])
    for k in ks.tolist():
        jump = float(np.linalg.norm(r[k] - r[k - 1]))
        step = float(np.median(np.linalg.norm(np.diff(r[k - 5:k], axis=0), axis=1)))
        size = math.sqrt(a[k]) * rad_px
        if jump < MERGE_JUMP_SIZE * size or jump < 5 * step:
            continue
        tail = a[k:]
        if not np.nanmedian(tail) >= MERGE_KEEP_AREA * np.nanmedian(a[max(0, k - 10):k]):
            continue
        mean = (cr[-1] - cr[k]) / (n - k)
        spread = math.sqrt(max(0.0, 1.0 - float(mean @ mean)))
        if spread <= MERGE_SPREAD_SIZE * math.sqrt(np.nanmedian(tail)) * rad_px:
            return k
    return None


GAP_AREA_RATIO = 4.0  # a piece across a gap whose blobs are this many times larger ...
GAP_OCCLUDED = 0.25   # ... and on static structure (median occluded_frac) is clutter


def _structure_across_gap(t: np.ndarray, area: np.ndarray, occluded: np.ndarray | None,
                          c: TrackerConfig) -> int | None:
    """Index where a track's tail beyond its last gap of at least ``STILL_GAP_S`` starts,
    when that tail's blobs are ``GAP_AREA_RATIO`` times larger than the ones before the gap
    and stand on static structure (median ``occluded_frac`` at least ``GAP_OCCLUDED``),
    primaries sorted by ``t`` (which may be negated for the head); else None.

    The tracker bridges a gap of a few seconds. A track can so start on blobs of trees
    stirred by the wind and go on with an aircraft seen after the gap (three_sites seed 3,
    site A, frames 332-376: 700-2000 px tree blobs, occluded_frac 0.5-0.66, 2.5 s without
    detection, then the 115 px departing jet). Size alone is no test: a receding aircraft
    shrinks fourfold across a 2.4 s gap (three_sites seed 1, site C: 216 -> 40 px, on open
    sky, occluded_frac 0.01). The tail has ``ghost_min_detections`` at least and is shorter
    than what precedes it.
    """
    n = len(t)
    if area is None or occluded is None:
        return None
    gaps = np.nonzero(np.abs(np.diff(t)) >= STILL_GAP_S)[0] + 1
    if not len(gaps):
        return None
    j = int(gaps[-1])
    if n - j < c.ghost_min_detections or n - j >= j:
        return None
    a, o = np.asarray(area, float), np.asarray(occluded, float)
    after, before = np.nanmedian(a[j:]), np.nanmedian(a[max(0, j - 10):j])
    if (np.isfinite(after) and np.isfinite(before) and after >= GAP_AREA_RATIO * before
            and np.nanmedian(o[j:]) >= GAP_OCCLUDED):
        return j
    return None


def _earlier_structure_cut(ts: np.ndarray, r: np.ndarray, rays: np.ndarray,
                           area_px: np.ndarray, occluded_frac: np.ndarray | None,
                           rad_px: float, c: TrackerConfig, j: int | None,
                           e: int) -> tuple[int | None, int]:
    """(j, e) of :func:`cut_where_it_stops` for the detections ``r`` of one track in
    tail order (``ts`` their times, negated for the head), moved to a structure cut
    (:func:`_merged_tail`, :func:`_structure_across_gap`) where one comes before ``j``."""
    occ = None if occluded_frac is None else occluded_frac[r]
    for g in (_merged_tail(ts, rays[r], area_px[r], rad_px, c),
              _structure_across_gap(ts, area_px[r], occ, c)):
        if g is not None and (j is None or g < j):
            j, e = g, len(r)
    return j, e


def cut_where_it_stops(track_id: np.ndarray, part_of_track: np.ndarray, t: np.ndarray,
                       rays: np.ndarray, rad_px: float, config: TrackerConfig,
                       occluded_frac: np.ndarray | None = None,
                       area_px: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cut moving tracks where they come to a dead stop (see ``TrackerConfig.stop_min_s``).

    A track whose last (or first) stretch stands still on one place, right after (before)
    moving, is cut there: the still piece becomes its own track. ``rad_px`` is the angular
    size of a pixel (:func:`rad_per_px`). A still stretch that ends where the track was lost
    for ``STILL_GAP_S`` or more is cut the same way, and what the tracker took up after the
    gap stays (:func:`_still_end`). A track's end frozen on one pixel after it moved, the
    frame-difference ghost (``TrackerConfig.ghost_frozen_px``; ``occluded_frac`` per
    detection, optional), is cut the same way, and so is a tail (or head) merged with static
    structure (:func:`_merged_tail`; ``area_px`` per detection, optional). Returns new ``track_id``,
    ``part_of_track`` (consecutive from 0 in order of first detection; parts follow their
    track's cut) and a bool mask of the detections in still pieces.
    """
    tid, part = np.asarray(track_id).copy(), np.asarray(part_of_track).copy()
    still = np.zeros(len(tid), bool)
    if config.stop_min_s <= 0 or not (tid >= 0).any():
        return tid, part, still
    nxt = int(max(tid.max(), part.max())) + 1
    for k in [int(v) for v in np.unique(tid[tid >= 0])]:
        for tail in (True, False):
            r = np.nonzero(tid == k)[0]
            r = r[np.argsort(t[r], kind="stable")]
            if tail:
                je = _still_end(t[r], rays[r], rad_px, config)
                j, e = je if je is not None else (None, len(r))
                g = _ghost_tail(t[r], rays[r], rad_px, config,
                                None if occluded_frac is None else occluded_frac[r])
                if j is None or (g is not None and g < j):
                    j, e = g, len(r)
                if area_px is not None:
                    j, e = _earlier_structure_cut(t[r], r, rays, area_px, occluded_frac,
                                                  rad_px, config, j, e)
                if j is None:
                    continue
                tc = 0.5 * (t[r[j - 1]] + t[r[j]])
                side = t > tc
                if e < len(r):  # a still stretch up to a gap: what follows stays
                    side &= t < 0.5 * (t[r[e - 1]] + t[r[e]])
            else:
                # the head, as a tail of the reversed track: a still start, or a start on a
                # structure blob the aircraft emerged from (a tree it flew behind, seen
                # before the aircraft itself)
                rr = r[::-1]
                je = _still_end(-t[rr], rays[rr], rad_px, config)
                j, e = je if je is not None else (None, len(rr))
                if area_px is not None:
                    j, e = _earlier_structure_cut(-t[rr], rr, rays, area_px, occluded_frac,
                                                  rad_px, config, j, e)
                if j is None:
                    continue
                tc = 0.5 * (t[rr[j - 1]] + t[rr[j]])
                side = t < tc
                if e < len(rr):
                    side &= t > 0.5 * (t[rr[e - 1]] + t[rr[e]])
            m_tid, m_part = (tid == k) & side, (part == k) & side
            tid[m_tid] = nxt
            part[m_part] = nxt
            still |= m_tid | m_part
            nxt += 1
    return (*_renumber(t, tid, part), still)


def merge_overlapping(track_id: np.ndarray, rays: np.ndarray, t: np.ndarray,
                      size_rad: np.ndarray, sigma_rad: np.ndarray,
                      config: TrackerConfig) -> np.ndarray:
    """Merge tracks that run inside each other's blob extent (see ``merge_fraction``).

    Returns new track ids, consecutive from 0 in order of first detection, -1 kept.
    """
    tid = np.asarray(track_id)
    ids = np.unique(tid[tid >= 0])
    if len(ids) < 2:
        return tid.copy()
    rows = {int(k): np.nonzero(tid == k)[0] for k in ids}
    # one detection (the largest) per time and track
    per = {}
    for k, r in rows.items():
        r = r[np.lexsort((-size_rad[r], t[r]))]
        tt, first = np.unique(t[r], return_index=True)
        per[k] = (tt, r[first])
    span = {k: (v[0][0], v[0][-1]) for k, v in per.items()}
    mean_ray = {k: rays[v[1]].mean(axis=0) for k, v in per.items()}
    parent = {int(k): int(k) for k in ids}

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    keys = sorted(per, key=lambda k: span[k][0])
    for i, a in enumerate(keys):
        for b in keys[i + 1:]:
            if span[b][0] > span[a][1]:
                break
            ma, mb = mean_ray[a], mean_ray[b]
            if ma @ mb < 0.5 * np.linalg.norm(ma) * np.linalg.norm(mb):  # > 60 deg apart
                continue
            common, ia, ib = np.intersect1d(per[a][0], per[b][0], return_indices=True)
            if len(common) < 2:
                continue
            ra, rb = per[a][1][ia], per[b][1][ib]
            ang = np.arccos(np.clip(np.sum(rays[ra] * rays[rb], axis=1), -1, 1))
            lim = config.absorb_factor * 0.5 * (size_rad[ra] + size_rad[rb]) \
                + 3 * np.hypot(sigma_rad[ra], sigma_rad[rb])
            if not np.mean(ang <= lim) > config.merge_fraction:
                continue
            # and they must move together (an aircraft and a tree it passes do not)
            ok = ang <= lim
            ra, rb = ra[ok], rb[ok]
            if len(ra) < 2:
                continue
            da, db = np.diff(rays[ra], axis=0), np.diff(rays[rb], axis=0)
            move = 0.5 * (np.linalg.norm(da, axis=1) + np.linalg.norm(db, axis=1)).sum()
            if move > 0 and np.linalg.norm(da - db, axis=1).sum() <= 0.6 * move:
                parent[find(b)] = find(a)
    root = np.array([find(int(k)) if k >= 0 else -1 for k in tid])
    out = np.full(len(tid), -1, np.int64)
    order = np.argsort(t, kind="stable")
    remap: dict[int, int] = {}
    for i in order:
        if root[i] >= 0:
            out[i] = remap.setdefault(int(root[i]), len(remap))
    return out


def primary_and_parts(track_id: np.ndarray, t: np.ndarray, size_rad: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """One detection per track and frame: the largest blob keeps ``track_id``; the other
    blobs of that frame become parts (``track_id`` -1, ``part_of_track`` = the track)."""
    tid = np.asarray(track_id).copy()
    part = np.full(len(tid), -1, np.int64)
    sel = np.nonzero(tid >= 0)[0]
    if len(sel) == 0:
        return tid, part
    o = sel[np.lexsort((-size_rad[sel], t[sel], tid[sel]))]
    dup = np.r_[False, (tid[o][1:] == tid[o][:-1]) & (t[o][1:] == t[o][:-1])]
    part[o[dup]] = tid[o[dup]]
    tid[o[dup]] = -1
    return tid, part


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
    return np.arctan2(np.linalg.norm(_cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def _size_jitter(t: np.ndarray, area: np.ndarray, window_s: float = 0.5) -> float:
    """1.2533 x mean |ln area - running median of ln area| (window ``window_s``); NaN if < 5.

    (The Gaussian sigma for smooth noise; a wing beat is a pulse that a median of the
    residuals would miss half the time.)

    Same-time blobs (parts of one object) are summed first.
    """
    if len(t) < 5:
        return float("nan")
    ut, inv = np.unique(t, return_inverse=True)
    a = np.zeros(len(ut))
    np.add.at(a, inv, area)
    if len(ut) < 5:
        return float("nan")
    la = np.log(a)
    dt = float(np.median(np.diff(ut)))
    half = max(1, int(round(0.5 * window_s / max(dt, 1e-6))))
    from scipy.ndimage import median_filter

    smooth = median_filter(la, size=2 * half + 1, mode="nearest")
    return float(1.2533 * np.mean(np.abs(la - smooth)))


def _wobble(t: np.ndarray, r: np.ndarray, window_s: float = 4.0,
            min_points: int = 8) -> float:
    """Median RMS distance (rad) of rays from a quadratic in time fitted per window; NaN if none.

    Windows of ``window_s``, half overlapping, with at least ``min_points`` detections (one
    ray per time: ``t`` increasing). A constant-velocity aircraft moves across the sky with a
    rate and a curvature that change on the time scale range / speed, so over a few seconds
    its direction is a quadratic in time to well under a pixel (what is left is centroid
    noise); a bird changes heading and speed within a second (flap-glide, wheeling), which a
    quadratic cannot follow.
    """
    if len(t) < min_points or window_s <= 0 or t[-1] - t[0] < window_s:
        return float("nan")
    res = []
    n_win = int(np.floor((t[-1] - t[0] - window_s) / (0.5 * window_s) + 1e-9)) + 1
    starts = t[0] + 0.5 * window_s * np.arange(n_win)
    lo = np.searchsorted(t, starts, "left")
    hi = np.searchsorted(t, starts + window_s, "left")
    for a, b in zip(lo, hi):
        if b - a < min_points:
            continue
        tt = t[a:b] - 0.5 * (t[a] + t[b - 1])
        A = np.column_stack([np.ones(b - a), tt, tt * tt])
        coef = np.linalg.lstsq(A, r[a:b], rcond=None)[0]
        e = r[a:b] - A @ coef
        res.append(math.sqrt(float(np.mean(np.sum(e * e, axis=1)))))
    return float(np.median(res)) if res else float("nan")


def _arc_subsample(t: list, r: np.ndarray, min_step_s: float, min_arc_rad: float) -> list:
    """Indices 0 = i0 < i1 < ... where each is the first detection at least ``min_step_s``
    and ``min_arc_rad`` (:func:`_angle`) after the previous one (t: list of floats)."""
    keep = [0]
    n = len(t)
    i = 1
    while i < n:
        last = keep[-1]
        # the first later detection past the time step, then the angles from the last
        # kept ray to it and all after it in one call (the same per-pair arithmetic)
        while i < n and not t[i] - t[last] >= min_step_s:
            i += 1
        if i >= n:
            break
        ang = _angle(r[i:], r[last][None, :])
        hit = np.nonzero(ang >= min_arc_rad)[0]
        if len(hit) == 0:
            break
        keep.append(i + int(hit[0]))
        i = keep[-1] + 1
    return keep


def track_features(df: pd.DataFrame, *, min_step_s: float = 0.2,
                   min_arc_deg: float = 2.0, wobble_window_s: float = 4.0) -> pd.DataFrame:
    """One row per track (``track_id >= 0``) with motion and appearance features.

    Columns: track_id, n_detections, t_start_unix_s, t_end_unix_s, duration_s,
    entry/exit azimuth_deg and elevation_deg, min/max elevation_deg, path_deg (summed
    great-circle steps), chord_deg (start to end), straightness (chord / path),
    rate_median_deg_s, rate_cv (std / median of the step rates: smoothness),
    curvature_deg_per_deg (absolute geodesic turning per degree travelled, over arcs of at
    least ``min_arc_deg``: NaN for a track that never moves that far),
    gc_residual_deg (RMS distance of the rays to their best-fit great circle: a straight
    flight line projects to a great circle), area_median_px, size_trend_per_s (slope of
    ln area over time), contrast_median, size_median_deg (sqrt of the blob area, as an
    angle), lengths_per_s (rate_median / size_median: body lengths per second, independent
    of range: about 1-4 for aircraft, 5-30 for birds and insects), net_ratio (chord_deg /
    (rate_median * duration): about 1 for a pass, much less for a swaying tree or a
    circling bird), size_jitter (spread of ln area about its 0.5 s running median: a flapping bird's blob pulses, an aircraft's grows or shrinks
    smoothly), detection_fraction (frames with a detection / frames the track spans,
    the frame period being the table's most common time step: a rigid aircraft is seen in
    nearly every frame, a small bird flickers in and out of detection), size_median_px
    (sqrt of the median blob area, pixels), wobble_px (median RMS residual, in pixels, of
    the track's directions about a quadratic in time fitted over ``wobble_window_s``
    windows: a steady flight is smooth to centroid noise, a bird's turns and speed changes
    are not; NaN for tracks shorter than a window). Rates use steps of
    at least ``min_step_s``.
    """
    cols = ["track_id", "n_detections", "t_start_unix_s", "t_end_unix_s", "duration_s",
            "entry_azimuth_deg", "entry_elevation_deg", "exit_azimuth_deg",
            "exit_elevation_deg", "min_elevation_deg", "max_elevation_deg", "path_deg",
            "chord_deg", "straightness", "rate_median_deg_s", "rate_cv",
            "curvature_deg_per_deg", "gc_residual_deg", "area_median_px",
            "size_median_deg", "lengths_per_s", "net_ratio", "size_trend_per_s",
            "contrast_median", "size_jitter", "detection_fraction", "size_median_px",
            "wobble_px"]
    d = df[df["track_id"] >= 0]
    if len(d) == 0:
        return pd.DataFrame({c: pd.Series(dtype="int64" if c in ("track_id", "n_detections")
                                          else "float64") for c in cols})
    rays_all = rays_of(d)
    rad_px = rad_per_px(df)
    deg_px = math.degrees(rad_px)
    t_all = d["t_unix_s"].to_numpy(float)
    # the frame period: the most common step between the table's detection times
    ut_all = np.unique(df["t_unix_s"].to_numpy(float))
    steps_all = np.diff(ut_all)
    steps_all = steps_all[steps_all > 1e-6]
    frame_dt = float(np.median(steps_all)) if len(steps_all) else float("nan")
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
        tl = t.tolist()
        keep = [0]
        for i in range(1, len(tl)):
            if tl[i] - tl[keep[-1]] >= min_step_s:
                keep.append(i)
        rs, tsub = r[keep], t[keep]
        if len(rs) >= 2:
            rate = np.degrees(_angle(rs[:-1], rs[1:])) / np.diff(tsub)
            med = float(np.median(rate))
            cv = float(np.std(rate) / med) if med > 0 and len(rate) >= 2 else np.nan
        else:
            med, cv = np.nan, np.nan
        # turning is measured over arcs of at least min_arc_deg: over short steps the
        # detection noise alone turns the path by tens of degrees per degree travelled
        keep_c = _arc_subsample(tl, r, min_step_s, math.radians(min_arc_deg))
        rc = r[keep_c]
        if len(rc) >= 3:
            m1 = _cross(_cross(rc[:-2], rc[1:-1]), rc[1:-1])  # incoming direction at mid
            m2 = _cross(_cross(rc[1:-1], rc[2:]), rc[1:-1])   # outgoing direction at mid
            n1 = np.linalg.norm(m1, axis=1)
            n2 = np.linalg.norm(m2, axis=1)
            ok = (n1 > 1e-12) & (n2 > 1e-12)
            if ok.any():
                turn = np.arctan2(np.einsum("ij,ij->i", _cross(m1[ok], m2[ok]), rc[1:-1][ok]),
                                  np.einsum("ij,ij->i", m1[ok], m2[ok]))
                travelled = np.degrees(_angle(rc[:-1], rc[1:])).sum()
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
        size_deg = float(np.sqrt(np.median(ar[okA])) * deg_px) if okA.any() else np.nan
        if okA.sum() >= 3 and np.ptp(t_all[ix][okA]) > 0:
            trend = float(np.polyfit(t_all[ix][okA] - t_all[ix][okA][0], np.log(ar[okA]), 1)[0])
        else:
            trend = np.nan
        jitter = _size_jitter(t_all[ix][okA], ar[okA])
        span = t[-1] - t[0]
        frac = (min(1.0, len(t) / (round(span / frame_dt) + 1)) if np.isfinite(frame_dt)
                else float("nan"))
        rows.append([int(tid_all[ix[0]]), int(len(ix)), float(t[0]), float(t[-1]),
                     float(t[-1] - t[0]), az[0], el[0], az[-1], el[-1], float(el.min()),
                     float(el.max()), path, chord, chord / path if path > 0 else np.nan,
                     med, cv, curv, gc,
                     float(np.median(ar[okA])) if okA.any() else np.nan,
                     size_deg, med / size_deg if size_deg > 0 else np.nan,
                     chord / (med * (t[-1] - t[0])) if med > 0 and t[-1] > t[0] else np.nan,
                     trend,
                     float(np.nanmedian(con_all[ix])) if np.isfinite(con_all[ix]).any() else np.nan,
                     jitter, frac,
                     float(np.sqrt(np.median(ar[okA]))) if okA.any() else np.nan,
                     _wobble(t, r, wobble_window_s) / rad_px])
    out = pd.DataFrame(rows, columns=cols)
    return out.astype({"track_id": "int64", "n_detections": "int64"})
