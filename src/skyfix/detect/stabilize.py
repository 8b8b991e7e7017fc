"""Mount shake: the camera's small turn in each frame, measured from the static scene.

A camera on a pole or a light tripod rocks in the wind by hundredths to tenths of a degree.
At 4.8 px/deg, 0.05 deg is a quarter of a pixel, which is 0.4 m across the track at 500 m,
and it changes from frame to frame, so no calibration removes it. The lens circle stays put
on the sensor; the scene (tree line, roofs, masts: the ring below ~30 deg of elevation)
moves with the turn. :class:`Stabilizer` follows up to ``max_points`` corners of that ring
with pyramidal Lucas-Kanade (OpenCV) against a slowly updated reference (the running mean
of past frames, so the reference has the camera's mean pose, the one calibration gives),
and fits the three small rotation angles by iteratively reweighted least squares through
:func:`skyfix.camera.pixel_rotation_jacobian` (swaying trees, walkers and cars are
outliers). Only small windows around the corners are read: the windows of every corner are
gathered into one small mosaic image, so a frame costs a gather of ~40 000 pixels, not a
pass over the frame.

A detection at image pixel p of frame k is then at ``q = p + sum_i delta_i J_i(p)`` in the
mean-pose image, which the camera model turns into the ray.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from skyfix.camera import Camera, pixel_rotation_jacobian

__all__ = ["Stabilizer", "StabilizerConfig", "stabilize_points"]


@dataclass(frozen=True)
class StabilizerConfig:
    """Settings of :class:`Stabilizer` (pixel sizes at 4.807 px/deg; scaled with the lens).

    max_points : corners followed
    min_points : fewer usable corners in the first frame: no stabilization for the video
    max_elevation_deg : corners are taken below this elevation (the static ring)
    window_px : Lucas-Kanade window (odd), the patch around each corner is twice as wide
    reference_s : time constant of the running-mean reference, s
    memory_s : how long a corner that moved on its own (a swaying crown, a walker) keeps a
        low weight (its squared residual, held and decaying with this time constant)
    """

    max_points: int = 96
    min_points: int = 12
    max_elevation_deg: float = 30.0
    window_px: int = 11
    reference_s: float = 10.0
    memory_s: float = 10.0


def stabilize_points(u_px: np.ndarray, v_px: np.ndarray, delta_rad: np.ndarray,
                     J: np.ndarray | None = None, lens=None) -> tuple[np.ndarray, np.ndarray]:
    """Mean-pose pixels of image pixels (u_px, v_px) (n,) of frames turned by ``delta_rad``
    (n, 3): ``q = p + sum_i delta_i J_i(p)``. ``J`` (n, 3, 2) or ``lens`` to compute it."""
    u = np.asarray(u_px, float)
    v = np.asarray(v_px, float)
    d = np.asarray(delta_rad, float)
    if J is None:
        J = pixel_rotation_jacobian(lens, u, v)
    shift = np.einsum("ni,nic->nc", d, J)
    return u + shift[:, 0], v + shift[:, 1]


class Stabilizer:
    """Per-frame small turn of a shaking camera (rad about cam x, y, z), from the scene ring.

    Parameters
    ----------
    camera : the site's camera (lens and orientation: picks the ring below
        ``max_elevation_deg`` inside the lens circle)
    mask : (H, W) uint8, 255 where the image is inside the lens circle (the detect mask's
        lens part; None: the lens model's max theta)
    fps : frame rate, for the reference's time constant
    px_scale : the lens's px/deg over 4.807 (scales the windows)

    ``update(gray)`` returns ``(delta_rad (3,), sigma_rad (3,))``, the frame's turn against
    the first frame's pose (the reference's own drift, a running mean, is followed and
    added), or None when the frame (or the whole video, ``self.active`` False) gives no
    trustworthy estimate. The mean pose is the mean of these over the frames so far.
    """

    VAR0_PX2 = 0.02 ** 2  # a still corner's residual floor, px^2
    WARP_STEP_PX = 8  # the displacement field is smooth: sampled every 8 px, upsampled

    def __init__(self, camera: Camera, mask: np.ndarray | None, fps: float,
                 px_scale: float = 1.0, config: StabilizerConfig | None = None):
        self.cfg = cfg = config or StabilizerConfig()
        self.camera = camera
        H, W = camera.height_px, camera.width_px
        self.shape = (H, W)
        w = int(round(cfg.window_px * max(1.0, px_scale))) | 1
        self.win = w
        self.slack = int(math.ceil(4 * max(1.0, px_scale)))  # px of motion a patch allows
        self.r = w // 2 + self.slack  # patch half-size
        self.alpha = 1.0 / max(1.0, cfg.reference_s * fps)
        self.decay = 1.0 - 1.0 / max(1.0, cfg.memory_s * fps)
        self.mask = mask
        self.active = None  # None until the first frame, then True / False
        self.n_frames = 0
        self.n_estimated = 0

    # first frame: corners, patches, Jacobians ------------------------------------------
    def _ring_mask(self) -> np.ndarray:
        H, W = self.shape
        step = 4  # the elevation test on a coarse grid, then nearest-neighbour upsampling
        uu, vv = np.meshgrid(np.arange(0, W, step, dtype=float), np.arange(0, H, step, dtype=float))
        with np.errstate(invalid="ignore"):
            d = self.camera.lens.pixel_to_ray(uu, vv)
            el = np.degrees(np.arcsin(np.clip((d @ self.camera.R_enu_cam.T)[..., 2], -1, 1)))
        theta = np.degrees(np.arctan2(np.hypot(d[..., 0], d[..., 1]), d[..., 2]))
        inside = cv2.resize(np.where(theta <= self.camera.lens.max_theta_deg, 255, 0
                                     ).astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST)
        if self.mask is not None:
            inside &= self.mask
        # no window may reach the lens circle's edge: it stays put on the sensor
        k = 2 * (self.r + 2) + 1
        inside = cv2.erode(inside, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)),
                           borderType=cv2.BORDER_CONSTANT, borderValue=0)
        low = cv2.resize(np.where(el < self.cfg.max_elevation_deg, 255, 0).astype(np.uint8),
                         (W, H), interpolation=cv2.INTER_NEAREST)
        m = inside & low
        m[:self.r + 1] = 0
        m[-self.r - 1:] = 0
        m[:, :self.r + 1] = 0
        m[:, -self.r - 1:] = 0
        return m

    def _start(self, gray: np.ndarray) -> None:
        cfg = self.cfg
        # quality 0.005 of the strongest corner: at 0.02 one bright corner (a lamp, the sun's
        # edge) left a dark 1920 x 1080 scene 4 corners, at 0.005 75 (weak ones are
        # down-weighted by their own residuals)
        pts = cv2.goodFeaturesToTrack(gray, cfg.max_points, 0.005, 2 * self.r + 1,
                                      mask=self._ring_mask(), blockSize=7)
        if pts is None or len(pts) < cfg.min_points:
            self.active = False
            return
        # the patch centre is the rounded corner: the Jacobian there
        pts = np.round(pts.reshape(-1, 2)).astype(float)
        with np.errstate(invalid="ignore"):
            J = pixel_rotation_jacobian(self.camera.lens, pts[:, 0], pts[:, 1])
        keep = np.all(np.isfinite(J), axis=(1, 2))
        pts, J = pts[keep], J[keep]
        if len(pts) < cfg.min_points:
            self.active = False
            return
        n = len(pts)
        P = 2 * self.r + 1
        cols = int(math.ceil(math.sqrt(n)))
        rows = int(math.ceil(n / cols))
        iy = np.zeros((rows * P, cols * P), np.intp)
        ix = np.zeros((rows * P, cols * P), np.intp)
        off = np.arange(-self.r, self.r + 1)
        centre = np.zeros((n, 2), np.float32)
        for j, (u, v) in enumerate(pts.astype(int)):
            a, b = divmod(j, cols)
            iy[a * P:(a + 1) * P, b * P:(b + 1) * P] = (v + off)[:, None]
            ix[a * P:(a + 1) * P, b * P:(b + 1) * P] = (u + off)[None, :]
            centre[j] = (b * P + self.r, a * P + self.r)
        self.iy, self.ix = iy, ix
        self._flat = {}  # row stride -> flat indices of the mosaic
        self.centre = centre
        self.A = -np.moveaxis(J, 1, 2).reshape(2 * n, 3)  # flow = A @ delta
        A3 = self.A.reshape(n, 2, 3)
        self.M = np.einsum("jci,jck->jik", A3, A3).reshape(n, 9)  # per-corner normal matrix
        self.ref = gray[iy, ix].astype(np.float32)
        self.var = np.full(n, self.VAR0_PX2)
        self.rho = np.zeros(3)  # the reference's pose against the first frame's
        self.active = True

    # the whole frame into the first frame's pose ----------------------------------------
    def _warp_fields(self) -> None:
        H, W = self.shape
        st = self.WARP_STEP_PX
        h, w = -(-H // st), -(-W // st)
        uc = (np.arange(w) + 0.5) * st - 0.5  # cv2.resize's pixel-centre alignment
        vc = (np.arange(h) + 0.5) * st - 0.5
        uu, vv = np.meshgrid(uc, vc)
        with np.errstate(invalid="ignore"):
            J = pixel_rotation_jacobian(self.camera.lens, uu, vv)
        J = np.where(np.isfinite(J), J, 0.0)
        self._Fc = np.ascontiguousarray(-np.moveaxis(J, -2, -1)).astype(np.float32)  # (h,w,2,3)
        gy, gx = np.mgrid[0:H, 0:W].astype(np.float32)
        self._grid = np.dstack([gx, gy])

    def warp(self, gray: np.ndarray, delta_rad: np.ndarray) -> np.ndarray:
        """``gray`` of a frame turned by ``delta_rad`` (3,) against the first frame, resampled
        into the first frame's pose (bicubic; a point at q there is at
        ``q - sum_i delta_i J_i(q)`` in the frame)."""
        if not hasattr(self, "_Fc"):
            self._warp_fields()
        H, W = self.shape
        st = self.WARP_STEP_PX
        disp = self._Fc @ np.asarray(delta_rad, np.float32)  # (h, w, 2)
        full = cv2.resize(disp, (disp.shape[1] * st, disp.shape[0] * st),
                          interpolation=cv2.INTER_LINEAR)[:H, :W]
        m = cv2.add(self._grid, full)
        # bicubic: bilinear's half-pixel blur cost the far head-on approach of a shaking
        # atsugi survey 76 of its first 100 frames (cubic 10, Lanczos the same at 3x the cost)
        return cv2.remap(gray, m, None, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)

    # per frame -------------------------------------------------------------------------
    def _gather(self, gray: np.ndarray) -> np.ndarray:
        """The mosaic of corner patches of ``gray`` (uint8, rows may have a stride)."""
        if gray.dtype != np.uint8 or gray.ndim != 2 or gray.strides[1] != 1:
            return gray[self.iy, self.ix]
        stride = gray.strides[0]
        idx = self._flat.get(stride)
        if idx is None:
            idx = self._flat[stride] = self.iy * stride + self.ix
        H, W = gray.shape
        flat = np.lib.stride_tricks.as_strided(gray, shape=(stride * (H - 1) + W,),
                                               strides=(1,), writeable=False)
        return flat.take(idx)

    def update(self, gray: np.ndarray):
        """Turn of this frame against the reference, then the reference takes the frame in."""
        self.n_frames += 1
        if self.active is None:
            self._start(gray)
            return (np.zeros(3), np.zeros(3)) if self.active else None  # the reference pose
        if not self.active:
            return None
        cur = self._match_exposure(self._gather(gray))
        ref8 = cv2.convertScaleAbs(self.ref)
        # the running mean is one frame behind; it learns fast at first, then slowly
        a = max(self.alpha, 1.0 / self.n_frames)
        cv2.accumulateWeighted(cur, self.ref, a)
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(
            ref8, cur, self.centre.reshape(-1, 1, 2), None, winSize=(self.win, self.win),
            maxLevel=0, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.01))
        if nxt is None:
            return None
        flow = (nxt.reshape(-1, 2) - self.centre).astype(float)
        ok = (st.reshape(-1) == 1) & np.all(np.abs(flow) < self.slack, axis=1)
        if ok.sum() < self.cfg.min_points // 2:
            return None
        res = self._fit(flow, ok)
        if res is None:
            return None
        self.n_estimated += 1
        pose = res[0] + self.rho
        self.rho = self.rho + a * res[0]
        return pose, res[1]

    def _match_exposure(self, cur: np.ndarray) -> np.ndarray:
        """The mosaic scaled to the reference's exposure (an auto-exposure step of a few per
        cent biases Lucas-Kanade; the median ratio of the patch means, so that a walker or
        a cloud in a few patches does not set it)."""
        P = 2 * self.r + 1
        h, w = cur.shape
        n = len(self.centre)
        cm = cur.reshape(h // P, P, w // P, P).mean(axis=(1, 3)).ravel()[:n]
        rm = self.ref.reshape(h // P, P, w // P, P).mean(axis=(1, 3)).ravel()[:n]
        ok = cm > 8.0
        if not ok.any():
            return cur
        g = float(np.median(rm[ok] / cm[ok]))
        return cur if abs(g - 1.0) < 0.003 else cv2.convertScaleAbs(cur, alpha=g)

    def _fit(self, flow: np.ndarray, ok: np.ndarray):
        """Weighted least squares of flow = A delta over the corners marked ``ok``: each
        corner weighted by the inverse of its held squared residual (corners on swaying
        trees stay down-weighted), times a Tukey biweight of this frame's residual."""
        n = len(flow)
        A_all = self.A.reshape(n, 2, 3)
        A = A_all[ok]
        f = flow[ok]
        M = self.M[ok]
        g = np.einsum("jci,jc->ji", A, f)  # A_j^T f_j
        prior = 1.0 / self.var[ok]
        w = prior
        delta = np.zeros(3)
        for _ in range(3):
            N = (w @ M).reshape(3, 3)
            try:
                delta = np.linalg.solve(N, w @ g)
            except np.linalg.LinAlgError:
                return None
            e = f - A @ delta
            r = np.sqrt(e[:, 0] ** 2 + e[:, 1] ** 2)
            z = r * np.sqrt(prior)  # residual in units of the corner's own scatter
            s = max(1.4826 * float(np.median(z)), 1.0)
            w = prior * np.clip(1 - (z / (4.685 * s)) ** 2, 0, None) ** 2
            if np.count_nonzero(w) < 4:
                return None
        r_all = np.linalg.norm(flow - A_all @ delta, axis=1)
        r_all[~ok] = self.r  # lost or far-moved: as a large residual
        self.var = np.maximum(self.var * self.decay, r_all ** 2) + self.VAR0_PX2 * (1 - self.decay)
        dof = max(1, 2 * np.count_nonzero(w) - 3)
        s2 = float(np.sum(w * r ** 2) / dof)
        try:
            cov = s2 * np.linalg.inv(N)
        except np.linalg.LinAlgError:
            return None
        return delta, np.sqrt(np.clip(np.diag(cov), 0, None))


