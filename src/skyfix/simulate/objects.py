"""Objects drawn in the video: aircraft, birds, insects, ground objects (people, cars), trees.

Each object precomputes, for all frame times of its site at once (vectorized), the pixel
coordinates of its 3D outline through the true camera; per frame it only draws.

Per frame (:func:`render_objects`): every object present makes its coverage patch
(:class:`Layer`, ``prepare``); the patches are taken nearest first to find what part of each
is visible (not covered by nearer objects; ``air`` objects - aircraft, birds - are also hidden
by the ground ring, the skyline, tree trunks and the lens surround); then they are drawn
farthest first (painter's order), so the pixels and the labels agree. Labels describe the
visible part: ``visible_fraction``, centroid, bbox and size.

``draw`` (one object alone on a canvas, hidden where ``Canvas.occ`` is non-zero) returns the
truth label of the object in that frame (a dict of the ``labels.parquet`` columns) or None
when the object is not present.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from skyfix.camera import Camera
from skyfix.simulate.paths import AircraftPath, body_axes
from skyfix.simulate.shapes import aircraft_silhouette, bird_points, coverage_raster

__all__ = ["Canvas", "Layer", "AircraftObject", "BirdObject", "InsectObject", "GroundObject",
           "TreeObject", "make_distractors", "render_objects", "VISIBLE_MIN_FRACTION",
           "VISIBLE_MIN_AREA_PX"]

#: an object is ``visible`` when at least this fraction of its silhouette's coverage ...
VISIBLE_MIN_FRACTION = 0.2
#: ... and at least this many pixels of coverage are unhidden
VISIBLE_MIN_AREA_PX = 0.25

_SHIFT = 4
_ONE = 1 << _SHIFT


def _yuv(b, g, r):
    y = 0.299 * r + 0.587 * g + 0.114 * b
    return (y, 128 + 0.564 * (b - y), 128 + 0.713 * (r - y))


# natural colours (BGR): cars white, silver, black, grey, red, blue, dark green; clothes
_CAR_YUV = [_yuv(*c) for c in ((230, 230, 230), (180, 180, 175), (30, 30, 32), (110, 110, 110),
                               (40, 40, 170), (150, 70, 30), (50, 80, 40), (200, 200, 210))]
_CLOTHES_YUV = [_yuv(*c) for c in ((40, 40, 40), (120, 80, 50), (200, 200, 200), (60, 60, 140),
                                   (90, 110, 130), (30, 50, 90), (150, 150, 150))]


class Canvas:
    """I420 planes being drawn: Y (H, W), U, V (H/2, W/2) uint8.

    ``occ`` (H, W) uint8 or None: for ``draw`` of one object alone, non-zero where something
    hides it. ``sky_y``: the sky's luma before anything was drawn (default ``Y``).
    ``sky_frac`` (H, W) float32 or None: 1 on open sky, 0 on the ground ring (which hides air
    objects: aircraft, birds). :func:`render_objects` uses ``sky_frac``, not ``occ``.
    """

    def __init__(self, Y, U, V, occ=None, sky_y=None, sky_frac=None):
        self.Y, self.U, self.V, self.occ = Y, U, V, occ
        self.H, self.W = Y.shape
        # the sky's luma before anything is drawn (objects' colours are fractions of it)
        self.sky_y = Y if sky_y is None else sky_y
        # (H, W) float32, 1 where the sky is open, 0 on the ground ring (hides air objects)
        self.sky_frac = sky_frac

    def fill(self, polys, yuv, aa=True):
        """Fill polygons (list of (n, 2) float pixel arrays), sub-pixel, anti-aliased."""
        lt = cv2.LINE_AA if aa else cv2.LINE_8
        pts = [np.rint(p * _ONE).astype(np.int32) for p in polys]
        cv2.fillPoly(self.Y, pts, int(yuv[0]), lt, _SHIFT)
        if yuv[1] is not None:
            half = [np.rint((p - 0.5) * (_ONE / 2)).astype(np.int32) for p in polys]
            cv2.fillPoly(self.U, half, int(yuv[1]), lt, _SHIFT)
            cv2.fillPoly(self.V, half, int(yuv[2]), lt, _SHIFT)

    def blend(self, x0: int, y0: int, alpha: np.ndarray, yuv) -> None:
        """Blend colour ``yuv`` into the planes with coverage ``alpha`` (h, w) at (x0, y0).

        ``yuv[0]`` may be a scalar or an (h, w) luma map; U, V are scalars.
        x0, y0 must be even and h, w even (chroma alignment); the patch must lie inside.
        """
        h, w = alpha.shape
        sl = (slice(y0, y0 + h), slice(x0, x0 + w))
        p = self.Y[sl].astype(np.float32)
        p += alpha * (np.asarray(yuv[0], np.float32) - p)
        self.Y[sl] = np.clip(p + 0.5, 0, 255).astype(np.uint8)
        if yuv[1] is not None:
            a2 = cv2.resize(alpha, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
            sl2 = (slice(y0 // 2, y0 // 2 + h // 2), slice(x0 // 2, x0 // 2 + w // 2))
            for plane, c in ((self.U, yuv[1]), (self.V, yuv[2])):
                q = plane[sl2].astype(np.float32)
                q += a2 * (np.float32(c) - q)
                plane[sl2] = np.clip(q + 0.5, 0, 255).astype(np.uint8)


def _extent(pts: np.ndarray) -> tuple[float, float, float, float, float]:
    """(umin, vmin, umax, vmax, size_px) of image points (n, 2); size is the larger side."""
    umin, vmin = pts.min(0)
    umax, vmax = pts.max(0)
    return umin, vmin, umax, vmax, float(max(umax - umin, vmax - vmin))


def _even_patch(umin, umax, vmin, vmax, W, H, pad=2):
    """Even-aligned patch [x0, x1) x [y0, y1) covering the extents, clipped; None if empty."""
    x0 = max(0, (int(math.floor(umin)) - pad) & ~1)
    y0 = max(0, (int(math.floor(vmin)) - pad) & ~1)
    x1 = min(W, (int(math.ceil(umax)) + pad + 2) & ~1)
    y1 = min(H, (int(math.ceil(vmax)) + pad + 2) & ~1)
    if x1 - x0 < 2 or y1 - y0 < 2:
        return None
    return x0, y0, x1, y1


def _bbox_from_extent(umin, umax, vmin, vmax, W, H):
    x0 = int(math.floor(umin + 0.5))
    y0 = int(math.floor(vmin + 0.5))
    x1 = int(math.floor(umax + 0.5))
    y1 = int(math.floor(vmax + 0.5))
    x0, y0 = max(0, x0), max(0, y0)
    x1, y1 = min(W - 1, x1), min(H - 1, y1)
    return x0, y0, max(0, x1 - x0 + 1), max(0, y1 - y0 + 1)


def _label(obj, k, u, v, size, bbox, visible, range_m, cu=math.nan, cv=math.nan,
           contrast=math.nan):
    return {"k": k, "object_id": obj.object_id, "class": obj.cls, "fine_class": obj.fine_class,
            "u_px": float(u), "v_px": float(v), "size_px": float(size),
            "bbox_x_px": bbox[0], "bbox_y_px": bbox[1], "bbox_w_px": bbox[2],
            "bbox_h_px": bbox[3], "visible": bool(visible), "range_m": float(range_m),
            "centroid_u_px": float(cu), "centroid_v_px": float(cv),
            "contrast": float(contrast), "visible_fraction": 1.0 if visible else 0.0}


class Layer:
    """One object's coverage in one frame: ``alpha`` (h, w) float32 at (x0, y0), its range.

    ``air``: hidden by the ground ring (the skyline, trunks, the lens surround). ``vis`` is
    set by :func:`render_objects` (the part not hidden by anything nearer).
    """

    __slots__ = ("obj", "k", "range_m", "x0", "y0", "alpha", "air", "vis", "lab", "extra",
                 "paint", "_rect", "lazy")

    def __init__(self, obj, k, range_m, x0, y0, alpha, air, lab, extra=None, paint=None,
                 rect=None, lazy=None):
        self.obj, self.k, self.range_m = obj, k, float(range_m)
        self.x0, self.y0, self.alpha, self.air = int(x0), int(y0), alpha, air
        self.vis, self.lab, self.extra, self.paint = None, lab, extra, paint
        self._rect = rect
        # lazy: (make_alpha(), full-visibility stats (cov, cu, cv, bbox x0, y0, x1, y1)) of a
        # large polygon whose coverage is computed only when something overlaps it
        self.lazy = lazy

    def draw_alpha(self, c: "Canvas") -> np.ndarray:
        """Coverage to paint with: all of it, less the ground ring for air objects."""
        if self.air and c.sky_frac is not None:
            x0, y0, x1, y1 = self.rect
            return self.alpha * c.sky_frac[y0:y1, x0:x1]
        return self.alpha

    @property
    def rect(self):
        if self._rect is not None:
            return self._rect
        h, w = self.alpha.shape
        return self.x0, self.y0, self.x0 + w, self.y0 + h


def _finish(layer: Layer) -> dict:
    """Fill the label's visible-part columns from ``layer.vis``."""
    lab = layer.lab
    vis = layer.vis
    outline_size = lab["size_px"]
    if vis is None:           # a lazy layer nothing overlaps: all of it is visible
        cov, cu, cv_, bx0, by0, bx1, by1 = layer.lazy[1]
        frac = 1.0
    else:
        m = cv2.moments(vis)
        cov = float(m["m00"])
        tot = cov if vis is layer.alpha else float(layer.alpha.sum())
        frac = min(1.0, cov / tot) if tot > 1e-9 else 0.0
        if cov <= 1e-6:
            return _hidden_label(lab)
        x0, y0 = layer.x0, layer.y0
        cu = x0 + float(m["m10"]) / cov
        cv_ = y0 + float(m["m01"]) / cov
        bx, by, bw, bh = cv2.boundingRect((vis > 0.02).view(np.uint8))
        if bw > 0 and bh > 0:
            bx0, by0, bx1, by1 = x0 + bx, y0 + by, x0 + bx + bw - 1, y0 + by + bh - 1
        else:
            bx0 = bx1 = int(round(cu))
            by0 = by1 = int(round(cv_))
    lab["visible_fraction"] = frac
    extra_box = layer.extra  # a tree's trunk box (x0, y0, x1, y1), static, drawn with it
    if extra_box is not None:
        bx0, by0 = min(bx0, extra_box[0]), min(by0, extra_box[1])
        bx1, by1 = max(bx1, extra_box[2]), max(by1, extra_box[3])
    bw, bh = bx1 - bx0 + 1, by1 - by0 + 1
    size = outline_size if frac >= 0.999 else min(outline_size, float(max(bw, bh)))
    lab.update(bbox_x_px=bx0, bbox_y_px=by0, bbox_w_px=bw, bbox_h_px=bh, size_px=float(size),
               centroid_u_px=cu, centroid_v_px=cv_,
               visible=bool(frac >= VISIBLE_MIN_FRACTION and cov >= VISIBLE_MIN_AREA_PX))
    return lab


