"""Detection quality against simulator truth: recall, precision, centroid error.

Matching, per site and frame (:func:`match_detections`, also used by
:func:`skyfix.identify.evaluate.evaluate_identify`): a detection is a candidate for a visible
aircraft only if

- its centroid lies within ``max(match_min_px, match_size_factor * size_px + match_blur_px)``
  of the truth centroid (``size_px`` is the larger side of the object's *visible* image
  extent, so 0.5 x extent is the object's own half-width, plus a few pixels of blur), and
- its blob (``area_px``) is not much larger than the object's visible image:
  ``area_px <= match_area_factor * bbox_w_px * bbox_h_px + match_area_min_px`` (the visible
  bbox area bounds the visible silhouette; the absolute allowance covers tiny dots whose
  blurred, frame-differenced blob is a few pixels wide). A blob that is mostly something else
  (a swaying tree that an aircraft passes behind) is not a detection of that object.

Distractors (birds, insects, cars, trees: counted neither way) keep the loose radius
``max(match_min_px, other_size_factor * size_px)`` and no area test: their blobs are often a
swaying part of a large object. Candidates are taken nearest first, one-to-one. Then

- recall (aircraft): matched visible aircraft labels / visible aircraft labels;
- precision (aircraft): detections matched to an aircraft / (those + false detections); false
  = matched to no truth object and not inside any truth object's box, or a second (partial)
  detection inside an aircraft's box. Detections of birds, insects, cars and trees (matched,
  or inside their drawn box) are real moving objects (the identify stage's job), so they
  count neither way; so do blobs of an aircraft that is mostly hidden (under
  ``VISIBLE_MIN_FRACTION`` of it unhidden: not required for recall) inside its visible part's
  box ("aircraft-hidden");
- centroid error: distance from the detection's barycentre to the truth barycentre
  (``centroid_u_px, centroid_v_px`` when the labels have them, else ``u_px, v_px``); the RMS
  is over aircraft spanning >= ``min_size_px``.

Recall and centroid error are binned by slant range and by the magnitude of the truth
contrast (grey levels; a sky-brighter aircraft's is negative; the paper's "detection limit",
its issue 3), for all visible aircraft labels (the raw figure) and again
under the issue's condition ("clear": the aircraft is not occluded at all -
``visible_fraction`` >= 0.999 -, its box touches no tree or ground object's box in that
frame - against open sky -, and its centroid lies inside the detection mask that
``skyfix detect`` used, ``OUT/detect/<site>/mask.png``). Each label also gets a miss reason.
Videos without a finished, complete ``.done.json`` are listed in ``incomplete`` (and printed
first): their figures are not final.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from skyfix.errors import DataError

__all__ = ["DetectionEvaluation", "evaluate_detections", "match_detections", "area_compatible",
           "label_conditions", "HIDDEN",
           "DEFAULT_RANGE_BINS_M", "DEFAULT_CONTRAST_BINS"]

#: truth class of a blob of a mostly hidden aircraft (counted neither way)
HIDDEN = "aircraft-hidden"
DEFAULT_RANGE_BINS_M = (0.0, 250.0, 500.0, 1000.0, 2000.0, 5000.0, math.inf)
DEFAULT_CONTRAST_BINS = (0.0, 5.0, 10.0, 20.0, 40.0, 80.0, math.inf)  # grey levels


@dataclass
class DetectionEvaluation:
    """Results of :func:`evaluate_detections`.

    overall : dict (recall, precision, centroid_rms_px, counts)
    by_range, by_contrast : DataFrames with one row per bin
    matches : the aircraft labels with matched detection columns (``det_id``, ``err_px``)
    """

    overall: dict
    by_range: pd.DataFrame
    by_contrast: pd.DataFrame
    matches: pd.DataFrame
    clear_by_range: pd.DataFrame | None = None
    incomplete: list | None = None

    def format(self) -> str:
        o = self.overall
        lines = []
        for f in self.incomplete or ():
            lines.append(f"WARNING: incomplete detections, figures not final: {f}")
        lines += [f"aircraft labels {o['n_truth']}, matched {o['n_matched']}, "
                 f"recall {_pct(o['recall'])}, precision {_pct(o['precision'])} "
                 f"({o['n_false']} false detections of which {o['n_parts']} second parts of an "
                 f"aircraft; {o['n_other']} of other moving objects; "
                 f"{o.get('n_hidden', 0)} of mostly hidden aircraft, counted neither way)",
                 f"centroid error (aircraft >= {o['min_size_px']:g} px): RMS "
                 f"{_f(o['centroid_rms_px'])} px, median {_f(o['centroid_median_px'])} px "
                 f"over {o['n_centroid']}", ""]
        for title, df in (("slant range (m)", self.by_range),
                          ("contrast (grey)", self.by_contrast)):
            lines.append(f"{title:>18} {'labels':>7} {'recall':>7} {'rms_px':>7} "
                         f"{'rms>=5px':>8} {'median':>7}")
            for _, r in df.iterrows():
                lines.append(f"{r['bin']:>18} {int(r['n_truth']):>7} {_pct(r['recall']):>7} "
                             f"{_f(r['rms_px']):>7} {_f(r['rms_large_px']):>8} "
                             f"{_f(r['median_px']):>7}")
            lines.append("")
        if self.clear_by_range is not None:
            c = o.get("clear", {})
            lines.append(f"clear aircraft (unoccluded, against open sky, inside the mask): "
                         f"{c.get('n_truth', 0)} of {o['n_truth']} labels, recall "
                         f"{_pct(c.get('recall'))}")
            lines.append(f"{'slant range (m)':>18} {'labels':>7} {'recall':>7} {'rms_px':>7} "
                         f"{'rms>=5px':>8} {'median':>7}")
            for _, r in self.clear_by_range.iterrows():
                lines.append(f"{r['bin']:>18} {int(r['n_truth']):>7} {_pct(r['recall']):>7} "
                             f"{_f(r['rms_px']):>7} {_f(r['rms_large_px']):>8} "
                             f"{_f(r['median_px']):>7}")
            lines.append("")
            reasons = self.matches.loc[self.matches["det_id"] < 0, "condition"].value_counts()
            if len(reasons):
                lines.append("misses by condition: " + ", ".join(
                    f"{k} {v}" for k, v in reasons.items()))
        return "\n".join(lines)


def _pct(x) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{100 * x:.1f}%"


def _f(x) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.3f}"


MATCH_MIN_PX = 3.0        # smallest match radius (px)
MATCH_SIZE_FACTOR = 0.5   # match radius per px of visible extent: the object's half-width
MATCH_BLUR_PX = 3.0       # added to the radius: blur, frame-differencing smear (px)
MATCH_AREA_FACTOR = 4.0   # blob area at most this x the visible bbox area ...
MATCH_AREA_MIN_PX = 25.0  # ... plus this (px^2): a tiny dot's blurred blob
OTHER_SIZE_FACTOR = 0.75  # distractors: match radius per px of size (no area test)


def area_compatible(area_px, bbox_w_px, bbox_h_px, *, match_area_factor: float = MATCH_AREA_FACTOR,
                    match_area_min_px: float = MATCH_AREA_MIN_PX) -> np.ndarray:
    """Whether detection blobs of ``area_px`` (px^2) can be detections of truth objects whose
    visible part spans ``bbox_w_px`` x ``bbox_h_px``: ``area_px <= match_area_factor * w * h
    + match_area_min_px``. Unknown areas (NaN) are compatible. Vectorized (numpy broadcast)."""
    a = np.asarray(area_px, float)
    lim = (match_area_factor * np.asarray(bbox_w_px, float) * np.asarray(bbox_h_px, float)
           + match_area_min_px)
    return ~(a > lim)


def match_detections(dets: pd.DataFrame, labels: pd.DataFrame, *,
                     match_min_px: float = MATCH_MIN_PX,
                     match_size_factor: float = MATCH_SIZE_FACTOR,
                     match_blur_px: float = MATCH_BLUR_PX,
                     match_area_factor: float = MATCH_AREA_FACTOR,
                     match_area_min_px: float = MATCH_AREA_MIN_PX,
                     other_size_factor: float = OTHER_SIZE_FACTOR,
                     aircraft_class: str = "aircraft") -> tuple[pd.DataFrame, pd.DataFrame]:
    """One-to-one nearest-first matching of detections and visible labels of one site.

    The aircraft match rule (radius from the visible extent, blob area compatible with the
    visible area; see the module doc; distractors keep ``other_size_factor * size_px``) uses
    the area test only where the columns exist: without ``area_px``
    in ``dets`` or ``bbox_w_px``/``bbox_h_px`` in ``labels`` the area test is skipped.
    The same area test decides whether an unmatched blob inside an aircraft's box is a second,
    partial detection of it ("aircraft-part").

    Labels are where the object is in the image; so are the detections' image centroids
    (``u_px`` less ``shake_du_px``, the mount-shake correction, when the table has it).

    Returns (labels with ``det_id``, ``err_px``, ``du_px``, ``dv_px`` (NaN/-1 unmatched),
    detections with ``truth_class`` ("" when unmatched)).
    """
    stabilized = {"shake_du_px", "shake_dv_px"} <= set(dets.columns)
    if stabilized:
        uv = dets[["u_px", "v_px"]].copy()
        dets = dets.assign(u_px=dets["u_px"] - dets["shake_du_px"].fillna(0.0),
                           v_px=dets["v_px"] - dets["shake_dv_px"].fillna(0.0))
    lab = labels[labels["visible"].astype(bool)].reset_index(drop=True).copy()
    lab["_li"] = np.arange(len(lab))
    tu = "centroid_u_px" if "centroid_u_px" in lab else "u_px"
    tv = "centroid_v_px" if "centroid_v_px" in lab else "v_px"
    keys = ["frame_index"]
    if "video" in lab and "video" in dets and lab["video"].notna().all():
        keys = ["video", "frame_index"]
    use_area = "area_px" in dets and {"bbox_w_px", "bbox_h_px"} <= set(lab.columns)
    dcols = keys + ["det_id", "u_px", "v_px"] + (["area_px"] if use_area else [])
    d = dets[dcols].rename(columns={"u_px": "du", "v_px": "dv"})
    lcols = (keys + ["_li", "class", tu, tv, "size_px"]
             + (["bbox_w_px", "bbox_h_px"] if use_area else []))
    pairs = d.merge(lab[lcols], on=keys)
    pairs["dist"] = np.hypot(pairs["du"] - pairs[tu], pairs["dv"] - pairs[tv])
    size = pairs["size_px"].to_numpy(float)
    is_air = (pairs["class"] == aircraft_class).to_numpy()
    lim = np.maximum(match_min_px, np.where(is_air, match_size_factor * size + match_blur_px,
                                            other_size_factor * size))
    ok = pairs["dist"].to_numpy() <= lim
    if use_area:
        ok &= ~is_air | area_compatible(pairs["area_px"], pairs["bbox_w_px"],
                                        pairs["bbox_h_px"], match_area_factor=match_area_factor,
                                        match_area_min_px=match_area_min_px)
    pairs = pairs[ok].sort_values("dist", kind="stable")
    taken_d, taken_l, rows = set(), set(), []
    for det_id, li, dist, du, dv, u, v in zip(pairs["det_id"], pairs["_li"], pairs["dist"],
                                              pairs["du"], pairs["dv"], pairs[tu], pairs[tv]):
        if det_id in taken_d or li in taken_l:
            continue
        taken_d.add(det_id)
        taken_l.add(li)
        rows.append((li, det_id, dist, du - u, dv - v))
    m = pd.DataFrame(rows, columns=["_li", "det_id", "err_px", "du_px", "dv_px"])
    out = lab.merge(m, on="_li", how="left").drop(columns="_li")
    out["det_id"] = out["det_id"].fillna(-1).astype(np.int64)
    cls = dict(zip(out.loc[out["det_id"] >= 0, "det_id"], out.loc[out["det_id"] >= 0, "class"]))
    dets = dets.copy()
    dets["truth_class"] = [cls.get(k, "") for k in dets["det_id"]]
    # unmatched detections inside the drawn box of a distractor (a swaying tree, a walking
    # person: large objects whose moving part is not their reference point) are "other"
    # objects; inside an aircraft's box they are "aircraft-part" (a second, partial
    # detection of one aircraft: counted as false in the precision)
    free = dets[dets["truth_class"] == ""]
    if len(free) and {"bbox_x_px", "bbox_w_px"} <= set(lab.columns):
        b = _in_boxes(free, lab, keys, use_area, aircraft_class, match_area_factor,
                      match_area_min_px)
        b["c"] = np.where(b["class"] == aircraft_class, "aircraft-part", b["class"])
        b = b.sort_values("c").drop_duplicates("det_id")  # "aircraft-part" sorts first
        part = dict(zip(b["det_id"], b["c"]))
        sel = dets["truth_class"] == ""
        dets.loc[sel, "truth_class"] = [part.get(k, "") for k in dets.loc[sel, "det_id"]]
    # blobs inside the visible part of an aircraft under VISIBLE_MIN_FRACTION unhidden (sinking
    # behind the treeline): not required for recall, but such a blob is that aircraft, so
    # labelling it aircraft is no false detection and labelling it other no miss: neither way
    if {"visible_fraction", "bbox_x_px"} <= set(labels.columns):
        h = labels[~labels["visible"].astype(bool) & (labels["class"] == aircraft_class)
                   & (labels["visible_fraction"] > 0) & (labels["bbox_w_px"] > 0)]
        free = dets[dets["truth_class"] == ""]
        if len(h) and len(free):
            hidden = set(_in_boxes(free, h, keys, use_area, aircraft_class, match_area_factor,
                                   match_area_min_px)["det_id"].tolist())
            sel = dets["truth_class"] == ""
            dets.loc[sel, "truth_class"] = [HIDDEN if k in hidden else ""
                                            for k in dets.loc[sel, "det_id"]]
    if stabilized:
        dets[["u_px", "v_px"]] = uv
    return out, dets


def _in_boxes(free: pd.DataFrame, boxes: pd.DataFrame, keys: list, use_area: bool,
              aircraft_class: str, match_area_factor: float,
              match_area_min_px: float) -> pd.DataFrame:
    """Pairs (detection, label of the same frame) whose centroid lies inside the label's
    box + 2 px; for aircraft labels (with ``use_area``) the blob's area must also be
    compatible with the box (a blob far larger than the aircraft is not a part of it)."""
    b = free[keys + ["det_id", "u_px", "v_px"] + (["area_px"] if use_area else [])].merge(
        boxes[keys + ["class", "bbox_x_px", "bbox_y_px", "bbox_w_px", "bbox_h_px"]], on=keys)
    inside = ((b.u_px >= b.bbox_x_px - 2) & (b.u_px <= b.bbox_x_px + b.bbox_w_px + 2)
              & (b.v_px >= b.bbox_y_px - 2) & (b.v_px <= b.bbox_y_px + b.bbox_h_px + 2))
    if use_area:
        inside &= (b["class"] != aircraft_class).to_numpy() | area_compatible(
            b["area_px"], b["bbox_w_px"], b["bbox_h_px"],
            match_area_factor=match_area_factor, match_area_min_px=match_area_min_px)
    return b[inside].copy()


def label_conditions(labels: pd.DataFrame, aircraft: pd.DataFrame,
                     mask: np.ndarray | None, aircraft_class: str = "aircraft") -> pd.Series:
    """Per aircraft label, why it may be hard: "occluded" (visible_fraction < 0.999),
    "outside-mask" (centroid where the detection mask is 0), "against-trees" (its box, grown
    2 px, overlaps a tree's or ground object's box in that frame), else "clear"."""
    cond = pd.Series("clear", index=aircraft.index, dtype=object)
    if "visible_fraction" in aircraft:
        cond[aircraft["visible_fraction"].to_numpy(float) < 0.999] = "occluded"
    keys = ["frame_index"]
    if "video" in labels and "video" in aircraft and labels["video"].notna().all():
        keys = ["video", "frame_index"]
    bx = ["bbox_x_px", "bbox_y_px", "bbox_w_px", "bbox_h_px"]
    if set(bx) <= set(labels.columns):
        clutter = labels[labels["class"].isin(["tree", "ground"])
                         & labels["visible"].astype(bool)]
        a = aircraft[keys + bx].reset_index().merge(clutter[keys + bx], on=keys,
                                                    suffixes=("", "_c"))
        ov = ((a.bbox_x_px - 2 < a.bbox_x_px_c + a.bbox_w_px_c)
              & (a.bbox_x_px_c < a.bbox_x_px + a.bbox_w_px + 2)
              & (a.bbox_y_px - 2 < a.bbox_y_px_c + a.bbox_h_px_c)
              & (a.bbox_y_px_c < a.bbox_y_px + a.bbox_h_px + 2))
        hit = pd.Index(a.loc[ov, "index"].unique())
        sel = cond.index.isin(hit) & (cond == "clear").to_numpy()
        cond[sel] = "against-trees"
    if mask is not None:
        tu = "centroid_u_px" if "centroid_u_px" in aircraft else "u_px"
        tv = "centroid_v_px" if "centroid_v_px" in aircraft else "v_px"
        u = np.round(aircraft[tu].to_numpy(float))
        v = np.round(aircraft[tv].to_numpy(float))
        H, W = mask.shape
        ok = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (v >= 0) & (u < W) & (v < H)
        inside = np.zeros(len(u), bool)
        inside[ok] = mask[v[ok].astype(int), u[ok].astype(int)] > 0
        cond[~inside & (cond == "clear").to_numpy()] = "outside-mask"
    return cond


def _bin_table(m: pd.DataFrame, col: str, edges, min_size_px: float, *,
               magnitude: bool = False) -> pd.DataFrame:
    rows = []
    x = m[col].to_numpy(float) if col in m else np.full(len(m), np.nan)
    if magnitude:
        x = np.abs(x)
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (x >= lo) & (x < hi)
        sub = m[sel]
        hit = sub[sub["det_id"] >= 0]
        big = hit[hit["size_px"] >= min_size_px]
        label = f"{lo:g}-{hi:g}" if np.isfinite(hi) else f">={lo:g}"
        rows.append({"bin": label, "lo": lo, "hi": hi, "n_truth": len(sub),
                     "recall": len(hit) / len(sub) if len(sub) else np.nan,
                     "rms_px": float(np.sqrt(np.mean(hit["err_px"] ** 2))) if len(hit) else np.nan,
                     "rms_large_px": (float(np.sqrt(np.mean(big["err_px"] ** 2)))
                                      if len(big) else np.nan),
                     "median_px": float(np.median(hit["err_px"])) if len(hit) else np.nan})
    return pd.DataFrame(rows)


def evaluate_detections(out_dir: str | Path, truth_dir: str | Path, *, sites=None,
                        range_bins_m=DEFAULT_RANGE_BINS_M, contrast_bins=DEFAULT_CONTRAST_BINS,
                        min_size_px: float = 5.0, match_min_px: float = MATCH_MIN_PX,
                        match_size_factor: float = MATCH_SIZE_FACTOR,
                        match_blur_px: float = MATCH_BLUR_PX,
                        match_area_factor: float = MATCH_AREA_FACTOR,
                        match_area_min_px: float = MATCH_AREA_MIN_PX,
                        other_size_factor: float = OTHER_SIZE_FACTOR,
                        aircraft_class: str = "aircraft") -> DetectionEvaluation:
    """Compare ``OUT/detect`` with ``DIR/truth/<site>/labels.parquet`` (see module doc).

    Parameters
    ----------
    out_dir : the run folder OUT (after ``skyfix detect``)
    truth_dir : the simulator's ``DIR/truth`` (or ``DIR``, as the other evaluations take)
    sites : site names (default: every site with both detections and labels)
    range_bins_m, contrast_bins : bin edges
    min_size_px : centroid RMS over aircraft at least this large (truth size_px)
    match_* : the match rule (see the module doc and :func:`match_detections`)
    """
    from skyfix.detect.survey_run import read_detections

    out_dir, truth_dir = Path(out_dir), Path(truth_dir)
    if (truth_dir / "truth").is_dir() and not any(truth_dir.glob("*/labels.parquet")):
        truth_dir = truth_dir / "truth"   # the simulator's DIR, as evaluate identify takes
    if not truth_dir.is_dir():
        raise DataError(truth_dir, "not a truth folder (expected DIR/truth from skyfix simulate)")
    if sites is None:
        sites = sorted(p.parent.name for p in truth_dir.glob("*/labels.parquet")
                       if (out_dir / "detect" / p.parent.name).is_dir())
        if not sites:
            raise DataError(out_dir, f"no site has both detections here and labels in {truth_dir}")
    import cv2

    from skyfix.detect.survey_run import MASK_NAME

    all_m, all_d, incomplete = [], [], []
    for site in sites:
        site_dir = out_dir / "detect" / site
        for pq_path in sorted(site_dir.glob("*.parquet")):
            done = pq_path.with_suffix(".done.json")
            if not done.is_file():
                incomplete.append(f"{site}/{pq_path.name} (no .done.json: still running or "
                                  "interrupted)")
                continue
            st = json.loads(done.read_text())
            if not st.get("complete", False):
                incomplete.append(f"{site}/{pq_path.name} ({st.get('error')})")
        mask_path = site_dir / MASK_NAME
        mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE) if mask_path.is_file() else None
        lp = truth_dir / site / "labels.parquet"
        if not lp.is_file():
            raise DataError(lp, "missing (truth labels of this site)")
        labels = pd.read_parquet(lp)
        need = {"frame_index", "class", "u_px", "v_px", "size_px", "visible", "range_m"}
        missing = need - set(labels.columns)
        if missing:
            raise DataError(lp, f"missing columns {sorted(missing)}")
        dets = read_detections(out_dir, site, columns=[
            "video", "frame_index", "det_id", "u_px", "v_px", "area_px", "contrast",
            "shake_du_px", "shake_dv_px"])
        m, d = match_detections(dets, labels, match_min_px=match_min_px,
                                match_size_factor=match_size_factor,
                                match_blur_px=match_blur_px,
                                match_area_factor=match_area_factor,
                                match_area_min_px=match_area_min_px,
                                other_size_factor=other_size_factor,
                                aircraft_class=aircraft_class)
        m["site"] = site
        d["site"] = site
        air_m = m["class"] == aircraft_class
        m["condition"] = ""
        m.loc[air_m, "condition"] = label_conditions(labels, m[air_m], mask, aircraft_class)
        all_m.append(m)
        all_d.append(d)
    m = pd.concat(all_m, ignore_index=True)
    d = pd.concat(all_d, ignore_index=True)
    air = m[m["class"] == aircraft_class].reset_index(drop=True)
    hit = air[air["det_id"] >= 0]
    big = hit[hit["size_px"] >= min_size_px]
    n_tp = int((d["truth_class"] == aircraft_class).sum())
    n_fp = int(((d["truth_class"] == "") | (d["truth_class"] == "aircraft-part")).sum())
    n_hidden = int((d["truth_class"] == HIDDEN).sum())
    overall = {
        "sites": list(sites), "n_truth": len(air), "n_matched": len(hit),
        "recall": len(hit) / len(air) if len(air) else float("nan"),
        "precision": n_tp / (n_tp + n_fp) if n_tp + n_fp else float("nan"),
        "n_detections": len(d), "n_false": n_fp,
        "n_parts": int((d["truth_class"] == "aircraft-part").sum()),
        "n_hidden": n_hidden,
        "n_other": int((~d["truth_class"].isin(["", aircraft_class, "aircraft-part", HIDDEN])
                        ).sum()),
        "min_size_px": min_size_px, "n_centroid": len(big),
        "centroid_rms_px": (float(np.sqrt(np.mean(big["err_px"] ** 2))) if len(big)
                            else float("nan")),
        "centroid_median_px": float(np.median(big["err_px"])) if len(big) else float("nan"),
    }
    clear = air[air["condition"] == "clear"]
    overall["clear"] = {"n_truth": len(clear), "n_matched": int((clear["det_id"] >= 0).sum()),
                        "recall": (float((clear["det_id"] >= 0).mean()) if len(clear)
                                   else float("nan"))}
    overall["incomplete"] = incomplete
    by_contrast = _bin_table(air, "contrast", contrast_bins, min_size_px, magnitude=True)
    return DetectionEvaluation(overall, _bin_table(air, "range_m", range_bins_m, min_size_px),
                               by_contrast, air,
                               _bin_table(clear, "range_m", range_bins_m, min_size_px),
                               incomplete)
