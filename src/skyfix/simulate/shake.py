"""Mount shake: a camera on a pole or tripod that rocks in the wind by a fraction of a degree.

The camera body turns by small angles ``delta_rad`` (T, 3) about its own x, y and z axes
(x and y tilt the view, z turns it about the optical axis) while the lens circle, the
vignetting and the sensor stay where they are on the image. A rendered (unshaken) frame is
resampled: the shaken camera's pixel ``p`` sees the camera-frame ray ``Rot(delta) d(p)``,
which the unshaken camera has at ``q(p) ~= p + sum_i delta_i F_i(p)``; the three fields
``F_i`` (px per rad) are computed once from the lens model, so each frame costs three
multiply-adds per pixel and a ``cv2.remap``. First order in ``delta`` (at 0.2 deg the
neglected term is < 0.01 px at 4.8 px/deg).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from skyfix.camera import Camera, pixel_rotation_jacobian

__all__ = ["shake_angles_rad", "rotation_fields", "Shaker"]


def shake_angles_rad(rng: np.random.Generator, t_s: np.ndarray, rms_deg: float,
                     tau_s: float) -> np.ndarray:
    """Random small rotations (T, 3) in rad at times ``t_s`` (s): each component a
    stationary Gaussian process with RMS ``rms_deg`` and a Gaussian correlation of time
    scale ``tau_s`` (white noise on a 2 ms grid smoothed by a Gaussian of sigma tau_s/2,
    sampled at ``t_s``), less its mean over ``t_s``. All zero when ``rms_deg`` is 0."""
    t = np.asarray(t_s, float)
    out = np.zeros((len(t), 3))
    if rms_deg <= 0 or len(t) == 0:
        return out
    dt = 0.002
    pad = 4 * tau_s
    grid = np.arange(t.min() - pad, t.max() + pad + dt, dt)
    sig = max(tau_s / 2 / dt, 1.0)
    k = np.arange(-int(4 * sig), int(4 * sig) + 1)
    kern = np.exp(-0.5 * (k / sig) ** 2)
    kern /= math.sqrt(np.sum(kern ** 2))  # unit variance out of unit white noise
    for i in range(3):
        x = np.convolve(rng.standard_normal(len(grid)), kern, mode="same")
        out[:, i] = np.interp(t, grid, x)
    # the written camera is the mean pose (what a calibration over hours measures); a short
    # survey's own mean would otherwise differ from it by ~rms * sqrt(tau / duration)
    out -= out.mean(axis=0)
    return out * math.radians(rms_deg)


def rotation_fields(camera: Camera) -> np.ndarray:
    """(3, H, W, 2) float32: :func:`skyfix.camera.pixel_rotation_jacobian` of every pixel
    (px/rad); zero outside the lens's max theta."""
    W, H = camera.width_px, camera.height_px
    uu, vv = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    d = camera.lens.pixel_to_ray(uu, vv)
    theta = np.arctan2(np.hypot(d[..., 0], d[..., 1]), d[..., 2])
    inside = theta <= math.radians(camera.lens.max_theta_deg)
    with np.errstate(invalid="ignore"):
        J = pixel_rotation_jacobian(camera.lens, uu, vv)
    J = np.where(inside[..., None, None] & np.isfinite(J), J, 0.0)
    return np.ascontiguousarray(np.moveaxis(J, -2, 0)).astype(np.float32)


class Shaker:
    """Applies per-frame shake to I420 planes and moves the truth labels with it.

    Parameters
    ----------
    camera : the true camera (its lens gives the fields and the lens circle)
    delta_rad : (T, 3) rotations per frame, rad (``shake_angles_rad``)
    """

    def __init__(self, camera: Camera, delta_rad: np.ndarray):
        self.delta = np.asarray(delta_rad, float)
        self.F = rotation_fields(camera)
        H, W = camera.height_px, camera.width_px
        gy, gx = np.mgrid[0:H, 0:W].astype(np.float32)
        self.grid = np.stack([gx, gy], axis=-1)
        # chroma at half resolution: chroma pixel c covers luma 2c .. 2c+1 (centre 2c + 0.5)
        self.F_uv = 0.5 * self.F[:, ::2, ::2]
        gyc, gxc = np.mgrid[0:H // 2, 0:W // 2].astype(np.float32)
        self.grid_uv = np.stack([gxc, gyc], axis=-1)
        self.outside = ~np.any(self.F != 0, axis=(0, 3))
        self.outside_uv = self.outside[::2, ::2]

    def _map(self, grid, F, k):
        a = self.delta[k].astype(np.float32)
        return grid + a[0] * F[0] + a[1] * F[1] + a[2] * F[2]

    def apply(self, k: int, Y: np.ndarray, U: np.ndarray, V: np.ndarray) -> None:
        """Resample frame ``k``'s planes in place (the lens surround is left as it was)."""
        if not np.any(self.delta[k]):
            return
        m = self._map(self.grid, self.F, k)
        Ys = cv2.remap(Y, m, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        Ys[self.outside] = Y[self.outside]
        Y[...] = Ys
        m = self._map(self.grid_uv, self.F_uv, k)
        for P in (U, V):
            Ps = cv2.remap(P, m, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            Ps[self.outside_uv] = P[self.outside_uv]
            P[...] = Ps

    def move_point(self, k: int, u_px: float, v_px: float) -> tuple[float, float]:
        """Where an unshaken image point appears in shaken frame ``k`` (first order:
        ``p = q - sum_i delta_i F_i(q)``)."""
        a = self.delta[k]
        H, W = self.F.shape[1:3]
        iu = min(max(int(round(u_px)), 0), W - 1)
        iv = min(max(int(round(v_px)), 0), H - 1)
        d = a[0] * self.F[0, iv, iu] + a[1] * self.F[1, iv, iu] + a[2] * self.F[2, iv, iu]
        return float(u_px - d[0]), float(v_px - d[1])