def _hidden_label(lab: dict) -> dict:
    lab.update(bbox_x_px=0, bbox_y_px=0, bbox_w_px=0, bbox_h_px=0, visible=False, size_px=0.0,
               centroid_u_px=math.nan, centroid_v_px=math.nan, visible_fraction=0.0)
    return lab


def render_objects(objs, k: int, c: Canvas, before_draw=None) -> list[dict]:
    """Draw the objects present in frame k on ``c`` with depth order; return their labels.

    Visibility: nearest first, each patch's coverage minus what nearer patches cover (and,
    for air objects, minus the ground ring: ``c.sky_frac``). Drawing: farthest first.
    ``before_draw()``, when given, runs after every object has sampled the sky (``c.Y``
    still the bare sky) and before anything is drawn: the ground ring is composed there.
    """
    labels, layers = [], []
    for o in objs:
        lab, layer = o.prepare(k, c)
        if layer is not None:
            layers.append(layer)
        elif lab is not None:
            labels.append(lab)
    if before_draw is not None:
        before_draw()
    layers.sort(key=lambda L: L.range_m)
    n = len(layers)
    if n:
        R = np.array([L.rect for L in layers])            # (n, 4) x0, y0, x1, y1
        ov = ((np.minimum(R[:, None, 2], R[None, :, 2]) > np.maximum(R[:, None, 0], R[None, :, 0]))
              & (np.minimum(R[:, None, 3], R[None, :, 3]) > np.maximum(R[:, None, 1],
                                                                      R[None, :, 1])))
        ov &= np.tri(n, k=-1, dtype=bool)                 # only nearer ones (j < i) hide i
        any_ov = ov.any(1)
        hides = ov.any(0)
    for i, L in enumerate(layers):
        x0, y0, x1, y1 = L.rect
        if L.alpha is None:   # lazy: coverage only when it is hidden or hides something
            if not any_ov[i] and not hides[i]:
                continue
            L.alpha = L.lazy[0]()
        occ = None
        for j in (np.nonzero(ov[i])[0] if any_ov[i] else ()):
            M = layers[j]
            mx0, my0, mx1, my1 = M.rect
            ix0, iy0, ix1, iy1 = max(x0, mx0), max(y0, my0), min(x1, mx1), min(y1, my1)
            if ix0 >= ix1 or iy0 >= iy1:
                continue
            if occ is None:
                occ = np.zeros(L.alpha.shape, np.float32)
            occ[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0] += M.vis[iy0 - my0:iy1 - my0,
                                                                ix0 - mx0:ix1 - mx0]
        vis = L.alpha
        if L.air and c.sky_frac is not None:
            vis = vis * c.sky_frac[y0:y1, x0:x1]
        if occ is not None:
            np.minimum(occ, 1.0, out=occ)
            vis = vis * (1.0 - occ)
        L.vis = vis
    for L in reversed(layers):
        L.obj.render(L, c)
    for L in layers:
        labels.append(_finish(L))
    labels.sort(key=lambda d: d["object_id"])
    return labels


