"""3D silhouettes of aircraft and birds: planar polygons in the body frame.

Body frame: x forward, y left, z up, metres, origin at the reference point (the point the
truth trajectory gives). Aircraft models are centred so that the reference point is the
contrast-weighted centroid of the planform seen from below (each part weighted by its shade
and opacity, as drawn): the point a camera's brightness-weighted blob centroid converges to
for an aircraft overhead (x, y), and the centroid of the side outline in height (z). A solid
is approximated by a few planar polygons (planform of wings and tail, top and side outlines
of the fuselage, fin); the union of their projections is its silhouette from any aspect.
Edges are subdivided so that projecting them point by point through a fish-eye lens bends
them correctly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Silhouette", "aircraft_silhouette", "subdivide", "bird_points",
           "planform_centroid", "coverage_raster"]


@dataclass(frozen=True)
class Silhouette:
    """Polygons (list of (n_i, 3) arrays, body frame, metres), opacities (0-1) and shades.

    ``shades`` scale the contrast of each polygon (1 = the aircraft's contrast; wings in the
    light a little less dark, engine nacelles darker).
    """

    polygons: tuple[np.ndarray, ...]
    alphas: tuple[float, ...]
    shades: tuple[float, ...] = ()

    @property
    def points(self) -> np.ndarray:
        """All vertices stacked (N, 3)."""
        return np.concatenate(self.polygons)

    @property
    def splits(self) -> np.ndarray:
        """Cumulative vertex counts, to split :attr:`points` back into polygons."""
        return np.cumsum([len(p) for p in self.polygons])[:-1]


def subdivide(poly: np.ndarray, max_seg: float) -> np.ndarray:
    """Insert points so that no edge of the closed polygon (n, 3) is longer than max_seg."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        k = max(1, int(math.ceil(np.linalg.norm(b - a) / max_seg)))
        f = np.arange(k)[:, None] / k
        out.append(a + f * (b - a))
    return np.concatenate(out)


def _outline(xs, half_widths):
    """Symmetric outline through (x, +w) forward then (x, -w) back: (n, 2)."""
    xs, w = np.asarray(xs, float), np.asarray(half_widths, float)
    return np.concatenate([np.column_stack([xs, w]), np.column_stack([xs[::-1], -w[::-1]])])


def _xy(p2, z=0.0):
    return np.column_stack([p2[:, 0], p2[:, 1], np.full(len(p2), z)])


def _xz(p2, y=0.0):
    return np.column_stack([p2[:, 0], np.full(len(p2), y), p2[:, 1]])


def _ellipse(a, b, n=24):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([a * np.cos(t), b * np.sin(t)])


def _fuselage(L, R, nose=0.12, tail=0.3, x_c=0.0):
    xs = x_c + L * np.array([0.5, 0.5 - nose * 0.4, 0.5 - nose, 0.0, -0.5 + tail, -0.5])
    w = R * np.array([0.05, 0.7, 1.0, 1.0, 0.6, 0.2])
    return _outline(xs, w)


def _wing(span, root, tip, sweep_m, x_root):
    """Planform of both wings: (n, 2) in (x, y)."""
    hs = span / 2
    right = [(x_root + root / 2, 0.0), (x_root + root / 2 - sweep_m, -hs),
             (x_root + root / 2 - sweep_m - tip, -hs), (x_root - root / 2, 0.0)]
    left = [(x, -y) for x, y in right[::-1]]
    return np.array(right + left[1:-1], float)


