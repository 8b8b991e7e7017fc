"""Synthetic bounding-box crops (aircraft / other) for tests and for a fallback training set.

This is identify's own small renderer, independent of :mod:`skyfix.simulate` (which renders
whole surveys and exports crops of its own). It draws, on sky or ground backgrounds:

* ``aircraft``: fixed-wing silhouettes (fuselage, wings, tail plane, optional engines) seen at
  any roll/heading, dark against bright sky or lit against darker sky, and helicopters
  (body, tail boom, rotor disc blur);
* ``other``: birds (flapping V shapes, blobs), insects (near-camera out-of-focus dots and
  streaks), clouds (soft edges), people and cars on ground textures, moving foliage.

Crops are BGR uint8 arrays, as OpenCV and the detection table's ``crop_png`` hold them.
"""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

__all__ = ["render_crop", "make_crop_set", "synthetic_detections", "AIRCRAFT_KINDS", "OTHER_KINDS"]

AIRCRAFT_KINDS = ("jet", "prop", "helicopter")
OTHER_KINDS = ("bird", "insect", "cloud", "person", "car", "tree")


def _sky(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A sky background: blue gradient, overcast grey or bright haze, with noise."""
    kind = rng.choice(["blue", "overcast", "haze", "dusk"], p=[0.45, 0.3, 0.15, 0.1])
    if kind == "blue":
        base = np.array([rng.uniform(170, 250), rng.uniform(120, 200), rng.uniform(60, 150)])
    elif kind == "overcast":
        g = rng.uniform(120, 230)
        base = np.array([g + rng.uniform(0, 12), g + rng.uniform(-4, 6), g - rng.uniform(0, 10)])
    elif kind == "haze":
        base = np.array([rng.uniform(200, 250), rng.uniform(200, 245), rng.uniform(190, 240)])
    else:
        base = np.array([rng.uniform(90, 170), rng.uniform(90, 150), rng.uniform(110, 200)])
    yy = np.linspace(-1, 1, h)[:, None, None]
    xx = np.linspace(-1, 1, w)[None, :, None]
    a = rng.uniform(0, 2 * np.pi)
    grad = (np.cos(a) * xx + np.sin(a) * yy) * rng.uniform(0, 18)
    img = base[None, None, :] + grad + rng.normal(0, rng.uniform(1, 5), (h, w, 3))
    return img


def _ground(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A ground background: grass, asphalt, soil or building texture."""
    kind = rng.choice(["grass", "asphalt", "soil", "wall"])
    base = {"grass": [rng.uniform(30, 70), rng.uniform(90, 150), rng.uniform(40, 90)],
            "asphalt": [rng.uniform(70, 120)] * 3,
            "soil": [rng.uniform(50, 90), rng.uniform(80, 120), rng.uniform(110, 160)],
            "wall": [rng.uniform(120, 200), rng.uniform(120, 200), rng.uniform(120, 200)]}[kind]
    noise = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), rng.uniform(0.6, 2))
    tex = noise[..., None] * rng.uniform(8, 25)
    return np.asarray(base, float)[None, None, :] + tex + rng.normal(0, 3, (h, w, 3))


def _poly(img, pts, color, blur_mask):
    mask = np.zeros(img.shape[:2], np.float32)
    cv2.fillPoly(mask, [np.round(pts * 16).astype(np.int32)], 1.0, lineType=cv2.LINE_AA, shift=4)
    blur_mask += mask
    return mask


def _rotate(pts: np.ndarray, ang: float, scale: float, cx: float, cy: float,
            squash: float = 1.0) -> np.ndarray:
    """Rotate points (N, 2) by ``ang``, foreshorten y by ``squash``, scale and move."""
    p = pts.copy()
    p[:, 1] *= squash
    c, s = np.cos(ang), np.sin(ang)
    R = np.array([[c, -s], [s, c]])
    return p @ R.T * scale + np.array([cx, cy])


