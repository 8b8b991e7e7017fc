"""Labelled crops for training the aircraft / other classifier, cut from rendered scenes.

Each scene is a one-site, 960x960 survey rendered by the normal simulator path (sky,
clouds, distractors, sensor noise, H.264 at the normal bitrate) with several aircraft at
random ranges, aspects, kinds, sizes and contrasts; the video is decoded and every visible
object is cut as the detect stage cuts a detection (:func:`crop_box`): its bounding box grown
by ``margin`` of its size on each side (0.5, as ``skyfix.detect``'s ``crop_margin``),
centred, at least ``min_crop_px`` (16) a side, BGR colour from the decoded frame
(``DecodedFrame.crop_bgr``, clipped at the frame edge). "other" mixes birds, insects,
people and cars, trees, and cloud edges.

Layout::

    CROPS_DIR/aircraft/000123.png
    CROPS_DIR/other/000456.png
    CROPS_DIR/labels.csv   file,class,fine_class,range_m,size_px,contrast,scene,frame,object_id
"""

from __future__ import annotations

import math
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

__all__ = ["export_crops", "crop_box"]

# share of each distractor kind in the "other" class
_OTHER_MIX = {"bird": 0.3, "insect": 0.13, "person": 0.1, "car": 0.1, "tree": 0.2,
              "cloud": 0.17}
_SPAN = {"jet": (10.0, 60.0), "prop": (10.0, 35.0), "helicopter": (8.0, 20.0)}


def crop_box(x: int, y: int, w: int, h: int, margin: float = 0.5,
             min_px: int = 16) -> tuple[int, int, int, int]:
    """The crop (x, y, w, h) the detect stage cuts around a bounding box.

    The box grown by ``margin`` of its size on each side (0.5: twice the box), centred, at
    least ``min_px`` a side; the same rule as ``skyfix.detect`` (``crop_margin``,
    ``crop_min_px``). The crop may extend past the frame; reading clips it.
    """
    cw = max(min_px, int(math.ceil(w * (1 + 2 * margin))))
    ch = max(min_px, int(math.ceil(h * (1 + 2 * margin))))
    cx, cy = x + w / 2.0, y + h / 2.0
    return int(round(cx - cw / 2.0)), int(round(cy - ch / 2.0)), cw, ch


def _scene_dict(rng: np.random.Generator, i: int, n_aircraft: int) -> dict:
    over = float(rng.uniform(0, 1))
    sky = {"brightness": float(rng.uniform(110, 225)), "overcast": over,
           "cloud_cover": float(rng.uniform(0, 0.85)), "cloud_contrast": float(rng.uniform(0.05, 0.25)),
           "cloud_height_m": float(rng.uniform(600, 4000)),
           "cloud_scale_m": float(rng.uniform(300, 2000)),
           "wind_mps": [float(rng.normal(0, 8)), float(rng.normal(0, 8))],
           "sun": bool(rng.random() < 0.4), "sun_azimuth_deg": float(rng.uniform(0, 360)),
           "sun_elevation_deg": float(rng.uniform(10, 80)),
           "noise_sigma": float(rng.uniform(0.8, 3.5)),
           "vignetting": float(rng.uniform(0.15, 0.5))}
    aircraft = []
    for j in range(n_aircraft):
        kind = str(rng.choice(["jet", "prop", "helicopter"], p=[0.45, 0.35, 0.2]))
        span = float(np.exp(rng.uniform(*np.log(_SPAN[kind]))))
        rng_m = float(np.exp(rng.uniform(math.log(60), math.log(4000))))
        el = math.radians(rng.uniform(4, 88))
        az = rng.uniform(0, 2 * math.pi)
        p = [rng_m * math.cos(el) * math.sin(az), rng_m * math.cos(el) * math.cos(az),
             rng_m * math.sin(el)]
        contrast = float(rng.uniform(-0.35, 0.85)) if rng.random() < 0.25 else float(
            rng.uniform(0.15, 0.85))
        aircraft.append({
            "object_id": j + 1, "kind": kind, "wingspan_m": span, "contrast": contrast,
            "path": {"type": "level", "start_enu_m": [float(x) for x in p],
                     "heading_deg": float(rng.uniform(0, 360)),
                     "speed_mps": float(rng.uniform(0, 8) if kind == "helicopter" and rng.random() < 0.3
                                        else rng.uniform(30, 120)),
                     "climb_mps": float(rng.normal(0, 4))}})
    return {
        "name": f"crops-{i}", "duration_s": 2.0, "fps": 2.0, "width_px": 960,
        "origin": {"lat_deg": 35.0, "lon_deg": 139.0, "alt_m": 50.0},
        "sky": sky,
        "distractors": {"birds": 14, "insects": 4, "ground": 10, "trees": 8,
                        "bird_range_m": [10.0, 200.0]},
        "sites": [{"name": "S", "east_m": 0.0, "north_m": 0.0, "up_m": 1.5,
                   "start_phase_s": 0.0, "clock_jitter_s": 0.0,
                   "camera": {"model": "equidistant", "px_per_deg": 4.807,
                              "heading_deg": float(rng.uniform(0, 360))}}],
        "aircraft": aircraft,
    }