class VideoStabilization:
    """One video's stabilization: the turn of every frame, the frames fed to the detector
    (resampled into the first frame's pose once the camera is seen to shake), and the
    corrections that put detections at the mean pose.

    The first ``DECIDE_S`` of frames wait (decoded frames, a few MB) while the turns are
    measured; if they tilt the view by ``min_px`` RMS or more the camera is shaking: its
    detections are moved, and with ``resample`` every frame from the first is resampled
    before detection (the differences against earlier frames then do not light up every
    edge of the scene); else the frames go to the detector as decoded. A still
    camera is then measured every ``STILL_EVERY`` frames only, until its last
    ``ONSET_SAMPLES`` measures shake (then every frame again, detections moved, frames not
    resampled: the detector's references are of the frames as decoded).

    Parameters
    ----------
    camera, mask, fps, px_scale : as :class:`Stabilizer`
    n_frames : frames of the video (its frames.csv rows)
    min_px : the RMS tilt (px at the image centre) that counts as shaking
    resample : True: a shaking camera's frames are resampled into the first frame's pose
        before detection (``DetectConfig.stabilize_resample``)
    """

    DECIDE_S = 0.5
    SIGNIFICANCE = 3.0  # a shake's RMS turn over its fits' median sigma
    STILL_EVERY = 10  # a still camera is measured every 10th frame only (watching for wind)
    ONSET_SAMPLES = 30  # ... and counts as shaking when its last 30 measures do, by twice
    # min_px (a clear-sky camera's sparse measures reached 1 x min_px once, still)

    def __init__(self, camera: Camera, mask: np.ndarray | None, n_frames: int, fps: float,
                 px_scale: float, min_px: float, resample: bool = False):
        self.stab = Stabilizer(camera, mask, fps, px_scale)
        self.resample = resample
        self.camera = camera
        self.shake = np.full((n_frames, 3), np.nan)
        self.sigma = np.full((n_frames, 3), np.nan)  # the fit's 1-sigma of each turn
        self.warped = np.zeros(n_frames, bool)
        self.warp_on: bool | None = None
        self.moving = False  # a camera still at first that began to shake
        self.pending: list = []
        self.decide_frames = max(2, int(round(self.DECIDE_S * fps)))
        self.px_per_rad = float(camera.lens.radial_scale_px_per_rad(0.0))
        self.min_px = float(min_px)

    @property
    def is_shaking(self) -> bool:
        """The camera was judged to shake (in the first ``DECIDE_S`` or since the wind got up)."""
        return bool(self.warp_on or self.moving)

    def shaking(self, upto: int | None = None, recent: int | None = None,
                factor: float = 1.0) -> bool:
        """Whether the turns measured (up to frame ``upto``; the last ``recent`` of them)
        tilt the view by ``factor`` x ``min_px`` RMS or more at the image centre (the x and
        y axes)."""
        n = len(self.shake) if upto is None else upto + 1
        ok = np.all(np.isfinite(self.shake[:n]), axis=1)
        d, sg = self.shake[:n][ok], self.sigma[:n][ok]
        if recent is not None:
            d, sg = d[-recent:], sg[-recent:]
        return self._shakes(d, sg, factor)

    def _shakes(self, d: np.ndarray, sg: np.ndarray, factor: float = 1.0) -> bool:
        """Turns ``d`` (m, 3) with fit sigmas ``sg`` tilt the view by ``factor`` x
        ``min_px`` RMS or more, and by more than ``SIGNIFICANCE`` x their median sigma (the
        corners of a textureless sky are noise, and so are their turns)."""
        if len(d) < 2:
            return False
        s = d[:, :2].std(axis=0)
        rms = math.hypot(float(s[0]), float(s[1]))
        med = np.median(sg[:, :2], axis=0)
        noise = math.hypot(float(med[0]), float(med[1]))
        return (rms * self.px_per_rad >= factor * self.min_px
                and rms > self.SIGNIFICANCE * noise)

    def push(self, index: int, frame, gray: np.ndarray) -> list:
        """Measure frame ``index``; returns ``[(index, frame, gray_for_detector), ...]`` of
        the frames ready now (none while the first ones wait for the decision)."""
        still = self.warp_on is False and not self.moving
        if not still or index % self.STILL_EVERY == 0:
            est = self.stab.update(gray)
            if est is not None:
                self.shake[index], self.sigma[index] = est
            if still and self.stab.active and self.shaking(recent=self.ONSET_SAMPLES,
                                                           factor=2.0):
                self.moving = True  # the wind got up: every frame measured from now on
        if self.warp_on is None:
            self.pending.append((index, frame, gray))
            if len(self.pending) >= self.decide_frames or not self.stab.active:
                return self._decide()
            return []
        return [self._ready(index, frame, gray)]

    def finish(self) -> list:
        """The frames still waiting at the end of a short video."""
        return self._decide() if self.pending else []

    def _decide(self) -> list:
        shaking = bool(self.stab.active) and self.shaking()
        self.warp_on = self.resample and shaking
        self.moving = shaking and not self.warp_on  # measured in every frame, not resampled
        out = [self._ready(*p) for p in self.pending]
        self.pending = []
        return out

    def _ready(self, index: int, frame, gray: np.ndarray):
        d = self.shake[index]
        if self.warp_on and np.all(np.isfinite(d)):
            gray = self.stab.warp(gray, d)
            self.warped[index] = True
        return index, frame, gray

    def correct(self, frame_index: np.ndarray, u_px: np.ndarray, v_px: np.ndarray):
        """Detections (n,) of the detector's frames to the mean pose (the mean turn over the
        frames measured so far): ``(u_px, v_px, shake_du_px, shake_dv_px)``, the image
        centroid being ``u_px - shake_du_px``. Unwarped chunks whose corrections are under
        ``min_px`` RMS are left as they are (a still camera)."""
        fi = np.asarray(frame_index, np.int64)
        n = len(fi)
        du = np.zeros(n)
        dv = np.zeros(n)
        if n == 0:
            return u_px, v_px, du, dv
        seen = self.shake[:fi.max() + 1]
        seen = seen[np.all(np.isfinite(seen), axis=1)]
        mean = seen.mean(axis=0) if len(seen) else np.zeros(3)
        d = self.shake[fi]
        ok = np.all(np.isfinite(d), axis=1)
        warped = self.warped[fi]
        if ok.any():
            J = pixel_rotation_jacobian(self.camera.lens, u_px[ok], v_px[ok])
            rel = np.einsum("ni,nic->nc", d[ok] - mean, J)  # image -> mean pose
            du[ok], dv[ok] = rel[:, 0], rel[:, 1]
            span = slice(int(fi.min()), int(fi.max()) + 1)  # the chunk's frames
            fin = np.all(np.isfinite(self.shake[span]), axis=1)
            if not warped.any() and (
                    math.sqrt(float(np.mean(du ** 2 + dv ** 2))) < self.min_px
                    or not self._shakes(self.shake[span][fin], self.sigma[span][fin])):
                return u_px, v_px, np.zeros(n), np.zeros(n)
            # a warped frame's detection is in the first frame's pose: only the mean is left
            base = np.where(warped[ok, None], -np.einsum("i,nic->nc", mean, J), rel)
            u_px = u_px.copy()
            v_px = v_px.copy()
            u_px[ok] += base[:, 0]
            v_px[ok] += base[:, 1]
        return u_px, v_px, du, dv

    def summary(self) -> dict:
        """For the video's done.json: corners followed, frames measured and resampled, the
        RMS turn per axis (deg)."""
        st = self.stab
        out = {"stabilize_points": len(st.centre) if st.active else 0,
               "stabilized_frames": int(st.n_estimated),
               "warped_frames": int(self.warped.sum()), "shake_noise_deg": None,
               "shaking": self.is_shaking,
               "shake_rms_deg": None}
        if st.n_estimated:
            out["shake_rms_deg"] = [round(float(x), 5)
                                    for x in np.degrees(np.nanstd(self.shake, axis=0))]
            out["shake_noise_deg"] = [round(float(x), 5)
                                      for x in np.degrees(np.nanmedian(self.sigma, axis=0))]
        return out