def aircraft_silhouette(kind: str, wingspan_m: float, length_m: float) -> Silhouette:
    """A jet, propeller aircraft, helicopter or quadcopter drone of real dimensions (see
    module docstring). A drone's ``wingspan_m`` is its size across the rotor tips."""
    b, L = float(wingspan_m), float(length_m)
    polys, alphas = [], []
    if kind == "jet":
        R = 0.055 * L
        fus = _fuselage(L, R, nose=0.1, tail=0.3)
        polys += [_xy(fus), _xz(fus)]
        polys.append(_xy(_wing(b, 0.2 * L, 0.05 * L, 0.45 * b * math.tan(math.radians(27)),
                               0.02 * L), -0.3 * R))
        polys.append(_xy(_wing(0.34 * b, 0.1 * L, 0.04 * L, 0.17 * b * 0.6, -0.42 * L)))
        fin = np.array([[-0.33 * L, 0], [-0.5 * L, 0.17 * L], [-0.56 * L, 0.17 * L],
                        [-0.5 * L, 0]])
        polys.append(_xz(fin))
        for y in (-0.17 * b, 0.17 * b):  # engine nacelles under the wing
            e = _outline([0.1 * L, 0.08 * L, -0.02 * L], [0.02 * L, 0.025 * L, 0.02 * L])
            polys.append(_xz(np.column_stack([e[:, 0], e[:, 1] - 0.06 * L]), y))
        alphas += [1.0] * len(polys)
    elif kind == "prop":
        R = 0.06 * L
        fus = _fuselage(L, R, nose=0.08, tail=0.35)
        polys += [_xy(fus), _xz(fus)]
        polys.append(_xy(_wing(b, 0.16 * L, 0.1 * L, 0.02 * b, 0.12 * L), 0.5 * R))
        polys.append(_xy(_wing(0.33 * b, 0.12 * L, 0.08 * L, 0.01 * b, -0.42 * L)))
        fin = np.array([[-0.32 * L, 0], [-0.46 * L, 0.16 * L], [-0.52 * L, 0.16 * L],
                        [-0.5 * L, 0]])
        polys.append(_xz(fin))
        alphas += [1.0] * len(polys)
        disk = _ellipse(0.16 * b, 0.16 * b)  # propeller disk (blurred by its motion)
        polys.append(np.column_stack([np.full(len(disk), 0.5 * L), disk[:, 0], disk[:, 1]]))
        alphas.append(0.25)
    elif kind == "helicopter":
        D = b  # rotor diameter
        pod = _outline(np.array([0.3, 0.25, 0.1, -0.1, -0.15]) * D,
                       np.array([0.02, 0.07, 0.09, 0.08, 0.04]) * D)
        boom = _outline(np.array([-0.12, -0.62]) * D, np.array([0.025, 0.012]) * D)
        polys += [_xy(pod), _xz(pod), _xy(boom), _xz(boom)]
        fin = np.array([[-0.56 * D, 0], [-0.63 * D, 0.12 * D], [-0.66 * D, 0.12 * D],
                        [-0.64 * D, 0]])
        polys.append(_xz(fin))
        skid = _outline(np.array([0.22, -0.12]) * D, np.array([0.01, 0.01]) * D)
        for y in (-0.07 * D, 0.07 * D):
            polys.append(_xz(np.column_stack([skid[:, 0], skid[:, 1] - 0.1 * D]), y))
        alphas += [1.0] * len(polys)
        polys.append(_xy(_ellipse(D / 2, D / 2, 36), 0.1 * D))  # main rotor disk
        alphas.append(0.3)
        tr = _ellipse(0.09 * D, 0.09 * D, 16)
        polys.append(_xz(tr + np.array([-0.63 * D, 0.05 * D]), 0.02 * D))
        alphas.append(0.3)
    elif kind == "drone":
        # an X-frame quadcopter seen from below: a body, four arms, four rotor disks
        # (blurred by their spin) whose tips reach the size ``b``
        r_rot = 0.21 * b                       # rotor radius
        arm = (b / 2 - r_rot) * math.sqrt(2)   # hub to motor, on the diagonals
        body = _outline(np.array([0.12, 0.1, -0.1, -0.12]) * b,
                        np.array([0.04, 0.08, 0.08, 0.04]) * b)
        polys += [_xy(body), _xz(np.column_stack([body[:, 0], 0.5 * body[:, 1]]))]
        diag = np.radians([45.0, 135.0, 225.0, 315.0])
        along = np.column_stack([np.cos(diag), np.sin(diag)])   # hub -> motor, unit
        across = 0.015 * b * np.column_stack([-along[:, 1], along[:, 0]])  # arm half-width
        motors = arm * along
        for m, w in zip(motors, across):
            polys.append(_xy(np.array([w, m + w, m - w, -w])))
        alphas += [1.0] * len(polys)
        for m in motors:
            polys.append(_xy(_ellipse(r_rot, r_rot, 24) + m, 0.02 * b))
            alphas.append(0.3)
    else:
        raise ValueError(f"unknown aircraft kind {kind!r}")
    seg = max(b, L) / 24
    shades = [1.0] * len(polys)
    if kind in ("jet", "prop"):
        shades[2] = 0.82     # wing
        shades[3] = 0.9      # tailplane
        shades[4] = 0.95     # fin
        for i in range(5, len(polys)):
            shades[i] = 1.15 if kind == "jet" else 1.0   # nacelles; prop disc
    elif kind == "helicopter":
        shades[2] = shades[3] = 0.9    # tail boom
    polys = [subdivide(np.asarray(p, float), seg) for p in polys]
    ref = planform_centroid(polys, alphas, shades)
    polys = tuple(p - ref for p in polys)
    return Silhouette(polys, tuple(alphas), tuple(shades))


