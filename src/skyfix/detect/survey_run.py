"""Detection over a whole survey: parallel, resumable, progress bar; reading the results.

Writes, per site, ``OUT/detect/<site>/<video_stem>.parquet`` and then (last)
``<video_stem>.done.json``; a video whose done.json matches the video, its frames.csv and the
config is not redone. Videos run on a local process pool (``workers``) or on a Dask
distributed cluster (``dask_address``, e.g. ``tcp://host:8786``; the workers must see the
survey and OUT paths).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import queue
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from skyfix.camera import Camera
from skyfix.detect.config import DetectConfig
from skyfix.detect.lens_circle import (LensCircle, find_lens_circle, read_lens_circle_json,
                                       write_lens_circle_json)
from skyfix.detect.video_detect import (DET_ID_STRIDE, DETECTION_SCHEMA, VideoStatus,
                                        iter_video_detections)
from skyfix.errors import DataError, SkyfixError
from skyfix.survey import Survey, VideoSegment

log = logging.getLogger(__name__)

__all__ = ["detect_survey", "describe_failure", "read_detections", "parquet_complete", "site_camera",
           "DetectSurveyResult"]

LENS_FRAMES = 30
FORMAT_VERSION = 1


@dataclass(frozen=True)
class _Task:
    segment: VideoSegment
    camera: Camera
    site: str
    config: DetectConfig
    ordinal: int
    circle: LensCircle | None
    site_dir: Path
    fingerprint: str
    write_csv: bool


class DetectSurveyResult(dict):
    """``{site: [parquet paths]}``, plus ``.statuses`` (list of done.json dicts) and
    ``.failed`` (statuses of incomplete videos and site errors)."""

    statuses: list
    failed: list


def describe_failure(f: dict) -> str:
    """``SITE/VIDEO: error`` (or ``site SITE: error``) for one entry of ``.failed``."""
    where = f"{f['site']}/{f['video']}" if f.get("video") else f"site {f['site']}"
    return f"{where}: {f.get('error', 'incomplete')}"


def _fingerprint(segment: VideoSegment, config: DetectConfig, camera: Camera,
                 circle: LensCircle | None) -> str:
    h = hashlib.sha256()
    for p in (segment.video, segment.frames_csv):
        st = p.stat()
        h.update(f"{p.name}:{st.st_size}:{st.st_mtime_ns};".encode())
    h.update(json.dumps(config.to_dict(), sort_keys=True).encode())
    h.update(json.dumps(camera.to_dict(), sort_keys=True, default=float).encode())
    h.update(json.dumps(circle.to_dict() if circle else None, sort_keys=True).encode())
    h.update(str(FORMAT_VERSION).encode())
    return h.hexdigest()[:16]


def _done_path(site_dir: Path, segment: VideoSegment) -> Path:
    return site_dir / f"{segment.video.stem}.done.json"


def _parquet_path(site_dir: Path, segment: VideoSegment) -> Path:
    return site_dir / f"{segment.video.stem}.parquet"


def _is_done(task: _Task) -> dict | None:
    done = _done_path(task.site_dir, task.segment)
    pq_path = _parquet_path(task.site_dir, task.segment)
    if not (done.is_file() and pq_path.is_file()):
        return None
    try:
        d = json.loads(done.read_text())
    except ValueError:
        return None
    return d if d.get("fingerprint") == task.fingerprint else None


def _run_task(task: _Task, progress_queue=None) -> dict:
    """Detect one video into its Parquet (+ CSV) and done.json; returns the done.json dict.

    Runs in a worker process (local pool or Dask). Never raises for bad data: the error is
    in the returned status, the rows found so far are kept, the file is marked incomplete.
    """
    import cv2

    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    seg = task.segment
    status = VideoStatus(seg.video.name)
    out = _parquet_path(task.site_dir, seg)
    tmp = out.with_name(out.name + ".tmp")
    csv_tmp = out.with_suffix(".csv.tmp")
    meta = {b"skyfix:site": task.site.encode(),
            b"skyfix:video": seg.video.name.encode()}
    schema = DETECTION_SCHEMA.with_metadata(meta)
    progress = (lambda n: progress_queue.put(n)) if progress_queue is not None else None
    writer = pq.ParquetWriter(tmp, schema, compression="zstd")
    csv_fh = csv_tmp.open("w", encoding="utf-8") if task.write_csv else None
    header = True
    try:
        for table in iter_video_detections(seg, task.camera, task.site, task.config,
                                           status=status, circle=task.circle,
                                           video_ordinal=task.ordinal, progress=progress):
            writer.write_table(table.replace_schema_metadata(meta))
            if csv_fh is not None:
                table.drop_columns(["crop_png"]).to_pandas().to_csv(csv_fh, header=header,
                                                                   index=False)
                header = False
    except SkyfixError as exc:  # e.g. too many detections
        status.error = str(exc)
        status.complete = False
    writer.add_key_value_metadata({"skyfix:complete": "true" if status.complete else "false"})
    writer.close()
    tmp.replace(out)
    if csv_fh is not None:
        if header:
            pd.DataFrame(columns=[f.name for f in DETECTION_SCHEMA if f.name != "crop_png"]
                         ).to_csv(csv_fh, index=False)
        csv_fh.close()
        csv_tmp.replace(out.with_suffix(".csv"))
    d = status.to_dict()
    d.update({"site": task.site, "parquet": out.name, "video_ordinal": task.ordinal,
              "fingerprint": task.fingerprint, "seconds": round(time.perf_counter() - t0, 3),
              "lens_circle": task.circle.to_dict() if task.circle else None,
              "center_px": [task.camera.lens.cx_px, task.camera.lens.cy_px]})
    done = _done_path(task.site_dir, seg)
    done_tmp = done.with_name(done.name + ".tmp")
    done_tmp.write_text(json.dumps(d, indent=2) + "\n")
    done_tmp.replace(done)
    return d


def _first_frames(segment: VideoSegment, n: int) -> list:
    from skyfix.video import VideoReader

    frames = []
    with VideoReader(segment.video) as r:
        for f in r:
            frames.append(f.gray.copy())
            if len(frames) >= n:
                break
    if not frames:
        raise DataError(segment.video, "no decodable frame to find the lens circle in")
    return frames


def site_camera(site, site_dir: Path) -> tuple[Camera, LensCircle | None]:
    """The site's camera; without center_px, the lens circle found (or read from
    ``site_dir/lens_circle.json``) and the camera centred on it."""
    if site.camera is not None:
        return site.camera, None
    path = site_dir / "lens_circle.json"
    if path.is_file():
        circle = read_lens_circle_json(path)
    else:
        first = site.videos[0]
        circle = find_lens_circle(_first_frames(first, LENS_FRAMES), source=first.video)
        write_lens_circle_json(path, circle, video=first.video.name, frames=LENS_FRAMES)
        log.info("%s: lens circle (%.2f, %.2f) r=%.2f px, residual %.3f px (%s)", site.name,
                 circle.cx_px, circle.cy_px, circle.radius_px, circle.residual_px, circle.method)
    return site.camera_with_center((circle.cx_px, circle.cy_px)), circle


MASK_NAME = "mask.png"


def _write_mask(site_dir: Path, camera: Camera, config: DetectConfig, site: str,
                circle: LensCircle | None) -> None:
    """``site_dir/mask.png``: the detection mask (255 where detections are allowed: lens
    circle, elevation, polygons), for the user to check and for ``skyfix evaluate detect``."""
    import cv2

    from skyfix.detect.video_detect import build_mask

    tmp = site_dir / (MASK_NAME + ".tmp.png")
    cv2.imwrite(str(tmp), build_mask(camera, config, site, circle))
    os.replace(tmp, site_dir / MASK_NAME)


def survey_detect_config(survey: Survey) -> DetectConfig:
    """The survey's ``[detect]`` table (the keys of a detect.toml) as a :class:`DetectConfig`,
    or the defaults when it has none; errors name survey.toml and the key."""
    from skyfix.errors import ConfigError

    d = (getattr(survey, "extra", {}) or {}).get("detect")
    if d is None:
        return DetectConfig()
    if not isinstance(d, dict):
        raise ConfigError(survey.path, "detect", "a table of detection settings "
                          "([detect] with the keys of a detect.toml)", d)
    return DetectConfig.from_dict(d, survey.path)


def detect_survey(survey: Survey | str | Path, out_dir: str | Path, *, sites=None,
                  config: DetectConfig | None = None, workers: int | None = None,
                  dask_address: str | None = None, progress: bool = True,
                  write_csv: bool = False) -> DetectSurveyResult:
    """Detect moving objects in every video of a survey (parallel, resumable).

    Parameters
    ----------
    survey : a loaded :class:`~skyfix.survey.Survey` or the path of its survey.toml
    out_dir : the run folder OUT; writes OUT/detect/<site>/...
    sites : site names to run (default all)
    config : :class:`DetectConfig` (None: the survey's ``[detect]`` table, else the defaults)
    workers : local processes (default: CPU count, at most the number of videos; 1 runs
        in this process)
    dask_address : run on a Dask distributed scheduler instead (``tcp://host:port``)
    progress : show a tqdm progress bar (frames)
    write_csv : also write <video_stem>.csv (without crops)

    Returns
    -------
    DetectSurveyResult : ``{site: [parquet paths]}``; ``.failed`` lists incomplete videos
        (the error names file and frame) and sites whose lens circle was not found.
    """
    from skyfix.survey import load_survey

    if not isinstance(survey, Survey):
        survey = load_survey(survey)
    if config is None:
        config = survey_detect_config(survey)
    out_dir = Path(out_dir)
    names = [s.name for s in survey.sites] if sites is None else list(sites)
    for n in names:
        survey.site(n)  # ConfigError for unknown names
    result = DetectSurveyResult()
    result.statuses, result.failed = [], []
    tasks, done_already = [], []
    for name in names:
        site = survey.site(name)
        site_dir = out_dir / "detect" / name
        site_dir.mkdir(parents=True, exist_ok=True)
        result[name] = []
        try:
            camera, circle = site_camera(site, site_dir)
        except SkyfixError as exc:
            log.error("site %s: %s", name, exc)
            result.failed.append({"site": name, "video": None, "error": str(exc)})
            continue
        _write_mask(site_dir, camera, config, name, circle)
        for k, seg in enumerate(site.videos):
            task = _Task(seg, camera, name, config, k, circle, site_dir,
                         _fingerprint(seg, config, camera, circle), write_csv)
            result[name].append(_parquet_path(site_dir, seg))
            d = _is_done(task)
            if d is not None:
                done_already.append(d)
            else:
                tasks.append(task)
    statuses = list(done_already)
    if tasks:
        total = sum(len(t.segment.timestamps()) for t in tasks)
        bar = _bar(total, progress)
        try:
            if dask_address:
                statuses += _run_dask(tasks, dask_address, bar)
            else:
                n = workers or os.cpu_count() or 1
                n = max(1, min(n, len(tasks)))
                statuses += _run_local(tasks, n, bar)
        finally:
            bar.close()
    result.statuses = statuses
    result.failed += [s for s in statuses if not s.get("complete")]
    for s in result.failed:
        if s.get("video"):
            log.error("%s/%s: %s", s["site"], s["video"], s.get("error"))
    for s in statuses:
        if s.get("decode_errors"):
            log.warning("%s/%s: %d frame(s) failed to decode", s["site"], s["video"],
                        len(s["decode_errors"]))
        if s.get("skipped_frames"):
            log.warning("%s/%s: %d frame(s) skipped (more than max_blobs_per_frame changed "
                        "regions at every threshold tried)", s["site"], s["video"],
                        s["skipped_frames"])
    return result


class _NoBar:
    def update(self, n):
        pass

    def close(self):
        pass


def _bar(total: int, enabled: bool):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, unit="frame", desc="detect", smoothing=0.1)


def _run_local(tasks: list[_Task], n_workers: int, bar) -> list[dict]:
    if n_workers == 1:
        return [_run_task(t, _Direct(bar)) for t in tasks]
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager:
        q = manager.Queue()
        with ProcessPoolExecutor(n_workers, mp_context=ctx) as pool:
            futures = {pool.submit(_run_task, t, q) for t in tasks}
            out = []
            pending = futures
            while pending:
                finished, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                _drain(q, bar)
                for f in finished:
                    out.append(f.result())
            _drain(q, bar)
    return out


class _Direct:
    """A queue-like object that updates the bar directly (in-process runs)."""

    def __init__(self, bar):
        self.bar = bar

    def put(self, n):
        self.bar.update(n)


def _drain(q, bar) -> None:
    while True:
        try:
            bar.update(q.get_nowait())
        except queue.Empty:
            return
        except (EOFError, OSError):  # manager gone
            return


def _run_dask(tasks: list[_Task], address: str, bar) -> list[dict]:
    try:
        from distributed import Client, as_completed
    except ImportError:  # pragma: no cover - the dist extra
        raise SkyfixError("--dask needs the 'dist' extra (pip install skyfix[dist])") from None
    try:
        client = Client(address, timeout=10)
    except (OSError, TimeoutError) as exc:
        raise SkyfixError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
    try:
        futures = client.map(_run_task, tasks, pure=False)
        out = []
        for fut in as_completed(futures):
            d = fut.result()
            bar.update(d.get("frames_decoded", 0) + len(d.get("decode_errors", [])))
            out.append(d)
        return out
    finally:
        client.close()


def parquet_complete(pf: "pq.ParquetFile | str | Path") -> bool:
    """The file-level ``skyfix:complete`` flag of a detection Parquet file."""
    if not isinstance(pf, pq.ParquetFile):
        pf = pq.ParquetFile(pf)
    kv = pf.metadata.metadata or {}
    return kv.get(b"skyfix:complete") == b"true"


# columns added after the first tables were written: (name, value of an older table)
OPTIONAL_COLUMNS = {"occluded_frac": 0.0, "shake_du_px": 0.0, "shake_dv_px": 0.0}


def _with_optional_columns(pf: pq.ParquetFile, columns: list[str] | None) -> pa.Table:
    """Read ``columns`` (all: None) of ``pf``; a column of ``OPTIONAL_COLUMNS`` that an older
    table lacks is added with its default value, at its place in the schema."""
    have = set(pf.schema_arrow.names)
    want = [f.name for f in DETECTION_SCHEMA] if columns is None else list(columns)
    missing = [c for c in want if c not in have and c in OPTIONAL_COLUMNS]
    if not missing:
        return pf.read(columns=columns).replace_schema_metadata(None)
    t = pf.read(columns=[c for c in want if c not in missing]).replace_schema_metadata(None)
    for c in missing:
        field = DETECTION_SCHEMA.field(c)
        col = pa.array(np.full(t.num_rows, OPTIONAL_COLUMNS[c]), field.type)
        t = t.add_column(min(want.index(c), t.num_columns), field, col)
    if columns is None and t.schema.names == DETECTION_SCHEMA.names:
        t = t.cast(DETECTION_SCHEMA)
    return t


def read_detections(out_dir: str | Path, site: str, columns: list[str] | None = None,
                    *, require_complete: bool = False) -> pd.DataFrame:
    """All detections of a site (every ``OUT/detect/<site>/*.parquet``), det_id unique.

    Parameters
    ----------
    columns : columns to read (e.g. without ``crop_png``); default all
    require_complete : raise DataError when a video's file is marked incomplete

    Incomplete files (truncated videos) are read with a warning; the returned frame has
    ``attrs["incomplete_videos"]``.
    """
    site_dir = Path(out_dir) / "detect" / site
    files = sorted(site_dir.glob("*.parquet"))
    if not site_dir.is_dir():
        raise DataError(site_dir, "no detections for this site (run 'skyfix detect' first)")
    tables, incomplete = [], []
    for f in files:
        try:
            pf = pq.ParquetFile(f)
        except (pa.ArrowInvalid, OSError) as exc:
            raise DataError(f, f"not a readable Parquet file: {exc}") from None
        if not parquet_complete(pf):
            if require_complete:
                raise DataError(f, "marked incomplete (skyfix:complete=false): the video was "
                                "truncated or failed; see its .done.json")
            incomplete.append(f.name)
            log.warning("%s: incomplete detections (see its .done.json)", f)
        tables.append(_with_optional_columns(pf, columns))
    if tables:
        df = pa.concat_tables(tables).to_pandas()
    else:
        schema = DETECTION_SCHEMA if columns is None else pa.schema(
            [DETECTION_SCHEMA.field(c) for c in columns])
        df = schema.empty_table().to_pandas()
    if "det_id" in df and df["det_id"].duplicated().any():
        dup = df.loc[df["det_id"].duplicated(), "det_id"].iloc[0]
        raise DataError(site_dir, f"det_id {dup} appears twice (videos from different runs "
                        f"mixed in one folder?); det_id = ordinal * {DET_ID_STRIDE} + n")
    df.attrs["incomplete_videos"] = incomplete
    return df