class _Drawn:
    """Base of drawable objects: ``draw`` = prepare + visibility by ``c.occ`` + render."""

    def draw(self, k: int, c: Canvas):
        lab, L = self.prepare(k, c)
        if L is None:
            return lab
        if L.alpha is None:
            L.alpha = L.lazy[0]()
        x0, y0, x1, y1 = L.rect
        vis = L.alpha
        if L.air and c.sky_frac is not None:
            vis = vis * c.sky_frac[y0:y1, x0:x1]
        if c.occ is not None:
            vis = vis * (c.occ[y0:y1, x0:x1] == 0)
        L.vis = vis
        self.render(L, c)
        return _finish(L)


def _in_lens(cam: Camera, d_enu: np.ndarray) -> np.ndarray:
    dc = d_enu @ cam.R_enu_cam
    th = np.arctan2(np.hypot(dc[..., 0], dc[..., 1]), dc[..., 2])
    return th <= math.radians(cam.lens.max_theta_deg)


class _Projected(_Drawn):
    """Base: pixel coordinates (T, P, 2) of outline points and of the reference point (T, 2)."""

    layer = "sky"
    cls = "other"
    fine_class = "other"

    def _project(self, cam: Camera, pts_rel: np.ndarray, ref_rel: np.ndarray) -> None:
        T, P, _ = pts_rel.shape
        u, v = cam.enu_to_pixel(pts_rel.reshape(-1, 3))
        self.px = np.stack([u, v], -1).reshape(T, P, 2)
        ur, vr = cam.enu_to_pixel(ref_rel)
        self.ref = np.stack([ur, vr], -1)
        self.range_m = np.linalg.norm(ref_rel, axis=-1)
        self.in_lens = _in_lens(cam, ref_rel)
        self.W, self.H = cam.width_px, cam.height_px

    def _ref_in_image(self, k) -> bool:
        u, v = self.ref[k]
        return bool(self.in_lens[k] and 0 <= u <= self.W - 1 and 0 <= v <= self.H - 1)


