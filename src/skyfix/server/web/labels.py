"""Crop labels: one SQLite row per crop (unique key, revision, the PNG) and the PNG file in
``CROPS_DIR/aircraft/`` or ``CROPS_DIR/other/``, the layout ``skyfix train CROPS_DIR`` reads.

::

    DATA/labels/labels.sqlite          (run, crop_id) -> label, rev, user, time, PNG bytes
    DATA/labels/aircraft/RUN__CROP.png labelled aircraft
    DATA/labels/other/RUN__CROP.png    labelled other (bird, insect, cloud, ...)

Several people may label at once: every change of a crop happens under one lock (a thread
lock and ``flock`` on ``DATA/labels/.lock``, so several server processes agree), the row is
committed first, then the file is written to its class folder atomically (temporary name,
fsync, rename) and removed from the other folder. The last write wins per crop and no write
is lost; ``if_rev`` makes a change conditional (the page's undo), answering a conflict when
someone else changed the crop in between. After a crash the files are made to match the rows
when the store is opened (the PNG bytes are in the row).
"""

from __future__ import annotations

import fcntl
import sqlite3
import threading
import time
from contextlib import contextmanager
from pathlib import Path

from skyfix.fsutil import atomic_write_bytes, fsync_dir

__all__ = ["LABELS", "LabelStore", "LabelConflict"]

LABELS = ("aircraft", "other")


class LabelConflict(Exception):
    """A conditional change found another revision (answered 409)."""

    def __init__(self, detail: str, current: dict | None):
        super().__init__(detail)
        self.detail = detail
        self.current = current