def _composite(bg: np.ndarray, mask: np.ndarray, color, rng, blur_sigma: float) -> np.ndarray:
    if blur_sigma > 0:
        mask = cv2.GaussianBlur(mask, (0, 0), blur_sigma)
    mask = np.clip(mask, 0, 1)[..., None]
    col = np.asarray(color, float)[None, None, :]
    # a little shading across the object
    shade = rng.normal(0, 6, bg.shape)
    return bg * (1 - mask) + (col + shade) * mask


def _object_color(rng, bg: np.ndarray, dark_p: float = 0.6):
    lum = bg.mean()
    if rng.random() < dark_p:  # silhouette against bright sky
        v = rng.uniform(20, max(25, lum * 0.55))
        return np.array([v, v, v]) + rng.normal(0, 6, 3)
    v = rng.uniform(min(lum + 15, 250), 255)
    return np.array([v, v, v]) + rng.normal(0, 6, 3)


def _aircraft(rng, img, kind: str, fill: float):
    h, w = img.shape[:2]
    size = min(h, w) * fill
    cx, cy = w / 2 + rng.normal(0, w * 0.04), h / 2 + rng.normal(0, h * 0.04)
    ang = rng.uniform(0, 2 * np.pi)
    squash = rng.uniform(0.25, 1.0) if rng.random() < 0.4 else 1.0  # viewed from the side
    mask = np.zeros((h, w), np.float32)
    if kind in ("jet", "prop"):
        L = 0.5
        span = rng.uniform(0.35, 0.55) if kind == "jet" else rng.uniform(0.45, 0.6)
        sweep = rng.uniform(0.08, 0.2) if kind == "jet" else rng.uniform(-0.02, 0.04)
        fw = rng.uniform(0.035, 0.06)
        fus = np.array([[-fw, -L], [fw, -L], [fw, L * 0.85], [0, L], [-fw, L * 0.85]])
        chord = rng.uniform(0.07, 0.12)
        wy = rng.uniform(-0.05, 0.12)
        wing = np.array([[0, wy + chord], [span, wy - sweep], [span, wy - sweep - chord * 0.5],
                         [0, wy - chord * 0.2], [-span, wy - sweep - chord * 0.5],
                         [-span, wy - sweep]])
        ts = span * rng.uniform(0.3, 0.42)
        tail = np.array([[0, -L + 0.12], [ts, -L + 0.02], [ts, -L - 0.02], [0, -L + 0.04],
                         [-ts, -L - 0.02], [-ts, -L + 0.02]])
        parts = [fus, wing, tail]
        if kind == "jet" and rng.random() < 0.6:
            for sx in (-1, 1):
                e = np.array([[-0.025, -0.05], [0.025, -0.05], [0.025, 0.07], [-0.025, 0.07]])
                parts.append(e + np.array([sx * span * 0.4, wy - sweep * 0.4]))
        for p in parts:
            _poly(img, _rotate(p, ang, size, cx, cy, squash), 1.0, mask)
    else:  # helicopter
        body = cv2.ellipse2Poly((0, 0), (14, 22), 0, 0, 360, 20).astype(float) / 100
        boom = np.array([[-0.03, -0.1], [0.03, -0.1], [0.02, -0.5], [-0.02, -0.5]])
        fin = np.array([[-0.1, -0.5], [0.1, -0.5], [0.1, -0.46], [-0.1, -0.46]])
        for p in (body, boom, fin):
            _poly(img, _rotate(p, ang, size, cx, cy, squash), 1.0, mask)
        disc = np.zeros_like(mask)
        r = size * rng.uniform(0.4, 0.55)
        cv2.ellipse(disc, (int(cx), int(cy)), (int(r), max(1, int(r * squash))),
                    np.degrees(ang), 0, 360, 1.0, -1, cv2.LINE_AA)
        mask = np.maximum(mask, disc * rng.uniform(0.15, 0.35))
    return mask