def _weighted_view(polys, alphas, shades, axes, n_px: int = 512, shaded: bool = True):
    """Contrast weight (alpha x shade) of the union of the polygons projected on two body axes.

    ``axes``: two body-axis indices, or a (3, 2) matrix whose columns are the (orthonormal)
    axes of a view plane. Composed as the renderer composes a silhouette (opaque parts:
    union; translucent parts: maximum; shades painted non-1 first, then the opaque parts of
    shade 1); ``shaded=False`` gives the opacity alone. Returns the weight raster and the
    (2,) origin and pixel size (m) of its grid.
    """
    import cv2

    E = np.eye(3)[:, list(axes)] if np.ndim(axes) == 1 else np.asarray(axes, float)
    pts2 = [np.asarray(p) @ E for p in polys]
    allp = np.concatenate(pts2)
    lo = allp.min(0)
    step = float(np.ptp(allp, axis=0).max()) / (n_px - 8)
    lo = lo - 4 * step
    q = [np.rint((p - lo) / step * 16 - 8).astype(np.int32) for p in pts2]  # pixel centres
    opaque = np.zeros((n_px, n_px), np.uint8)
    alpha = np.zeros((n_px, n_px), np.float32)
    for qi, a in zip(q, alphas):
        if a >= 1.0:
            cv2.fillPoly(opaque, [qi[:, ::-1]], 255, cv2.LINE_8, 4)
        else:
            tmp = np.zeros((n_px, n_px), np.float32)
            cv2.fillPoly(tmp, [qi[:, ::-1]], float(a), cv2.LINE_8, 4)
            np.maximum(alpha, tmp, out=alpha)
    alpha[opaque > 0] = 1.0
    if not shaded:
        return alpha, lo, step
    shade = np.ones((n_px, n_px), np.float32)
    order = [j for j, sh in enumerate(shades) if sh != 1.0] + [
        j for j, sh in enumerate(shades) if sh == 1.0 and alphas[j] >= 1]
    for j in order:
        cv2.fillPoly(shade, [q[j][:, ::-1]], float(shades[j]), cv2.LINE_8, 4)
    return alpha * shade, lo, step


def coverage_raster(polys_px, alphas, x0: int, y0: int, w: int, h: int) -> np.ndarray:
    """Coverage (h, w) float32 in [0, 1] of pixel polygons in the patch at (x0, y0).

    ``polys_px``: (n_i, 2) arrays of (u, v) pixel coordinates (pixel centres at integers);
    opaque parts (alpha 1) are a union, translucent ones the maximum of their alphas.
    Supersampled 4x (2x above 160 px, 1x above 480 px) and averaged: exact coverage, except
    that a part seen edge-on (zero area) still covers a line a quarter of a pixel wide.
    """
    import cv2

    shift = 4
    s = 4 if max(w, h) <= 160 else 2 if max(w, h) <= 480 else 1
    origin = np.array([x0, y0], float)
    m1 = np.zeros((h * s, w * s), np.uint8)
    m2 = None
    for poly, a in zip(polys_px, alphas):
        q = np.rint(((poly - origin + 0.5) * s - 0.5) * (1 << shift)).astype(np.int32)
        if a >= 1.0:
            cv2.fillPoly(m1, [q], 255, cv2.LINE_8, shift)
        else:
            if m2 is None:
                m2 = np.zeros_like(m1)
            tmp = np.zeros_like(m1)
            cv2.fillPoly(tmp, [q], int(round(255 * a)), cv2.LINE_8, shift)
            cv2.max(m2, tmp, dst=m2)
    if m2 is not None:
        cv2.max(m1, m2, dst=m1)
    if s > 1:
        alpha = cv2.resize(m1.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    else:
        alpha = m1.astype(np.float32)
    alpha *= 1.0 / 255.0
    return alpha


def planform_centroid(polys, alphas, shades) -> np.ndarray:
    """Reference point (3,) of a silhouette in its body frame (m); see the module docstring.

    x, y: centroid of the planform seen from below (projection on the body x-y plane),
    weighted by each part's opacity and shade (its contrast, as drawn); z: the same for the
    side outline (x-z plane). Rows of the raster are the first axis, columns the second.
    """
    ref = np.zeros(3)
    for axes in ((0, 1), (0, 2)):
        w, lo, step = _weighted_view(polys, alphas, shades, axes)
        tot = float(w.sum())
        if tot <= 0:
            continue
        i = np.arange(w.shape[0], dtype=float)
        c0 = (float((w.sum(1) * i).sum() / tot) + 0.5) * step + lo[0]
        c1 = (float((w.sum(0) * i).sum() / tot) + 0.5) * step + lo[1]
        if axes == (0, 1):
            ref[0], ref[1] = c0, c1
        else:
            ref[2] = c1
    return ref


def bird_points(span_m: float, flap: np.ndarray) -> np.ndarray:
    """Bird outline (T, 10, 3) body frame for flap phase values in [-1, 1] (T,)."""
    s = span_m / 2
    f = np.asarray(flap, float)[:, None]
    T = len(f)
    pts = np.zeros((T, 10, 3))
    base = np.array([[0.45, 0, 0], [0.12, 0.07, 0], [0.14, 0.5, 0], [-0.1, 1.0, 0],
                     [-0.3, 0.42, 0], [-0.5, 0.06, 0], [-0.3, -0.42, 0], [-0.1, -1.0, 0],
                     [0.14, -0.5, 0], [0.12, -0.07, 0]]) * [0.6 * s, s, 0]
    pts[:] = base
    # wing points move up and inward as the wing beats (cos of the beat angle)
    for i, w in ((2, 0.5), (3, 1.0), (4, 0.45), (6, 0.45), (7, 1.0), (8, 0.5)):
        ang = np.arcsin(np.clip(f[:, 0] * 0.55, -0.99, 0.99)) * w
        r = abs(base[i, 1])
        pts[:, i, 1] = np.sign(base[i, 1]) * r * np.cos(ang)
        pts[:, i, 2] = r * np.sin(ang)
    return pts