def export_crops(out_dir: str | Path, n_per_class: int = 1000, seed: int = 0,
                 size_px: int | None = None, margin: float = 0.5, min_crop_px: int = 16,
                 progress: bool = False) -> int:
    """Write ``n_per_class`` aircraft and ``n_per_class`` other crops (see module docstring).

    Parameters
    ----------
    out_dir : CROPS_DIR (aircraft/, other/, labels.csv are replaced)
    n_per_class : crops per class
    seed : random seed (same seed, same crops)
    size_px : resize every crop to size_px x size_px (None: keep the detector's size)
    margin : bounding box growth on each side (0.5: 50% of the box per side, as detect)
    min_crop_px : smallest crop side (16, as detect)

    Returns the number of crops written.
    """
    from skyfix.simulate.core import _render_site
    from skyfix.simulate.scenario import scenario_from_dict
    from skyfix.video import VideoReader

    out = Path(out_dir)
    for sub in ("aircraft", "other"):
        if (out / sub).is_dir():
            shutil.rmtree(out / sub)
        (out / sub).mkdir(parents=True)
    rng = np.random.default_rng([seed, 5150])
    want_other = {k: int(round(v * n_per_class)) for k, v in _OTHER_MIX.items()}
    want_other["bird"] += n_per_class - sum(want_other.values())
    got = {"aircraft": 0, **{k: 0 for k in want_other}}
    rows = []
    n_written = 0
    scene = 0
    tmp = Path(tempfile.mkdtemp(prefix="skyfix-crops-"))
    try:
        while (got["aircraft"] < n_per_class
               or any(got[k] < want_other[k] for k in want_other)) and scene < 10_000:
            need_air = got["aircraft"] < n_per_class
            scen = scenario_from_dict(_scene_dict(rng, scene, 14 if need_air else 0),
                                      source=f"<crops scene {scene}>")
            sdir = tmp / f"s{scene}"
            _render_site(scen, 0, int(seed * 100_003 + scene), str(sdir), False)
            lab = pd.read_parquet(sdir / "truth" / "S" / "labels.parquet")
            lab = lab[lab.visible & (lab.bbox_w_px >= 2) & (lab.bbox_h_px >= 2)]
            with VideoReader(sdir / "S" / "seg-0001.mp4") as rd:
                frames = list(rd)
            # one crop per object and scene, from a random frame (no near-duplicates)
            lab = lab.assign(_r=rng.random(len(lab))).sort_values("_r")
            lab = lab.drop_duplicates("object_id").drop(columns="_r")
            for f in frames:
                H, W = f.gray.shape
                fl = lab[lab.frame_index == f.index].rename(columns={"class": "cls"})
                air = fl[fl["cls"] == "aircraft"]
                air_boxes = air[["bbox_x_px", "bbox_y_px", "bbox_w_px", "bbox_h_px"]].to_numpy()
                cands = []
                for r in fl.itertuples():
                    cls = "aircraft" if r.cls == "aircraft" else "other"
                    fine = r.fine_class
                    if cls == "aircraft":
                        if got["aircraft"] >= n_per_class or max(r.bbox_w_px, r.bbox_h_px) < 3:
                            continue
                    else:
                        if fine not in want_other or got[fine] >= want_other[fine]:
                            continue
                    box = crop_box(r.bbox_x_px, r.bbox_y_px, r.bbox_w_px, r.bbox_h_px,
                                   margin, min_crop_px)
                    if cls == "other" and _overlaps(box, air_boxes):
                        continue
                    cands.append((cls, fine, box, r.range_m, r.size_px, r.contrast,
                                  r.object_id))
                # cloud edges and textured sky where a frame difference could fire
                if got["cloud"] < want_other["cloud"]:
                    for _ in range(6):
                        s = int(np.exp(rng.uniform(math.log(16), math.log(90))))
                        x0, y0 = int(rng.integers(0, W - s)), int(rng.integers(0, H - s))
                        g = f.gray[y0:y0 + s, x0:x0 + s]
                        if g.min() < 20 or g.std() < 2.5:
                            continue
                        box = (x0, y0, s, s)
                        if _overlaps(box, air_boxes) or _overlaps(box, fl[
                                ["bbox_x_px", "bbox_y_px", "bbox_w_px", "bbox_h_px"]].to_numpy()):
                            continue
                        cands.append(("other", "cloud", box, math.nan, float(s), math.nan, -1))
                        break
                for cls, fine, (x0, y0, w, h), rng_m, size, contrast, oid in cands:
                    key = "aircraft" if cls == "aircraft" else fine
                    if got[key] >= (n_per_class if cls == "aircraft" else want_other[fine]):
                        continue
                    img = f.crop_bgr(x0, y0, w, h)
                    if img.size == 0 or min(img.shape[:2]) < 4:
                        continue
                    if size_px:
                        img = cv2.resize(img, (size_px, size_px), interpolation=(
                            cv2.INTER_AREA if max(img.shape[:2]) > size_px else cv2.INTER_LINEAR))
                    name = f"{cls}/{n_written:06d}.png"
                    cv2.imwrite(str(out / name), img)
                    rows.append({"file": name, "class": cls, "fine_class": fine,
                                 "range_m": rng_m, "size_px": size, "contrast": contrast,
                                 "scene": scene, "frame": f.index, "object_id": oid})
                    got[key] += 1
                    n_written += 1
            shutil.rmtree(sdir, ignore_errors=True)
            scene += 1
            if progress:
                print(f"scene {scene}: {got}", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    pd.DataFrame(rows, columns=["file", "class", "fine_class", "range_m", "size_px",
                                "contrast", "scene", "frame", "object_id"]).to_csv(
        out / "labels.csv", index=False, float_format="%.3f")
    return n_written


def _overlaps(box, boxes) -> bool:
    if len(boxes) == 0:
        return False
    x, y, w, h = box
    b = np.asarray(boxes)
    ix = np.minimum(x + w, b[:, 0] + b[:, 2]) - np.maximum(x, b[:, 0])
    iy = np.minimum(y + h, b[:, 1] + b[:, 3]) - np.maximum(y, b[:, 1])
    return bool(np.any((ix > 0) & (iy > 0)))