def _bird(rng, img, fill: float):
    h, w = img.shape[:2]
    size = min(h, w) * fill
    cx, cy = w / 2 + rng.normal(0, w * 0.05), h / 2 + rng.normal(0, h * 0.05)
    ang = rng.uniform(0, 2 * np.pi)
    mask = np.zeros((h, w), np.float32)
    flap = rng.uniform(-0.35, 0.45)  # wing tip height: V (up), flat, or down
    bw = rng.uniform(0.03, 0.07)
    span = rng.uniform(0.35, 0.5)
    kink = rng.uniform(0.4, 0.6)
    body = cv2.ellipse2Poly((0, 0), (int(bw * 100), int(rng.uniform(12, 20))), 0, 0, 360, 20)
    _poly(img, _rotate(body.astype(float) / 100, ang, size, cx, cy), 1.0, mask)
    for sx in (-1, 1):
        wing = np.array([[0, 0.04], [sx * span * kink, flap * 0.5 + 0.03],
                         [sx * span, flap], [sx * span * kink, flap * 0.5 - 0.05], [0, -0.04]])
        _poly(img, _rotate(wing, ang, size, cx, cy), 1.0, mask)
    tail = np.array([[0, -0.1], [0.06, -0.26], [-0.06, -0.26]])
    _poly(img, _rotate(tail, ang, size, cx, cy), 1.0, mask)
    return mask


def _blob(rng, img, soft: bool, fill: float = 0.6):
    h, w = img.shape[:2]
    mask = np.zeros((h, w), np.float32)
    n = rng.integers(1, 4)
    for _ in range(n):
        cx, cy = w / 2 + rng.normal(0, w * 0.08 * fill), h / 2 + rng.normal(0, h * 0.08 * fill)
        a = min(h, w) * fill * rng.uniform(0.15, 0.5)
        b = min(h, w) * fill * rng.uniform(0.15, 0.5)
        cv2.ellipse(mask, (int(cx), int(cy)), (max(1, int(a)), max(1, int(b))),
                    rng.uniform(0, 180), 0, 360, 1.0, -1, cv2.LINE_AA)
    if soft:
        mask = cv2.GaussianBlur(mask, (0, 0), min(h, w) * rng.uniform(0.05, 0.15))
    return mask


