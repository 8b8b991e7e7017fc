"""Measuring identification: the paper's Table 3 confusion matrix and tracking metrics."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["confusion_table", "format_table3", "evaluate_crops", "track_metrics",
           "evaluate_identify"]


def confusion_table(y_true, y_pred) -> dict:
    """Binary confusion matrix aircraft / other, with the paper's Table 3 figures.

    Parameters
    ----------
    y_true, y_pred : booleans (True = aircraft) or strings ``aircraft`` / anything else

    Returns
    -------
    dict with tp, fn, fp, tn (aircraft is positive), n_aircraft, n_other, n_pred_aircraft,
    n_pred_other, recall_aircraft, recall_other, precision_aircraft, precision_other,
    accuracy (fractions 0-1; NaN where undefined).
    """
    def as_bool(a):
        a = np.asarray(a)
        if a.dtype.kind in "OUS":
            return a == "aircraft"
        return a.astype(bool)

    t, p = as_bool(y_true), as_bool(y_pred)
    if t.shape != p.shape:
        raise ValueError(f"y_true and y_pred must have the same shape, got {t.shape} and {p.shape}")
    tp = int(np.sum(t & p))
    fn = int(np.sum(t & ~p))
    fp = int(np.sum(~t & p))
    tn = int(np.sum(~t & ~p))
    div = lambda a, b: a / b if b else float("nan")  # noqa: E731
    return {"tp": tp, "fn": fn, "fp": fp, "tn": tn,
            "n_aircraft": tp + fn, "n_other": fp + tn,
            "n_pred_aircraft": tp + fp, "n_pred_other": fn + tn,
            "recall_aircraft": div(tp, tp + fn), "recall_other": div(tn, tn + fp),
            "precision_aircraft": div(tp, tp + fp), "precision_other": div(tn, tn + fn),
            "accuracy": div(tp + tn, tp + fn + fp + tn)}


def format_table3(c: dict) -> str:
    """The confusion matrix laid out as the paper's Table 3 (rows: true class)."""
    pct = lambda x: "   -" if x != x else f"{100 * x:5.1f}"  # noqa: E731
    lines = [
        f"{'':14s}{'Aircraft':>10s}{'Non-aircraft':>14s}{'N':>8s}{'Recall [%]':>12s}",
        f"{'Aircraft':14s}{c['tp']:>10d}{c['fn']:>14d}{c['n_aircraft']:>8d}"
        f"{pct(c['recall_aircraft']):>12s}",
        f"{'Non-aircraft':14s}{c['fp']:>10d}{c['tn']:>14d}{c['n_other']:>8d}"
        f"{pct(c['recall_other']):>12s}",
        f"{'N':14s}{c['n_pred_aircraft']:>10d}{c['n_pred_other']:>14d}"
        f"{c['n_aircraft'] + c['n_other']:>8d}",
        f"{'Precision [%]':14s}{pct(c['precision_aircraft']):>10s}"
        f"{pct(c['precision_other']):>14s}{'Total':>8s}{pct(c['accuracy']):>12s}",
    ]
    return "\n".join(lines)


def evaluate_crops(crops_dir: str | Path, model: str | Path | None = None, *,
                   threshold: float | None = None, threads: int = 1) -> dict:
    """Classify CROPS_DIR/aircraft and CROPS_DIR/other with a model; Table 3 figures.

    Adds ``threshold``, ``model`` and ``crops_per_s`` (inference only) to the table.
    """
    import time

    import cv2

    from skyfix.errors import DataError
    from skyfix.identify.classify import Classifier, preprocess_crops
    from skyfix.identify.train import IMAGE_SUFFIXES

    root = Path(crops_dir)
    clf = Classifier(model, threads=threads)
    imgs, y = [], []
    for label, cls in ((True, "aircraft"), (False, "other")):
        d = root / cls
        if not d.is_dir():
            raise DataError(root, f"has no '{cls}/' subfolder (expected {root}/aircraft/*.png "
                            f"and {root}/other/*.png)")
        fs = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        for f in fs:
            img = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if img is None:
                raise DataError(f, "not a readable image")
            imgs.append(img)
            y.append(label)
    if not imgs:
        raise DataError(root, "no crops found in aircraft/ and other/")
    x, valid = preprocess_crops(imgs, clf.input_size)
    t0 = time.perf_counter()
    p = clf.predict_proba_array(x)
    dt = time.perf_counter() - t0
    th = clf.threshold if threshold is None else threshold
    table = confusion_table(np.asarray(y), p >= th)
    table.update(threshold=float(th), model=str(clf.path), crops_per_s=len(x) / max(dt, 1e-9))
    return table


