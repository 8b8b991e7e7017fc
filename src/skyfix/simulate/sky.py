"""Sky, clouds, ground ring, lens circle and sensor noise of one site (the background).

Everything smooth (sky gradient, vignetting, sun glare, clouds) is computed on a grid
``f`` times coarser than the frame and upsampled; only the ground ring, the skyline, the
lens-circle edge (static, precomputed at full resolution) and the noise are full-resolution.
Per frame the cost is a remap of two cloud textures on the coarse grid, one upsampling,
one masked copy and two saturating adds. Planes are I420: Y (H, W), U and V (H/2, W/2).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from skyfix.camera import Camera
from skyfix.frames import az_el_to_unit_enu

__all__ = ["SkyRenderer", "NoiseBank", "fractal_texture", "skyline_deg", "exposure_gain"]


def fractal_texture(rng: np.random.Generator, n: int, k0: float, beta: float = 3.6) -> np.ndarray:
    """Periodic (n, n) float32 noise, zero mean, unit std, features about n/k0 texels."""
    kx = np.fft.fftfreq(n) * n
    k = np.hypot(kx[:, None], kx[None, :])
    amp = (k ** 2 / (k ** 2 + (k0 / 2) ** 2)) * (1 + (k / k0) ** 2) ** (-beta / 2)
    spec = amp * np.exp(2j * np.pi * rng.random((n, n)))
    tex = np.fft.ifft2(spec).real
    tex = (tex - tex.mean()) / (tex.std() + 1e-12)
    return tex.astype(np.float32)


def skyline_deg(rng: np.random.Generator, n_bins: int = 720) -> np.ndarray:
    """Elevation (deg) of the skyline (tree line, buildings) on an azimuth grid of n_bins."""
    az = np.linspace(0, 2 * np.pi, n_bins, endpoint=False)
    e = np.full(n_bins, 1.2)
    for k in range(1, 25):
        e += rng.normal(0, 1.6 / k ** 0.9) * np.sin(k * az + rng.uniform(0, 2 * np.pi))
    for _ in range(int(rng.integers(2, 7))):  # buildings: flat-topped blocks
        a0 = rng.uniform(0, 2 * np.pi)
        w = rng.uniform(0.03, 0.25)
        d = np.mod(az - a0, 2 * np.pi)
        e = np.where(d < w, np.maximum(e, rng.uniform(3, 10)), e)
    return np.clip(e, 0.3, 20.0)


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


class SkyRenderer:
    """Background of one site: ``planes(t_s)`` -> (Y, U, V) of the sky, and the ground layer.

    Parameters
    ----------
    camera : the true camera (renders)
    site_enu : site position at the survey origin (m), so every site sees the same clouds
    sky : SkySpec
    rng : generator for this site's static textures (skyline, ground)
    cloud_seed : seed shared by all sites (the same clouds over the whole survey)
    """

    def __init__(self, camera: Camera, site_enu, sky, rng: np.random.Generator, cloud_seed: int):
        self.cam = camera
        self.sky = sky
        W, H = camera.width_px, camera.height_px
        self.W, self.H = W, H
        f = 4 if (W % 8 == 0 and H % 8 == 0) else 2 if (W % 4 == 0 and H % 4 == 0) else 1
        self.f = f
        lens = camera.lens
        max_th = math.radians(lens.max_theta_deg)

        # full resolution: elevation, azimuth, lens angle of every pixel
        uu, vv = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
        d_cam = lens.pixel_to_ray(uu, vv)
        theta_cam = np.arctan2(np.hypot(d_cam[..., 0], d_cam[..., 1]), d_cam[..., 2])
        d_enu = d_cam @ camera.R_enu_cam.T
        el = np.arcsin(np.clip(d_enu[..., 2], -1, 1))
        az = np.mod(np.arctan2(d_enu[..., 0], d_enu[..., 1]), 2 * np.pi)
        self.skyline = skyline_deg(rng) * sky.skyline_scale
        sl = np.radians(self.skyline)[(az / (2 * np.pi) * len(self.skyline)).astype(int)
                                      % len(self.skyline)]
        inside = theta_cam <= max_th
        self.sky_mask = ((el > sl) & inside).astype(np.uint8) * 255
        self.sky_mask_uv = cv2.resize(self.sky_mask, (W // 2, H // 2),
                                      interpolation=cv2.INTER_NEAREST)
        self.ground_mask = 255 - self.sky_mask
        self.ground_mask_uv = 255 - self.sky_mask_uv
        vign = 1.0 - sky.vignetting * (theta_cam / max_th) ** 2
        edge = np.clip((max_th - theta_cam) / math.radians(0.4), 0, 1)  # soft lens edge
        self.el_full = el.astype(np.float32)
        self.az_full = az.astype(np.float32)

        # ground ring: dark, textured, darker with depression angle
        B = sky.brightness
        tex = cv2.resize(rng.normal(0, 1, (H // 4 + 1, W // 4 + 1)).astype(np.float32), (W, H),
                         interpolation=cv2.INTER_CUBIC)
        fine = rng.normal(0, 1, (H, W)).astype(np.float32)
        g = B * (0.38 + 0.06 * tex + 0.012 * fine) * (1 - 0.35 * np.clip(-el / 0.35, 0, 1))
        gY = g * vign * edge
        self.ground_y = np.clip(gY, 0, 255).astype(np.uint8)
        gu = np.full((H // 2, W // 2), 124, np.float32)
        gv = np.full((H // 2, W // 2), 126, np.float32)
        e2 = cv2.resize(edge.astype(np.float32), (W // 2, H // 2), interpolation=cv2.INTER_AREA)
        self.ground_u = np.clip(128 + (gu - 128) * e2, 0, 255).astype(np.uint8)
        self.ground_v = np.clip(128 + (gv - 128) * e2, 0, 255).astype(np.uint8)

        # coarse grid for the smooth sky
        Wl, Hl = W // f, H // f
        ul = f * np.arange(Wl) + (f - 1) / 2.0
        vl = f * np.arange(Hl) + (f - 1) / 2.0
        ug, vg = np.meshgrid(ul, vl)
        dc = lens.pixel_to_ray(ug, vg)
        th_l = np.arctan2(np.hypot(dc[..., 0], dc[..., 1]), dc[..., 2])
        de = dc @ camera.R_enu_cam.T
        el_l = np.arcsin(np.clip(de[..., 2], -1, 1))
        sin_el = np.clip(np.sin(el_l), 0, 1)
        vign_l = np.clip(1.0 - sky.vignetting * (th_l / max_th) ** 2, 0, 1)
        over = sky.overcast
        L_over = B * (1 + 1.3 * sin_el) / 2.3
        L_clear = B * (0.78 + 0.3 * (1 - sin_el) ** 3)
        L = over * L_over + (1 - over) * L_clear
        glare = np.zeros_like(L)
        self.sun_px = None
        if sky.sun and sky.sun_elevation_deg > -1:
            ds = az_el_to_unit_enu(math.radians(sky.sun_azimuth_deg),
                                   math.radians(sky.sun_elevation_deg))
            gam = np.arccos(np.clip(de @ ds, -1, 1))
            glare = sky.glare * B * (0.9 * np.exp(-gam / 0.03) + 0.35 * np.exp(-gam / 0.3))
            if camera.in_view(ds[None])[0]:
                u, v = camera.enu_to_pixel(ds[None])
                self.sun_px = (float(u[0]), float(v[0]))
        L_sky = (L + glare * (1 - 0.4 * over)) * vign_l
        if over >= 0.5:
            L_cloud = (L * (1 - sky.cloud_contrast) + 0.5 * glare) * vign_l
        else:
            L_cloud = (np.maximum(L, B) * (1 + sky.cloud_contrast) + 0.7 * glare) * vign_l
        self.L_sky = L_sky.astype(np.float32)
        self.L_dcloud = (L_cloud - L_sky).astype(np.float32)
        blue = (1 - over) * (0.4 + 0.6 * sin_el)
        self.U_clear = (128 + 22 * blue).astype(np.float32)
        self.V_clear = (128 - 12 * blue).astype(np.float32)
        # cloud plane coordinates (texels) of every coarse pixel; fade near the horizon
        self.n_tex = 256
        texel_m = sky.cloud_scale_m / 16.0
        tan_z = np.cos(el_l) / np.maximum(sin_el, 0.03)
        azl = np.arctan2(de[..., 0], de[..., 1])
        X = (site_enu[0] + sky.cloud_height_m * tan_z * np.sin(azl)) / texel_m
        Y = (site_enu[1] + sky.cloud_height_m * tan_z * np.cos(azl)) / texel_m
        n = 256
        # clouds are smooth: compute them on a grid 2x coarser still (when it divides)
        self._c2 = Wl % 2 == 0 and Hl % 2 == 0 and Wl >= 64
        if self._c2:
            X = cv2.resize(X.astype(np.float32), (Wl // 2, Hl // 2), interpolation=cv2.INTER_AREA)
            Y = cv2.resize(Y.astype(np.float32), (Wl // 2, Hl // 2), interpolation=cv2.INTER_AREA)
        # texels per grid step: where it exceeds ~4 the texture would alias (grazing view
        # near the horizon), so its detail fades to the mean there (a uniform haze)
        fp = np.maximum(np.hypot(np.gradient(X, axis=1), np.gradient(Y, axis=1)),
                        np.hypot(np.gradient(X, axis=0), np.gradient(Y, axis=0)))
        self._sharp = np.clip(1.0 - (fp - 4.0) / 6.0, 0.0, 1.0).astype(np.float32)
        self._bx1 = np.mod(X, n).astype(np.float32)
        self._by1 = np.mod(Y, n).astype(np.float32)
        self._bx2 = np.mod(X * 0.9 + 37.0, n).astype(np.float32)
        self._by2 = np.mod(Y * 0.9 + 11.0, n).astype(np.float32)
        self._no_cloud = np.zeros((Hl, Wl), np.float32)
        self.cloud_fade = (_smoothstep((np.degrees(el_l) - 3.0) / 12.0) * 1.0).astype(np.float32)
        self.wind_tex = (sky.wind_mps[0] / texel_m, sky.wind_mps[1] / texel_m)
        crng = np.random.default_rng([cloud_seed, 77])
        k0 = self.n_tex / 16.0
        self.tex1 = fractal_texture(crng, self.n_tex, k0)
        self.tex2 = fractal_texture(crng, self.n_tex, k0 * 1.3)
        self.cover_thr = float(np.quantile(self.tex1, 1 - sky.cloud_cover)) if sky.cloud_cover > 0 else 99.0
        self.Wl, self.Hl = Wl, Hl

    def cloud_field(self, t_s: float) -> np.ndarray:
        """Cloud coverage (Hl, Wl) float32 in [0, 1] at scenario time t_s."""
        if self.sky.cloud_cover <= 0:
            return self._no_cloud
        n = self.n_tex
        wx, wy = self.wind_tex
        # drift = a shift of texture coordinates; remap wraps any coordinate (BORDER_WRAP),
        # so the maps stay in (-n, n) in float32. Texture rows index north, columns east;
        # the second layer drifts a little differently, and the two cross-fade slowly.
        a = cv2.remap(self.tex1, self._bx1 - np.float32((wx * t_s) % n),
                      self._by1 - np.float32((wy * t_s) % n), cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_WRAP)
        b = cv2.remap(self.tex2, self._bx2 - np.float32((wx * 0.8 * t_s) % n),
                      self._by2 - np.float32((wy * 1.15 * t_s) % n), cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_WRAP)
        ph = 2 * math.pi * t_s / (4 * self.sky.cloud_evolution_s)
        d = cv2.addWeighted(a, math.cos(ph) / 1.1, b, math.sin(ph) / 1.1, 0.0)
        d *= self._sharp
        d += np.float32(0.5 - self.cover_thr / 1.1)
        np.clip(d, 0.0, 1.0, out=d)
        c = d * d * (3.0 - 2.0 * d)
        if self._c2:
            c = cv2.resize(c, (self.Wl, self.Hl), interpolation=cv2.INTER_LINEAR)
        c *= self.cloud_fade
        return c

    def sky_planes(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Full-resolution sky (no ground): Y (H, W), U, V (H/2, W/2) uint8."""
        c = self.cloud_field(t_s)
        Yl = self.L_sky + c * self.L_dcloud
        Ul = self.U_clear + c * (128.0 - self.U_clear)
        Vl = self.V_clear + c * (128.0 - self.V_clear)
        W, H = self.W, self.H
        # convertScaleAbs rounds and saturates to uint8 (all values here are >= 0)
        Y = cv2.resize(cv2.convertScaleAbs(Yl), (W, H), interpolation=cv2.INTER_LINEAR)
        U = cv2.resize(cv2.convertScaleAbs(Ul), (W // 2, H // 2), interpolation=cv2.INTER_LINEAR)
        V = cv2.resize(cv2.convertScaleAbs(Vl), (W // 2, H // 2), interpolation=cv2.INTER_LINEAR)
        if self.sun_px is not None:
            cv2.circle(Y, (int(round(self.sun_px[0] * 16)), int(round(self.sun_px[1] * 16))),
                       int(round(max(1.5, 1.2 * self.f) * 16)), 255, -1, cv2.LINE_AA, 4)
        return Y, U, V

    def compose(self, Y, U, V):
        """Put the ground ring and black lens surround over the sky planes (in place)."""
        cv2.copyTo(self.ground_y, self.ground_mask, Y)
        cv2.copyTo(self.ground_u, self.ground_mask_uv, U)
        cv2.copyTo(self.ground_v, self.ground_mask_uv, V)
        return Y, U, V


def exposure_gain(rng: np.random.Generator, t_s: np.ndarray, changes_per_min: float) -> np.ndarray:
    """Camera auto-exposure: a gain (T,) that steps by +-3..10 % at random times (0.3 s ramp)."""
    g = np.ones(len(t_s))
    if changes_per_min <= 0 or len(t_s) == 0:
        return g
    t0, t1 = float(t_s.min()), float(t_s.max())
    n = rng.poisson(changes_per_min * (t1 - t0) / 60.0)
    level = 1.0
    for tc in np.sort(rng.uniform(t0, t1, n)):
        new = float(np.clip(level * (1 + rng.choice([-1, 1]) * rng.uniform(0.03, 0.10)), 0.8, 1.2))
        ramp = np.clip((t_s - tc) / 0.3, 0, 1)
        g = g + (new - level) * ramp
        level = new
    return g


class NoiseBank:
    """Precomputed sensor noise: a few frames of Gaussian noise as (plus, minus) uint8 pairs."""

    def __init__(self, rng: np.random.Generator, shape: tuple[int, int], sigma: float, n: int = 10):
        self.sigma = sigma
        self.bank = []
        if sigma <= 0:
            return
        for _ in range(n):
            z = np.rint(rng.normal(0, sigma, shape)).astype(np.int16)
            self.bank.append((np.clip(z, 0, 255).astype(np.uint8),
                              np.clip(-z, 0, 255).astype(np.uint8)))
        self.rng = rng

    def apply(self, Y: np.ndarray) -> np.ndarray:
        if not self.bank:
            return Y
        p, m = self.bank[int(self.rng.integers(len(self.bank)))]
        cv2.add(Y, p, dst=Y)
        cv2.subtract(Y, m, dst=Y)
        return Y