def render_crop(cls: str, rng: np.random.Generator, *, kind: str | None = None,
                size_px: int | None = None, min_crop_px: int = 16) -> np.ndarray:
    """Render one synthetic crop.

    Parameters
    ----------
    cls : ``"aircraft"`` or ``"other"``
    rng : random generator (fixed seed for reproducible sets)
    kind : sub-kind (see ``AIRCRAFT_KINDS``, ``OTHER_KINDS``); random if None
    size_px : crop side (about); random if None: object 2-56 px, crop at least
        ``min_crop_px`` with a margin around it

    Returns
    -------
    ndarray (h, w, 3) uint8, BGR
    """
    if cls not in ("aircraft", "other"):
        raise ValueError(f"cls must be 'aircraft' or 'other', got {cls!r}")
    if kind is None:
        kind = str(rng.choice(AIRCRAFT_KINDS if cls == "aircraft" else OTHER_KINDS,
                              p=[0.5, 0.35, 0.15] if cls == "aircraft" else None))
    # object extent (px) and the crop around it: like the detector's crops, at least
    # ``min_crop_px`` wide with a margin, so a small object is a few pixels inside its crop
    if size_px is not None:
        obj = float(size_px) * rng.uniform(0.45, 0.85)
    else:
        obj = float(np.exp(rng.uniform(np.log(4.0 if cls == "aircraft" else 2.0), np.log(56.0))))
        if cls == "other" and kind in ("bird", "insect") and rng.random() < 0.5:
            obj = float(np.exp(rng.uniform(np.log(1.5), np.log(10.0))))  # mostly small
    s = max(min_crop_px, obj * rng.uniform(1.15, 1.7) + 2)
    fill = float(np.clip(obj / s, 0.05, 0.95))
    h = max(6, int(round(s * rng.uniform(0.85, 1.15))))
    w = max(6, int(round(s * rng.uniform(0.85, 1.15))))
    hi = 4  # render at 4x and shrink: anti-aliased small objects
    H, W = h * hi, w * hi
    blur = rng.uniform(0.0, 1.2) * hi
    if kind in AIRCRAFT_KINDS:
        bg = _sky(rng, H, W)
        mask = _aircraft(rng, bg, kind, fill)
        color = _object_color(rng, bg, 0.65)
    elif kind == "bird":
        bg = _sky(rng, H, W)
        mask = _bird(rng, bg, fill)
        color = _object_color(rng, bg, 0.85) * np.array([0.9, 0.95, 1.05])
    elif kind == "insect":
        bg = _sky(rng, H, W) if rng.random() < 0.7 else _ground(rng, H, W)
        mask = _blob(rng, bg, soft=True, fill=fill)
        if rng.random() < 0.5:  # motion streak
            k = max(3, int(min(H, W) * rng.uniform(0.1, 0.4)))
            kern = np.zeros((k, k), np.float32)
            kern[k // 2, :] = 1.0 / k
            M = cv2.getRotationMatrix2D((k / 2 - 0.5, k / 2 - 0.5), rng.uniform(0, 180), 1.0)
            kern = cv2.warpAffine(kern, M, (k, k))
            mask = cv2.filter2D(mask, -1, kern / max(kern.sum(), 1e-6)) * 1.5
        color = _object_color(rng, bg, 0.8)
        blur += rng.uniform(1, 3) * hi
    elif kind == "cloud":
        bg = _sky(rng, H, W)
        mask = _blob(rng, bg, soft=True, fill=max(fill, 0.5)) * rng.uniform(0.3, 0.9)
        color = np.full(3, rng.uniform(200, 255))
    elif kind == "person":
        bg = _ground(rng, H, W)
        mask = np.zeros((H, W), np.float32)
        cx, cy = W / 2, H / 2
        hh = min(H, W) * fill
        cv2.ellipse(mask, (int(cx), int(cy)), (max(1, int(hh * 0.15)), int(hh * 0.45)),
                    rng.uniform(-20, 20), 0, 360, 1.0, -1, cv2.LINE_AA)
        cv2.circle(mask, (int(cx), int(cy - hh * 0.55)), max(1, int(hh * 0.1)), 1.0, -1)
        color = rng.uniform(20, 230, 3)
    elif kind == "car":
        bg = _ground(rng, H, W)
        mask = np.zeros((H, W), np.float32)
        L = min(H, W) * fill
        box = cv2.boxPoints(((W / 2, H / 2), (L, L * rng.uniform(0.35, 0.55)),
                             rng.uniform(0, 180)))
        cv2.fillPoly(mask, [box.astype(np.int32)], 1.0, cv2.LINE_AA)
        color = rng.uniform(20, 240, 3)
    elif kind == "tree":
        bg = _ground(rng, H, W) if rng.random() < 0.5 else _sky(rng, H, W)
        noise = cv2.GaussianBlur(rng.normal(0, 1, (H, W)).astype(np.float32), (0, 0),
                                 rng.uniform(1.5, 4) * hi / 2)
        mask = (noise > rng.uniform(-0.2, 0.3) * noise.std()).astype(np.float32)
        mask *= _blob(rng, bg, soft=True, fill=max(fill, 0.6)) > 0.2
        color = np.array([rng.uniform(20, 70), rng.uniform(60, 130), rng.uniform(20, 80)])
    else:
        raise ValueError(f"unknown kind {kind!r}")
    img = _composite(bg, mask, color, rng, blur)
    img = cv2.resize(np.clip(img, 0, 255).astype(np.float32), (w, h),
                     interpolation=cv2.INTER_AREA)
    img += rng.normal(0, rng.uniform(0.5, 4), img.shape)  # sensor noise
    out = np.clip(img, 0, 255).astype(np.uint8)
    if rng.random() < 0.5:  # compression artefacts as in H.264 video
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.uniform(40, 90))])
        out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return out