def track_metrics(object_id, track_id, t_unix_s) -> dict:
    """Tracking quality against truth.

    Parameters
    ----------
    object_id : true object per detection (-1 for clutter)
    track_id : tracker output per detection (-1 for none)
    t_unix_s : detection times

    Returns
    -------
    dict: n_objects, n_tracks, id_switches (changes of track_id along each true object's
    detections in time, ignoring -1), fragments (tracks per object beyond the first),
    impure_detections (detections in a track that are not of its majority object),
    coverage (fraction of objects' detections in a track whose majority object they are).
    """
    o = np.asarray(object_id)
    k = np.asarray(track_id)
    t = np.asarray(t_unix_s, float)
    order = np.argsort(t, kind="stable")
    o, k = o[order], k[order]
    switches = 0
    fragments = 0
    objs = [x for x in np.unique(o) if x >= 0]
    for ob in objs:
        ks = k[(o == ob) & (k >= 0)]
        if len(ks):
            switches += int(np.sum(ks[1:] != ks[:-1]))
            fragments += len(np.unique(ks)) - 1
    impure = 0
    covered = 0
    tracks = [x for x in np.unique(k) if x >= 0]
    for tk in tracks:
        members = o[k == tk]
        vals, counts = np.unique(members, return_counts=True)
        j = int(np.argmax(counts))
        impure += int(len(members) - counts[j])
        if vals[j] >= 0:
            covered += int(counts[j])
    n_true = int(np.sum(o >= 0))
    return {"n_objects": len(objs), "n_tracks": len(tracks), "id_switches": switches,
            "fragments": fragments, "impure_detections": impure,
            "coverage": covered / n_true if n_true else float("nan")}


def evaluate_identify(out_dir: str | Path, truth_dir: str | Path, *, sites=None) -> dict:
    """Compare ``OUT/identify/<site>.parquet`` with simulator truth (``DIR/truth``).

    Detections are matched to visible truth objects with
    :func:`skyfix.detect.evaluate.match_detections`; unmatched detections count as "other";
    second, partial detections inside an aircraft's box ("aircraft-part") and blobs of a mostly
    hidden aircraft ("aircraft-hidden": under 20 % of it unhidden, so not required for recall)
    count neither way (reported as n_parts, parts_labelled_aircraft, n_hidden,
    hidden_labelled_aircraft).

    Returns
    -------
    dict with ``detections`` (confusion table at detection level, aircraft positive),
    ``tracks``: n_aircraft_passes (aircraft objects with matched detections, per site),
    passes_found (an aircraft-class track whose majority object is that aircraft),
    false_aircraft_tracks (aircraft-class tracks whose majority is not an aircraft),
    n_tracks, and ``per_site`` with the same per site.
    """
    import pandas as pd

    from skyfix.detect.evaluate import HIDDEN, match_detections

    out_dir, truth_dir = Path(out_dir), Path(truth_dir)
    if (truth_dir / "truth").is_dir():
        truth_dir = truth_dir / "truth"
    idir = out_dir / "identify"
    if sites is None:
        sites = sorted(p.stem for p in idir.glob("*.parquet"))
    per_site = {}
    all_t, all_p = [], []
    tot = {"n_aircraft_passes": 0, "passes_found": 0, "false_aircraft_tracks": 0,
           "n_tracks": 0, "n_aircraft_tracks": 0}
    for site in sites:
        dets = pd.read_parquet(idir / f"{site}.parquet")
        labels = pd.read_parquet(truth_dir / site / "labels.parquet")
        lab, dets = match_detections(dets, labels)
        obj = dict(zip(lab.loc[lab.det_id >= 0, "det_id"], lab.loc[lab.det_id >= 0, "object_id"]))
        dets["object_id"] = dets["det_id"].map(obj).fillna(-1).astype(np.int64)
        # second, partial detections of an aircraft (inside its box) count neither way
        parts = (dets["truth_class"] == "aircraft-part").to_numpy()
        # so do blobs of a mostly hidden aircraft (sinking behind the treeline)
        hidden = (dets["truth_class"] == HIDDEN).to_numpy()
        truth_air = (dets["truth_class"] == "aircraft").to_numpy()
        pred_air = (dets["class"] == "aircraft").to_numpy()
        keep = ~(parts | hidden)
        all_t.append(truth_air[keep])
        all_p.append(pred_air[keep])
        found, false_tracks, n_air_tracks = set(), 0, 0
        tracks = dets[dets.track_id >= 0].groupby("track_id")
        for _, g in tracks:
            major = g["object_id"].mode().iloc[0]
            is_air = bool((g["class"] == "aircraft").all())
            major_is_air = bool((g.loc[g.object_id == major, "truth_class"] == "aircraft").any())
            if is_air:
                n_air_tracks += 1
                if major_is_air:
                    found.add(int(major))
                else:
                    false_tracks += 1
        passes = set(dets.loc[truth_air, "object_id"].astype(int))
        s = {"detections": confusion_table(truth_air[keep], pred_air[keep]),
             "n_parts": int(parts.sum()), "parts_labelled_aircraft": int((parts & pred_air).sum()),
             "n_hidden": int(hidden.sum()),
             "hidden_labelled_aircraft": int((hidden & pred_air).sum()),
             "n_aircraft_passes": len(passes), "passes_found": len(found & passes),
             "false_aircraft_tracks": false_tracks, "n_tracks": int(tracks.ngroups),
             "n_aircraft_tracks": n_air_tracks}
        per_site[site] = s
        for k in tot:
            tot[k] += s[k]
    res = {"detections": confusion_table(np.concatenate(all_t) if all_t else np.zeros(0, bool),
                                         np.concatenate(all_p) if all_p else np.zeros(0, bool)),
           "tracks": tot, "per_site": per_site}
    return res