class LabelStore:
    """Labels of crops under ``root`` (default ``DATA/labels``)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        for lab in LABELS:
            (self.root / lab).mkdir(parents=True, exist_ok=True)
        self._tlock = threading.Lock()
        self._lockfile = self.root / ".lock"
        self._conn = sqlite3.connect(str(self.root / "labels.sqlite"), check_same_thread=False,
                                     timeout=30)
        self._conn.execute("PRAGMA journal_mode=WAL")
        self._conn.execute("PRAGMA synchronous=FULL")
        self._conn.execute(
            "CREATE TABLE IF NOT EXISTS labels (run TEXT NOT NULL, crop_id TEXT NOT NULL, "
            "label TEXT NOT NULL, rev INTEGER NOT NULL, user TEXT, t_unix_s REAL NOT NULL, "
            "png BLOB NOT NULL, PRIMARY KEY (run, crop_id))")
        self._conn.commit()
        self.reconcile()

    def close(self) -> None:
        with self._tlock:
            self._conn.close()

    @contextmanager
    def _locked(self):
        with self._tlock:
            with open(self._lockfile, "a+b") as fh:
                fcntl.flock(fh, fcntl.LOCK_EX)
                try:
                    yield
                finally:
                    fcntl.flock(fh, fcntl.LOCK_UN)

    @staticmethod
    def file_name(run: str, crop_id: str) -> str:
        return f"{run}__{crop_id}.png"

    def path(self, label: str, run: str, crop_id: str) -> Path:
        return self.root / label / self.file_name(run, crop_id)

    def _row(self, run: str, crop_id: str) -> dict | None:
        r = self._conn.execute("SELECT label, rev, user, t_unix_s FROM labels WHERE run = ? AND "
                               "crop_id = ?", (run, crop_id)).fetchone()
        return None if r is None else {"crop_id": crop_id, "label": r[0], "rev": r[1],
                                       "user": r[2], "t_unix_s": r[3]}

    def _materialize(self, run: str, crop_id: str, label: str | None, png: bytes | None):
        for lab in LABELS:
            p = self.path(lab, run, crop_id)
            if lab == label:
                atomic_write_bytes(p, png)
            elif p.exists():
                p.unlink()
                fsync_dir(p.parent)

    def get(self, run: str, crop_id: str) -> dict | None:
        with self._tlock:
            return self._row(run, crop_id)

    def set(self, run: str, crop_id: str, label: str, png: bytes, user: str | None,
            if_rev: int | None = None) -> dict:
        """Label a crop; returns the row. ``if_rev``: only if the current revision is that
        (0: only if unlabelled), else :class:`LabelConflict`."""
        if label not in LABELS:
            raise ValueError(f"label: expected one of {LABELS}, got {label!r}")
        with self._locked():
            cur = self._row(run, crop_id)
            rev = 0 if cur is None else cur["rev"]
            if if_rev is not None and if_rev != rev:
                raise LabelConflict(f"crop {crop_id} was changed meanwhile (revision {rev}, "
                                    f"by {cur and cur['user']}); reload", cur)
            now = time.time()
            self._conn.execute(
                "INSERT INTO labels (run, crop_id, label, rev, user, t_unix_s, png) VALUES "
                "(?, ?, ?, ?, ?, ?, ?) ON CONFLICT (run, crop_id) DO UPDATE SET "
                "label = excluded.label, rev = excluded.rev, user = excluded.user, "
                "t_unix_s = excluded.t_unix_s, png = excluded.png",
                (run, crop_id, label, rev + 1, user, now, png))
            self._conn.commit()
            self._materialize(run, crop_id, label, png)
            return {"crop_id": crop_id, "label": label, "rev": rev + 1, "user": user,
                    "t_unix_s": now, "previous": None if cur is None else cur["label"],
                    "file": f"{label}/{self.file_name(run, crop_id)}"}

    def delete(self, run: str, crop_id: str, if_rev: int | None = None) -> dict | None:
        """Remove a crop's label (the page's undo of a first label); returns the old row."""
        with self._locked():
            cur = self._row(run, crop_id)
            if cur is None:
                if if_rev not in (None, 0):
                    raise LabelConflict(f"crop {crop_id} is not labelled any more", None)
                return None
            if if_rev is not None and if_rev != cur["rev"]:
                raise LabelConflict(f"crop {crop_id} was changed meanwhile (revision "
                                    f"{cur['rev']}, by {cur['user']}); reload", cur)
            self._conn.execute("DELETE FROM labels WHERE run = ? AND crop_id = ?",
                               (run, crop_id))
            self._conn.commit()
            self._materialize(run, crop_id, None, None)
            return cur

    def labels(self, run: str) -> dict[str, dict]:
        with self._tlock:
            rows = self._conn.execute("SELECT crop_id, label, rev, user, t_unix_s FROM labels "
                                      "WHERE run = ?", (run,)).fetchall()
        return {r[0]: {"crop_id": r[0], "label": r[1], "rev": r[2], "user": r[3],
                       "t_unix_s": r[4]} for r in rows}

    def counts(self, run: str) -> dict[str, int]:
        with self._tlock:
            rows = self._conn.execute("SELECT label, COUNT(*) FROM labels WHERE run = ? "
                                      "GROUP BY label", (run,)).fetchall()
        d = {lab: 0 for lab in LABELS}
        d.update({r[0]: int(r[1]) for r in rows})
        return d

    def reconcile(self) -> int:
        """Make the class folders match the rows (after a crash); returns files fixed."""
        fixed = 0
        with self._locked():
            rows = self._conn.execute("SELECT run, crop_id, label FROM labels").fetchall()
            for run, crop_id, label in rows:
                ok = self.path(label, run, crop_id).is_file() and not any(
                    self.path(o, run, crop_id).exists() for o in LABELS if o != label)
                if not ok:
                    png = self._conn.execute("SELECT png FROM labels WHERE run = ? AND "
                                             "crop_id = ?", (run, crop_id)).fetchone()[0]
                    self._materialize(run, crop_id, label, bytes(png))
                    fixed += 1
            for p in self.root.glob("*/.*.tmp"):
                p.unlink(missing_ok=True)
        return fixed