def make_crop_set(out_dir: str | Path, n_per_class: int, seed: int = 0) -> Path:
    """Write ``n_per_class`` crops per class as OUT/aircraft/*.png, OUT/other/*.png, labels.csv.

    Same layout as :func:`skyfix.simulate.export_crops` and the paper's training set.
    """
    out = Path(out_dir)
    rng = np.random.default_rng(seed)
    rows = []
    for cls in ("aircraft", "other"):
        (out / cls).mkdir(parents=True, exist_ok=True)
        for i in range(n_per_class):
            img = render_crop(cls, rng)
            name = f"{cls}/{cls}_{i:06d}.png"
            cv2.imwrite(str(out / name), img)
            rows.append((name, cls))
    with (out / "labels.csv").open("w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(["path", "class"])
        wr.writerows(rows)
    return out


# --- synthetic detection tables (tracks) ---------------------------------------------------

DETECTION_COLUMNS = ["site", "video", "frame_index", "t_unix_s", "det_id", "u_px", "v_px",
                     "bbox_x_px", "bbox_y_px", "bbox_w_px", "bbox_h_px", "area_px",
                     "contrast", "azimuth_deg", "elevation_deg", "ray_e", "ray_n", "ray_u"]


def _straight_flight(rng, t, t_mid, heading_deg, height_m, speed_mps, offset_m):
    """ENU positions (T, 3) of a straight, level flight passing closest at t_mid."""
    h = np.radians(heading_deg)
    d = np.array([np.sin(h), np.cos(h), 0.0])
    perp = np.array([np.cos(h), -np.sin(h), 0.0])
    return (d[None] * (speed_mps * (t - t_mid))[:, None] + perp * offset_m
            + np.array([0, 0, height_m]))


def _wander(rng, t, range_m, speed_mps, turn_rate_rad_s, climb=True):
    """ENU positions of an object wandering near the camera (bird, insect)."""
    n = len(t)
    dt = np.diff(t, prepend=t[0])
    az0, el0 = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(15, 80))
    p0 = range_m * np.array([np.cos(el0) * np.sin(az0), np.cos(el0) * np.cos(az0), np.sin(el0)])
    head = rng.uniform(0, 2 * np.pi)
    omega = rng.normal(0, turn_rate_rad_s, n).cumsum() * 0.05
    head = head + np.cumsum(omega * dt)
    vz = rng.normal(0, 0.3 * speed_mps, n) if climb else np.zeros(n)
    v = np.stack([np.sin(head) * speed_mps, np.cos(head) * speed_mps,
                  np.convolve(vz, np.ones(10) / 10, "same")], axis=1)
    p = p0 + np.cumsum(v * dt[:, None], axis=0)
    p[:, 2] = np.maximum(p[:, 2], 2.0)
    return p


