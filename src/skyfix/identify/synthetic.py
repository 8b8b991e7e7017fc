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

__all__ = ["render_crop", "make_crop_set", "AIRCRAFT_KINDS", "OTHER_KINDS"]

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


def _aircraft(rng, img, kind: str):
    h, w = img.shape[:2]
    size = min(h, w) * rng.uniform(0.45, 0.85)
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


def _bird(rng, img):
    h, w = img.shape[:2]
    size = min(h, w) * rng.uniform(0.3, 0.8)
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


def _blob(rng, img, soft: bool):
    h, w = img.shape[:2]
    mask = np.zeros((h, w), np.float32)
    n = rng.integers(1, 4)
    for _ in range(n):
        cx, cy = w / 2 + rng.normal(0, w * 0.08), h / 2 + rng.normal(0, h * 0.08)
        a, b = min(h, w) * rng.uniform(0.06, 0.3), min(h, w) * rng.uniform(0.06, 0.3)
        cv2.ellipse(mask, (int(cx), int(cy)), (max(1, int(a)), max(1, int(b))),
                    rng.uniform(0, 180), 0, 360, 1.0, -1, cv2.LINE_AA)
    if soft:
        mask = cv2.GaussianBlur(mask, (0, 0), min(h, w) * rng.uniform(0.05, 0.15))
    return mask


def render_crop(cls: str, rng: np.random.Generator, *, kind: str | None = None,
                size_px: int | None = None) -> np.ndarray:
    """Render one synthetic crop.

    Parameters
    ----------
    cls : ``"aircraft"`` or ``"other"``
    rng : random generator (fixed seed for reproducible sets)
    kind : sub-kind (see ``AIRCRAFT_KINDS``, ``OTHER_KINDS``); random if None
    size_px : crop side before the random aspect; random 10-64 if None

    Returns
    -------
    ndarray (h, w, 3) uint8, BGR
    """
    if cls not in ("aircraft", "other"):
        raise ValueError(f"cls must be 'aircraft' or 'other', got {cls!r}")
    if kind is None:
        kind = str(rng.choice(AIRCRAFT_KINDS if cls == "aircraft" else OTHER_KINDS,
                              p=[0.5, 0.35, 0.15] if cls == "aircraft" else None))
    s = int(size_px or int(np.exp(rng.uniform(np.log(10), np.log(64)))))
    h = max(6, int(s * rng.uniform(0.7, 1.3)))
    w = max(6, int(s * rng.uniform(0.7, 1.3)))
    hi = 4  # render at 4x and shrink: anti-aliased small objects
    H, W = h * hi, w * hi
    blur = rng.uniform(0.0, 1.2) * hi
    if kind in AIRCRAFT_KINDS:
        bg = _sky(rng, H, W)
        mask = _aircraft(rng, bg, kind)
        color = _object_color(rng, bg, 0.65)
    elif kind == "bird":
        bg = _sky(rng, H, W)
        mask = _bird(rng, bg)
        color = _object_color(rng, bg, 0.85) * np.array([0.9, 0.95, 1.05])
    elif kind == "insect":
        bg = _sky(rng, H, W) if rng.random() < 0.7 else _ground(rng, H, W)
        mask = _blob(rng, bg, soft=True)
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
        mask = _blob(rng, bg, soft=True) * rng.uniform(0.3, 0.9)
        color = np.full(3, rng.uniform(200, 255))
    elif kind == "person":
        bg = _ground(rng, H, W)
        mask = np.zeros((H, W), np.float32)
        cx, cy = W / 2, H / 2
        hh = min(H, W) * rng.uniform(0.4, 0.8)
        cv2.ellipse(mask, (int(cx), int(cy)), (max(1, int(hh * 0.15)), int(hh * 0.45)),
                    rng.uniform(-20, 20), 0, 360, 1.0, -1, cv2.LINE_AA)
        cv2.circle(mask, (int(cx), int(cy - hh * 0.55)), max(1, int(hh * 0.1)), 1.0, -1)
        color = rng.uniform(20, 230, 3)
    elif kind == "car":
        bg = _ground(rng, H, W)
        mask = np.zeros((H, W), np.float32)
        L = min(H, W) * rng.uniform(0.4, 0.8)
        box = cv2.boxPoints(((W / 2, H / 2), (L, L * rng.uniform(0.35, 0.55)),
                             rng.uniform(0, 180)))
        cv2.fillPoly(mask, [box.astype(np.int32)], 1.0, cv2.LINE_AA)
        color = rng.uniform(20, 240, 3)
    elif kind == "tree":
        bg = _ground(rng, H, W) if rng.random() < 0.5 else _sky(rng, H, W)
        noise = cv2.GaussianBlur(rng.normal(0, 1, (H, W)).astype(np.float32), (0, 0),
                                 rng.uniform(1.5, 4) * hi / 2)
        mask = (noise > rng.uniform(-0.2, 0.3) * noise.std()).astype(np.float32)
        mask *= _blob(rng, bg, soft=True) > 0.2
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