class AircraftObject(_Projected):
    """An aircraft silhouette along its path, drawn with supersampled exact coverage.

    Drawn in depth order with the other objects (:func:`render_objects`) and hidden by the
    ground ring; its label's coverage, centroid and bbox count only the unhidden part.
    """

    layer = "air"
    cls = "aircraft"

    def __init__(self, spec, path: AircraftPath, cam: Camera, site_enu, t_s: np.ndarray,
                 visibility_m: float, tint: tuple[float, float] = (0.0, 0.0)):
        self.object_id = spec.object_id
        self.fine_class = spec.kind
        self.contrast = spec.contrast
        self.visibility_m = visibility_m
        self.tint = tint
        self.active = (t_s >= spec.t_start_s) & (t_s <= spec.t_end_s)
        if path.t_range_s is not None:
            lo, hi = path.t_range_s
            self.active &= (t_s >= lo) & (t_s <= hi)
        self.sil = aircraft_silhouette(spec.kind, spec.wingspan_m, spec.length_m)
        self.path, self.cam, self.t_s = path, cam, t_s
        self.site = np.asarray(site_enu, float)
        pos = path.position_enu(t_s) - self.site
        ur, vr = cam.enu_to_pixel(pos)
        self.ref = np.stack([ur, vr], -1)
        self.range_m = np.linalg.norm(pos, axis=-1)
        self.in_lens = _in_lens(cam, pos)
        self.W, self.H = cam.width_px, cam.height_px
        self._c0, self._chunk = -1, None                  # outline pixels, CHUNK frames at a time
        self.splits = self.sil.splits
        self.alphas = self.sil.alphas
        self.shades = self.sil.shades or (1.0,) * len(self.alphas)

    CHUNK = 256

    def outline_px(self, k: int) -> np.ndarray:
        """Pixels (P, 2) of the outline points at frame k (projected a chunk at a time)."""
        c0 = (k // self.CHUNK) * self.CHUNK
        if c0 != self._c0:
            t = self.t_s[c0:c0 + self.CHUNK]
            pos = self.path.position_enu(t)
            axes = self.path.axes(t)                      # (T, 3, 3) columns fwd, left, up
            pts = pos[:, None, :] + np.einsum("tij,pj->tpi", axes, self.sil.points)
            u, v = self.cam.enu_to_pixel((pts - self.site).reshape(-1, 3))
            self._chunk = np.stack([u, v], -1).reshape(len(t), -1, 2)
            self._c0 = c0
        return self._chunk[k - c0]

    def prepare(self, k: int, c: Canvas):
        """(label, Layer) of frame k; Layer None when nothing can be drawn."""
        if not self.active[k]:
            return None, None
        u, v = self.ref[k]
        pts = self.outline_px(k)
        rng_m = self.range_m[k]
        W, H = c.W, c.H
        no = (0, 0, 0, 0)
        if not self.in_lens[k] or not np.all(np.isfinite(pts)):
            return _hidden_label(_label(self, k, u, v, 0.0, no, False, rng_m)), None
        umin, vmin, umax, vmax, size = _extent(pts)
        patch = _even_patch(umin, umax, vmin, vmax, W, H)
        if patch is None or size > 2 * max(W, H):
            return _hidden_label(_label(self, k, u, v, size, no, False, rng_m)), None
        x0, y0, x1, y1 = patch
        origin = np.array([x0, y0], float)
        polys = np.split(pts, self.splits)
        alpha = coverage_raster(polys, self.alphas, x0, y0, x1 - x0, y1 - y0)
        tot = float(alpha.sum())
        if tot <= 1e-6:
            return _hidden_label(_label(self, k, u, v, size, no, False, rng_m)), None
        # colour: a fraction of the local sky luma (before anything is drawn), fading with
        # range (extinction); sampled at the centroid of the whole silhouette
        cu = float((alpha.sum(0) * np.arange(x0, x1)).sum() / tot)
        cv_ = float((alpha.sum(1) * np.arange(y0, y1)).sum() / tot)
        iu = int(min(max(round(cu), 0), W - 1))
        iv = int(min(max(round(cv_), 0), H - 1))
        sky_y = float(c.sky_y[iv, iu])
        ce = self.contrast * math.exp(-rng_m / self.visibility_m)
        lum = min(255.0, max(0.0, sky_y * (1 - ce)))
        lab = _label(self, k, u, v, size, no, True, rng_m, cu, cv_, sky_y - lum)
        return lab, Layer(self, k, rng_m, x0, y0, alpha, True, lab,
                          paint=(polys, origin, sky_y, ce))

    def render(self, L: Layer, c: Canvas) -> None:
        polys, origin, sky_y, ce = L.paint
        h, w = L.alpha.shape
        # shading: each part's contrast scaled by its shade (drawn at 1x; coverage is exact)
        shade = np.ones((h, w), np.float32)
        for j in [j for j, sh in enumerate(self.shades) if sh != 1.0] + [
                j for j, sh in enumerate(self.shades) if sh == 1.0 and self.alphas[j] >= 1]:
            q = np.rint((polys[j] - origin) * _ONE).astype(np.int32)
            cv2.fillPoly(shade, [q], float(self.shades[j]), cv2.LINE_8, _SHIFT)
        lum_map = np.clip(sky_y * (1 - ce * shade), 0, 255)
        c.blend(L.x0, L.y0, L.draw_alpha(c), (lum_map, 128 + self.tint[0], 128 + self.tint[1]))


class BirdObject(_Projected):
    """A flapping bird (0.3-1 m) on a wandering 3D path tens to hundreds of metres away."""

    layer = "sky"
    cls = "bird"
    fine_class = "bird"

    def __init__(self, object_id, cam: Camera, t_s: np.ndarray, rng: np.random.Generator,
                 range_m=(20.0, 250.0), duration_s=30.0):
        self.object_id = object_id
        span = rng.uniform(0.3, 1.0)
        self.span_m = span
        near, far = range_m
        r0 = math.exp(rng.uniform(math.log(near), math.log(far)))
        az0 = rng.uniform(0, 2 * math.pi)
        el0 = math.radians(rng.uniform(10, 75))
        p0 = np.array([r0 * math.cos(el0) * math.sin(az0), r0 * math.cos(el0) * math.cos(az0),
                       max(3.0, r0 * math.sin(el0))])
        speed = rng.uniform(10, 20)
        dt = 0.02
        tg = np.arange(min(t_s.min(), 0.0) - dt, t_s.max() + 2 * dt, dt)
        n = len(tg)
        # smooth random turn rate and climb rate
        turn = np.convolve(rng.normal(0, 1, n + 100), np.ones(50) / 50, "same")[50:50 + n]
        turn *= math.radians(40) / max(turn.std(), 1e-9)
        climb = np.convolve(rng.normal(0, 1, n + 100), np.ones(80) / 80, "same")[50:50 + n]
        climb *= 1.0 / max(climb.std(), 1e-9)
        pos = np.empty((n, 3))
        p = p0.copy()
        hdg = rng.uniform(0, 2 * math.pi)
        for i in range(n):  # steer back when leaving the shell
            dist = np.linalg.norm(p[:2])
            if dist > far * 1.2 or p[2] > far or p[2] < 3:
                to_site = math.atan2(-p[0], -p[1])
                dh = (to_site - hdg + math.pi) % (2 * math.pi) - math.pi
                hdg += 0.5 * dh * dt
            hdg += turn[i] * dt
            vz = climb[i] + (2.0 if p[2] < 5 else 0.0)
            p = p + dt * np.array([speed * math.sin(hdg), speed * math.cos(hdg), vz])
            pos[i] = p
        P = np.stack([np.interp(t_s, tg, pos[:, j]) for j in range(3)], -1)
        vel = np.gradient(P, t_s, axis=0) if len(t_s) > 1 else np.zeros_like(P)
        f = rng.uniform(3, 7)
        ph = rng.uniform(0, 2 * math.pi)
        glide = (np.sin(2 * math.pi * t_s / rng.uniform(2, 6) + rng.uniform(0, 6)) > 0.4)
        flap = np.sin(2 * math.pi * f * t_s + ph) * np.where(glide, 0.15, 1.0)
        body = bird_points(span, flap)                    # (T, 10, 3)
        axes = body_axes(vel)
        pts = P[:, None, :] + np.einsum("tij,tpj->tpi", axes, body)
        cam_origin = np.zeros(3)
        self._project(cam, pts - cam_origin, P)
        self.lum = rng.uniform(25, 80)

    def prepare(self, k: int, c: Canvas):
        pts = self.px[k]
        u, v = self.ref[k]
        umin, vmin, umax, vmax, size = _extent(pts)
        no = (0, 0, 0, 0)
        patch = _even_patch(umin, umax, vmin, vmax, c.W, c.H)
        if not self._ref_in_image(k) or patch is None:
            return _hidden_label(_label(self, k, u, v, size, no, False, self.range_m[k])), None
        sky_y = float(c.sky_y[int(round(v)), int(round(u))])
        lab = _label(self, k, u, v, size, no, True, self.range_m[k], u, v, sky_y - self.lum)
        # anti-aliased fill (as Canvas.fill draws it: a bird of a pixel or two stays a
        # visible speck), blended through the ground ring
        L = _aa_layer(self, k, [pts], c, True, lab)
        if L is None:
            return _hidden_label(lab), None
        return lab, L

    def render(self, L: Layer, c: Canvas) -> None:
        x0, y0, x1, y1 = L.rect
        if c.sky_frac is None or c.sky_frac[y0:y1, x0:x1].min() >= 1.0:
            c.fill([self.px[L.k]], (self.lum, 128, 128))      # open sky: the same, faster
        else:
            c.blend(x0, y0, L.draw_alpha(c), (self.lum, 128, 128))


class InsectObject(_Drawn):
    """An insect centimetres from the lens: large, defocus-blurred, fast and erratic."""

    layer = "lens"
    cls = "insect"
    fine_class = "insect"

    def __init__(self, object_id, cam: Camera, t_s: np.ndarray, rng: np.random.Generator):
        self.object_id = object_id
        self.cam = cam
        self.size_m = rng.uniform(0.005, 0.02)
        dt = 0.01
        tg = np.arange(t_s.min() - dt, t_s.max() + 2 * dt, dt)
        n = len(tg)
        p = np.array([rng.normal(0, 0.1), rng.normal(0, 0.1), rng.uniform(0.1, 0.4)])
        v = rng.normal(0, 0.6, 3)
        pos = np.empty((n, 3))
        for i in range(n):
            if rng.random() < dt / 0.12:  # erratic: new velocity every ~0.12 s
                v = rng.normal(0, 0.8, 3)
            r = np.linalg.norm(p)
            if r > 0.6 or p[2] < 0.08:
                v = -0.8 * p / max(r, 1e-6) + np.array([0, 0, 0.3])
            p = p + v * dt
            pos[i] = p
        P = np.stack([np.interp(t_s, tg, pos[:, j]) for j in range(3)], -1)
        self.P = P
        # active in a few windows (flies in and out)
        act = np.zeros(len(t_s), bool)
        t0 = t_s.min()
        dur = t_s.max() - t0
        for _ in range(int(rng.integers(1, 3))):
            a = t0 + rng.uniform(0, max(dur - 0.5, 0.1))
            act |= (t_s >= a) & (t_s <= a + rng.uniform(0.5, 2.5))
        self.active = act
        u, vv = cam.enu_to_pixel(P)
        self.ref = np.stack([u, vv], -1)
        self.range_m = np.linalg.norm(P, axis=1)
        self.in_lens = _in_lens(cam, P)
        theta = np.arctan2(np.hypot(*(P @ cam.R_enu_cam)[:, :2].T), (P @ cam.R_enu_cam)[:, 2])
        scale = cam.lens.radial_scale_px_per_rad(theta)
        self.radius_px = np.clip(scale * self.size_m / 2 / self.range_m, 1.0, 60)
        self.blur_px = np.clip(1.0 / self.range_m, 0.5, 12)
        # out of focus, an opaque body spreads over its blur disc: its peak opacity drops
        self.opacity = 0.85 * np.minimum(1.0, 2.0 * (self.radius_px
                                                      / (self.radius_px + self.blur_px)) ** 2)
        self.lum = rng.uniform(10, 50)

    def prepare(self, k: int, c: Canvas):
        if not self.active[k]:
            return None, None
        u, v = self.ref[k]
        r, b = float(self.radius_px[k]), float(self.blur_px[k])
        k0 = max(k - 1, 0)
        du, dv = (self.ref[k] - self.ref[k0]) * 0.5   # motion blur over half a frame
        ext = r + 3 * b + abs(du) + abs(dv) + 2
        no = (0, 0, 0, 0)
        if not (self.in_lens[k] and 0 <= u < c.W and 0 <= v < c.H):
            return _hidden_label(_label(self, k, u, v, 2 * r, no, False, self.range_m[k])), None
        patch = _even_patch(u - ext, u + ext, v - ext, v + ext, c.W, c.H, pad=0)
        if patch is None:
            return _hidden_label(_label(self, k, u, v, 2 * r, no, False, self.range_m[k])), None
        x0, y0, x1, y1 = patch
        # defocus blur: draw and blur at a reduced scale q (a wide Gaussian is smooth)
        q = max(1, int(b // 1.5))
        hq, wq = max(2, (y1 - y0 + q - 1) // q), max(2, (x1 - x0 + q - 1) // q)
        m = np.zeros((hq, wq), np.uint8)
        sc = _ONE / q
        p0 = (int((u - du - x0 + 0.5) * sc - _ONE / 2), int((v - dv - y0 + 0.5) * sc - _ONE / 2))
        p1 = (int((u - x0 + 0.5) * sc - _ONE / 2), int((v - y0 + 0.5) * sc - _ONE / 2))
        cv2.line(m, p0, p1, 255, max(1, int(round(2 * r / q))), cv2.LINE_AA, _SHIFT)
        cv2.circle(m, p1, max(1, int(r * sc)), 255, -1, cv2.LINE_AA, _SHIFT)
        a = cv2.GaussianBlur(m.astype(np.float32) * (float(self.opacity[k]) / 255), (0, 0),
                             max(b / q, 0.3))
        if q > 1:
            a = cv2.resize(a, (wq * q, hq * q), interpolation=cv2.INTER_LINEAR)
        a = np.ascontiguousarray(a[:y1 - y0, :x1 - x0])
        if float(a.sum()) <= 1e-6:
            return _hidden_label(_label(self, k, u, v, 2 * r, no, False, self.range_m[k])), None
        sky_y = float(c.sky_y[int(v), int(u)])
        lab = _label(self, k, u, v, 2 * r, no, True, self.range_m[k], u, v, sky_y - self.lum)
        return lab, Layer(self, k, self.range_m[k], x0, y0, a, False, lab)

    def render(self, L: Layer, c: Canvas) -> None:
        c.blend(L.x0, L.y0, L.alpha, (self.lum, 128, 128))


class GroundObject(_Projected):
    """A person or a car moving on the ground around the image rim (a projected 3D box)."""

    layer = "ground"
    cls = "ground"

    def __init__(self, object_id, cam: Camera, t_s: np.ndarray, rng: np.random.Generator,
                 camera_height_m: float, duration_s: float):
        self.object_id = object_id
        car = rng.random() < 0.4
        self.fine_class = "car" if car else "person"
        if car:
            half = np.array([2.25, 0.9, 0.75])
            d0, speed = rng.uniform(25, 150), rng.uniform(6, 15)
            self.yuv = _CAR_YUV[int(rng.integers(len(_CAR_YUV)))]
        else:
            half = np.array([0.25, 0.18, 0.85])
            d0, speed = rng.uniform(6, 60), rng.uniform(0.9, 1.7)
            self.yuv = _CLOTHES_YUV[int(rng.integers(len(_CLOTHES_YUV)))]
        az = rng.uniform(0, 2 * math.pi)
        hdg = az + math.pi / 2 + rng.normal(0, 0.4)
        tc = rng.uniform(0, duration_s)
        c0 = np.array([d0 * math.sin(az), d0 * math.cos(az), -camera_height_m + half[2]])
        vel = speed * np.array([math.sin(hdg), math.cos(hdg), 0.0])
        P = c0 + (t_s - tc)[:, None] * vel
        if not car:  # walking bob
            P[:, 2] += 0.03 * np.sin(2 * math.pi * 1.8 * t_s)
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1)
                            for sz in (-1, 1)]) * half
        ax = body_axes(np.repeat(vel[None], len(t_s), 0))
        pts = P[:, None, :] + np.einsum("tij,pj->tpi", ax, corners)
        self._project(cam, pts, P)
        self.pts_in_lens = _in_lens(cam, pts)

    def prepare(self, k: int, c: Canvas):
        pts = self.px[k]
        u, v = self.ref[k]
        umin, vmin, umax, vmax, size = _extent(pts)
        no = (0, 0, 0, 0)
        if not self._drawn(k):
            return _hidden_label(_label(self, k, u, v, size, no, False, self.range_m[k])), None
        hull = self._hull(k)
        L = _aa_layer(self, k, [hull], c, False, _label(self, k, u, v, size, no, True,
                                                        self.range_m[k], u, v), lazy=True)
        if L is None:
            return _hidden_label(_label(self, k, u, v, size, no, False, self.range_m[k])), None
        L.paint = hull
        return L.lab, L

    def render(self, L: Layer, c: Canvas) -> None:
        c.fill([L.paint], self.yuv)

    def _drawn(self, k) -> bool:
        pts = self.px[k]
        size = max(np.ptp(pts[:, 0]), np.ptp(pts[:, 1]))
        return bool(self._ref_in_image(k) and self.pts_in_lens[k].all() and size <= self.W / 3)

    def _hull(self, k):
        return cv2.convexHull(self.px[k].astype(np.float32))[:, 0, :].astype(float)



class TreeObject(_Projected):
    """A tree crown near the horizon swaying in the wind (its trunk is in the ground ring)."""

    layer = "ground"
    cls = "tree"
    fine_class = "tree"

    def __init__(self, object_id, cam: Camera, t_s: np.ndarray, rng: np.random.Generator,
                 camera_height_m: float, brightness: float, free_sector_deg=None):
        self.object_id = object_id
        d = rng.uniform(20, 80)
        az = rng.uniform(0, 2 * math.pi)
        if free_sector_deg is not None:  # keep sectors (e.g. the approach) clear of trees
            az = math.radians(_free_azimuth_deg(free_sector_deg, rng.uniform(0, 1)))
        R = rng.uniform(2.0, 5.0)
        hc = rng.uniform(5, 12)
        e_r = np.array([math.sin(az), math.cos(az), 0.0])
        e_p = np.array([math.cos(az), -math.sin(az), 0.0])
        c0 = d * e_r + np.array([0, 0, hc - camera_height_m])
        amp = rng.uniform(0.1, 0.5)
        f = rng.uniform(0.2, 0.6)
        ph = rng.uniform(0, 2 * math.pi)
        sway = amp * np.sin(2 * math.pi * f * t_s + ph) + 0.3 * amp * np.sin(
            2 * math.pi * 2.3 * f * t_s + 2 * ph)
        n = 28
        phi = np.linspace(0, 2 * math.pi, n, endpoint=False)
        bumps = 1 + sum(rng.uniform(0, 0.12) * np.sin(m * phi + rng.uniform(0, 6))
                        for m in range(3, 9))
        flutter = 1 + 0.03 * np.sin(2 * math.pi * 1.3 * t_s[:, None] + 5 * phi[None])
        rad = R * bumps[None] * flutter                        # (T, n)
        C = c0 + sway[:, None] * e_p                            # (T, 3)
        # crown top sways more than its base
        off = (np.sin(phi)[None] * 0.5 + 0.5) * sway[:, None]
        pts = (C[:, None, :] + (rad * np.cos(phi))[..., None] * e_p
               + (rad * np.sin(phi))[..., None] * np.array([0, 0, 1.0])
               + off[..., None] * e_p * 0.5)
        self._project(cam, pts, C)
        self.trunk = (c0 - np.array([0, 0, hc]), c0 - np.array([0, 0, R * 0.8]))
        self.trunk_w_m = R * 0.15
        self.trunk_px = None
        self.yuv = (brightness * rng.uniform(0.2, 0.32), rng.uniform(112, 122),
                    rng.uniform(110, 122))
        self.cam = cam

    def draw_trunk(self, sky) -> None:
        """Draw the static trunk into the ground layer of ``sky`` (a SkyRenderer), once."""
        a, b = self.trunk
        u, v = self.cam.enu_to_pixel(np.stack([a, b]))
        if not np.all(np.isfinite(u)) or not _in_lens(self.cam, np.stack([a, b])).all():
            return
        thick = max(1, int(round(self.cam.lens.radial_scale_px_per_rad(1.5)
                                 * self.trunk_w_m / np.linalg.norm(b))))
        p0 = (int(u[0] * _ONE), int(v[0] * _ONE))
        p1 = (int(u[1] * _ONE), int(v[1] * _ONE))
        self.trunk_px = np.array([[u[0], v[0]], [u[1], v[1]]]) + np.array([[-1, -1], [1, 1]]) * (
            thick / 2)
        cv2.line(sky.ground_y, p0, p1, int(self.yuv[0] * 0.8), thick, cv2.LINE_AA, _SHIFT)
        cv2.line(sky.ground_mask, p0, p1, 255, thick, cv2.LINE_8, _SHIFT)
        h0 = (int((u[0] - 0.5) * _ONE / 2), int((v[0] - 0.5) * _ONE / 2))
        h1 = (int((u[1] - 0.5) * _ONE / 2), int((v[1] - 0.5) * _ONE / 2))
        th2 = max(1, thick // 2)
        cv2.line(sky.ground_u, h0, h1, 124, th2, cv2.LINE_8, _SHIFT)
        cv2.line(sky.ground_v, h0, h1, 132, th2, cv2.LINE_8, _SHIFT)
        cv2.line(sky.ground_mask_uv, h0, h1, 255, th2, cv2.LINE_8, _SHIFT)
        sky.sky_mask[:] = 255 - sky.ground_mask
        sky.sky_mask_uv[:] = 255 - sky.ground_mask_uv

    def prepare(self, k: int, c: Canvas):
        pts = self.px[k]
        u, v = self.ref[k]
        ext = pts if self.trunk_px is None else np.concatenate([pts, self.trunk_px])
        umin, vmin = ext.min(0)   # the tree's extent includes its (static) trunk
        umax, vmax = ext.max(0)
        size = float(max(umax - umin, vmax - vmin))
        no = (0, 0, 0, 0)
        if not self._ref_in_image(k):
            return _hidden_label(_label(self, k, u, v, size, no, False, self.range_m[k])), None
        L = _aa_layer(self, k, [pts], c, False, _label(self, k, u, v, size, no, True,
                                                       self.range_m[k], u, v), lazy=True)
        if L is None:
            return _hidden_label(_label(self, k, u, v, size, no, False, self.range_m[k])), None
        if self.trunk_px is not None:
            t0, t1 = self.trunk_px.min(0), self.trunk_px.max(0)
            bx, by, bw, bh = _bbox_from_extent(t0[0], t1[0], t0[1], t1[1], c.W, c.H)
            if bw > 0 and bh > 0:
                L.extra = (bx, by, bx + bw - 1, by + bh - 1)
        L.paint = pts
        return L.lab, L

    def render(self, L: Layer, c: Canvas) -> None:
        c.fill([L.paint], self.yuv)


def _tree_sectors(free) -> list[tuple[float, float]]:
    """[from, to] or [[from, to], ...] (degrees, clockwise) -> list of (from, to)."""
    if len(free) and np.ndim(free[0]) == 0:
        free = [free]
    return [(float(a), float(b)) for a, b in free]


def _free_azimuth_deg(free, x: float) -> float:
    """The azimuth (deg) at fraction x in [0, 1) of the length of the azimuths outside
    every sector of ``free`` (trees' ``tree_free_azimuth_deg``); uniform for uniform x."""
    sectors = _tree_sectors(free)
    if len(sectors) == 1:   # one sector: from its end, clockwise
        lo, hi = sectors[0]
        width = (hi - lo) % 360.0
        return (hi + x * (360.0 - width)) % 360.0 if width > 0 else 360.0 * x
    grid = (np.arange(3600) + 0.5) / 10.0        # 0.1-degree bins
    free_bin = np.ones(3600, bool)
    for lo, hi in sectors:
        free_bin &= ~(((grid - lo) % 360.0) <= ((hi - lo) % 360.0))
    idx = np.nonzero(free_bin)[0]
    if not len(idx):
        return 360.0 * x
    f = x * len(idx)
    i = min(int(f), len(idx) - 1)
    return float((idx[i] + (f - i)) / 10.0) % 360.0


def _aa_layer(obj, k, polys, c: Canvas, air: bool, lab: dict, lazy: bool = False):
    """Layer of polygons drawn with ``Canvas.fill`` (anti-aliased): the same coverage."""
    allp = polys[0] if len(polys) == 1 else np.concatenate(polys)
    lo, hi = allp.min(0), allp.max(0)
    patch = _even_patch(float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]), c.W, c.H)
    if patch is None:
        return None
    x0, y0, x1, y1 = patch

    def make_alpha():
        m = np.zeros((y1 - y0, x1 - x0), np.uint8)
        off = np.array([x0, y0], float)
        cv2.fillPoly(m, [np.rint((p - off) * _ONE).astype(np.int32) for p in polys], 255,
                     cv2.LINE_AA, _SHIFT)
        return np.multiply(m, np.float32(1.0 / 255.0), dtype=np.float32)

    if lazy and len(polys) == 1 and not air:
        # large ground-layer polygons: when nothing overlaps them their label comes from the
        # polygon itself (area centroid, extent box), the coverage is never rasterized
        mo = cv2.moments(polys[0].astype(np.float32))
        if mo["m00"] > 4.0 and lo[0] >= 0 and lo[1] >= 0 and hi[0] <= c.W - 1 \
                and hi[1] <= c.H - 1:
            bx, by, bw, bh = _bbox_from_extent(lo[0], hi[0], lo[1], hi[1], c.W, c.H)
            stats = (float(mo["m00"]), float(mo["m10"] / mo["m00"]),
                     float(mo["m01"] / mo["m00"]), bx, by, bx + bw - 1, by + bh - 1)
            return Layer(obj, k, obj.range_m[k], x0, y0, None, air, lab,
                         rect=(x0, y0, x1, y1), lazy=(make_alpha, stats))
    return Layer(obj, k, obj.range_m[k], x0, y0, make_alpha(), air, lab)


def make_distractors(dis, cam: Camera, t_s: np.ndarray, rng: np.random.Generator,
                     camera_height_m: float, brightness: float, duration_s: float,
                     first_id: int = 1000) -> list:
    """This site's own birds, insects, ground objects and trees (ids from ``first_id``)."""
    objs: list = []
    oid = first_id
    for _ in range(dis.trees):
        objs.append(TreeObject(oid, cam, t_s, rng, camera_height_m, brightness,
                               dis.tree_free_azimuth_deg))
        oid += 1
    for _ in range(dis.ground):
        objs.append(GroundObject(oid, cam, t_s, rng, camera_height_m, duration_s))
        oid += 1
    for _ in range(dis.birds):
        objs.append(BirdObject(oid, cam, t_s, rng, dis.bird_range_m, duration_s))
        oid += 1
    for _ in range(dis.insects):
        objs.append(InsectObject(oid, cam, t_s, rng))
        oid += 1
    return objs