def synthetic_detections(seed: int = 0, *, duration_s: float = 60.0, fps: float = 10.0,
                         n_aircraft: int = 2, n_birds: int = 3, n_insects: int = 1,
                         crossing: bool = True, clutter_per_frame: float = 0.0,
                         gaps_s: tuple[tuple[float, float], ...] = (),
                         sigma_deg: float = 0.08, p_detect: float = 0.97,
                         with_crops: bool = False, t0_unix_s: float = 1.7e9,
                         px_per_deg: float = 5.0, site: str = "A") -> pd.DataFrame:
    """A synthetic detection table with truth columns ``object_id`` and ``truth_class``.

    Aircraft fly straight and level (a great circle on the sky); with ``crossing`` the first
    two pass over the zenith at the same moment on perpendicular headings, at different
    heights (their directions cross at the zenith). Birds and insects wander near the camera.
    ``gaps_s``: time windows (seconds from start) in which aircraft are hidden (cloud).
    ``clutter_per_frame``: Poisson rate of single false detections anywhere in the sky.
    Columns follow the detection table (docs/architecture.md); ``crop_png`` if ``with_crops``.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(0, duration_s, 1.0 / fps)
    objs = []  # (object_id, class, positions (T, 3), size_m)
    for i in range(n_aircraft):
        if crossing and i < 2:
            t_mid, heading, height, off = duration_s / 2, 90.0 * i + rng.uniform(-5, 5), \
                [300.0, 450.0][i], 0.0
        else:
            t_mid = rng.uniform(0.2, 0.8) * duration_s
            heading, height, off = rng.uniform(0, 360), rng.uniform(150, 800), rng.uniform(-600, 600)
        speed = rng.uniform(50, 80)
        objs.append((i, "aircraft", _straight_flight(rng, t, t_mid, heading, height, speed, off),
                     rng.uniform(12, 40)))
    for j in range(n_birds):
        objs.append((100 + j, "bird", _wander(rng, t, rng.uniform(20, 120), rng.uniform(6, 15), 1.5),
                     rng.uniform(0.3, 1.2)))
    for j in range(n_insects):
        objs.append((200 + j, "insect", _wander(rng, t, rng.uniform(1, 4), rng.uniform(1, 4), 6.0),
                     rng.uniform(0.005, 0.02)))
    rows = []
    sig = np.radians(sigma_deg)
    for oid, cls, pos, size_m in objs:
        rng_m = np.linalg.norm(pos, axis=1)
        ray = pos / rng_m[:, None]
        ray = ray + rng.normal(0, sig, ray.shape)
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        el = np.degrees(np.arcsin(ray[:, 2]))
        vis = (el > 3.0) & (rng.random(len(t)) < p_detect)
        if cls == "aircraft":
            for a, b in gaps_s:
                vis &= ~((t >= a) & (t < b))
        if cls != "aircraft":  # wanderers appear for a while only
            a = rng.uniform(0, 0.6) * duration_s
            vis &= (t >= a) & (t < a + rng.uniform(3, 20))
        size_px = np.clip(np.degrees(size_m / rng_m) * px_per_deg, 1.5, 80)
        for k in np.nonzero(vis)[0]:
            rows.append((k, oid, cls, ray[k], size_px[k]))
    n_frames = len(t)
    n_clutter = rng.poisson(clutter_per_frame * n_frames)
    for _ in range(n_clutter):
        k = int(rng.integers(n_frames))
        az, el = rng.uniform(0, 2 * np.pi), np.arcsin(rng.uniform(0.05, 1))
        r = np.array([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)])
        rows.append((k, -1, "clutter", r, rng.uniform(1.5, 6)))
    rows.sort(key=lambda x: (x[0], x[1]))
    ray = np.array([r[3] for r in rows]).reshape(-1, 3)
    az = np.degrees(np.mod(np.arctan2(ray[:, 0], ray[:, 1]), 2 * np.pi))
    el = np.degrees(np.arcsin(np.clip(ray[:, 2], -1, 1)))
    rr = px_per_deg * (90 - el)
    u = 960 - rr * np.sin(np.radians(az))
    v = 960 - rr * np.cos(np.radians(az))
    size = np.array([r[4] for r in rows])
    fi = np.array([r[0] for r in rows], np.int64)
    df = pd.DataFrame({
        "site": site, "video": "seg-0001.mp4", "frame_index": fi,
        "t_unix_s": t0_unix_s + t[fi], "det_id": np.arange(len(rows), dtype=np.int64),
        "u_px": u, "v_px": v,
        "bbox_x_px": np.floor(u - size / 2).astype(np.int32),
        "bbox_y_px": np.floor(v - size / 2).astype(np.int32),
        "bbox_w_px": np.ceil(size).astype(np.int32), "bbox_h_px": np.ceil(size).astype(np.int32),
        "area_px": size ** 2 * 0.5, "contrast": rng.uniform(10, 60, len(rows)),
        "azimuth_deg": az, "elevation_deg": el,
        "ray_e": ray[:, 0], "ray_n": ray[:, 1], "ray_u": ray[:, 2],
        "object_id": np.array([r[1] for r in rows], np.int64),
        "truth_class": [r[2] for r in rows],
    })
    if with_crops:
        crops = []
        for cls, s in zip(df["truth_class"], size):
            kind = {"aircraft": None, "bird": "bird", "insect": "insect"}.get(cls, "cloud")
            img = render_crop("aircraft" if cls == "aircraft" else "other", rng, kind=kind,
                              size_px=int(np.clip(s * 1.6, 8, 64)))
            crops.append(cv2.imencode(".png", img)[1].tobytes())
        df["crop_png"] = crops
    return df
