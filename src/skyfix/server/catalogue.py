"""The server's catalogue: SQLite by default (stdlib sqlite3, WAL), PostgreSQL via a URL.

The SQL is portable (``ON CONFLICT``, no AUTOINCREMENT); placeholders are written ``?`` and
translated for psycopg. Only SQLite is tested. Times are UTC POSIX seconds (``*_unix_s``).
"""

from __future__ import annotations

import hashlib
import json
import secrets
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from skyfix.errors import ConfigError
from skyfix.fsutil import ensure_output_file

__all__ = ["Catalogue", "TokenInfo", "hash_token", "open_catalogue"]

SCHEMA_VERSION = "1"
SCHEMA = [
    """CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)""",
    """CREATE TABLE IF NOT EXISTS tokens (
        token_id TEXT PRIMARY KEY, token_hash TEXT NOT NULL UNIQUE, role TEXT NOT NULL,
        site TEXT, label TEXT, created_unix_s DOUBLE PRECISION NOT NULL,
        revoked_unix_s DOUBLE PRECISION)""",
    """CREATE TABLE IF NOT EXISTS segments (
        site TEXT NOT NULL, name TEXT NOT NULL,
        t_start_unix_s DOUBLE PRECISION NOT NULL, t_end_unix_s DOUBLE PRECISION NOT NULL,
        n_frames BIGINT NOT NULL, dropped_frames BIGINT, fps DOUBLE PRECISION,
        video_file TEXT NOT NULL, frames_file TEXT NOT NULL, meta_file TEXT,
        total_bytes BIGINT NOT NULL, manifest TEXT NOT NULL, clock TEXT,
        received_unix_s DOUBLE PRECISION NOT NULL, PRIMARY KEY (site, name))""",
    """CREATE INDEX IF NOT EXISTS segments_time ON segments (site, t_start_unix_s)""",
    """CREATE TABLE IF NOT EXISTS heartbeats (
        site TEXT NOT NULL, received_unix_s DOUBLE PRECISION NOT NULL, payload TEXT NOT NULL)""",
    """CREATE INDEX IF NOT EXISTS heartbeats_site ON heartbeats (site, received_unix_s)""",
    """CREATE TABLE IF NOT EXISTS calibrations (
        site TEXT NOT NULL, registered_unix_s DOUBLE PRECISION NOT NULL,
        lat_deg DOUBLE PRECISION NOT NULL, lon_deg DOUBLE PRECISION NOT NULL,
        alt_m DOUBLE PRECISION NOT NULL, camera_toml TEXT, source TEXT)""",
    """CREATE INDEX IF NOT EXISTS calibrations_site ON calibrations (site, registered_unix_s)""",
]


def hash_token(token: str) -> str:
    """SHA-256 of a token (tokens are 256-bit random: a fast hash is the right one)."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class TokenInfo:
    token_id: str
    role: str                # "site" (uploads for one site) or "admin" (everything)
    site: str | None
    label: str | None
    created_unix_s: float
    revoked_unix_s: float | None

    @property
    def revoked(self) -> bool:
        return self.revoked_unix_s is not None


class Catalogue:
    """Thread-safe access to the catalogue (one connection, one lock; WAL for readers)."""

    def __init__(self, conn, kind: str):
        self._conn = conn
        self.kind = kind
        self._lock = threading.RLock()
        with self._lock:
            for stmt in SCHEMA:
                self._exec(stmt)
            self._exec("INSERT INTO meta (key, value) VALUES (?, ?) ON CONFLICT (key) DO NOTHING",
                       ("schema_version", SCHEMA_VERSION))
            self._conn.commit()

    def _sql(self, sql: str) -> str:
        return sql if self.kind == "sqlite" else sql.replace("?", "%s")

    def _exec(self, sql: str, params=()):
        cur = self._conn.cursor()
        cur.execute(self._sql(sql), params)
        return cur

    def query(self, sql: str, params=()) -> list[tuple]:
        with self._lock:
            cur = self._exec(sql, params)
            rows = cur.fetchall()
            if self.kind != "sqlite":
                self._conn.commit()
            return rows

    def execute(self, sql: str, params=()) -> int:
        with self._lock:
            try:
                cur = self._exec(sql, params)
                self._conn.commit()
                return cur.rowcount
            except Exception:
                self._conn.rollback()
                raise

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    # tokens ----------------------------------------------------------------------------
    def add_token(self, role: str, site: str | None, label: str | None = None) -> tuple[str, str]:
        """Create a token; returns (token_id, token). Only its hash is stored."""
        token = "sfx_" + secrets.token_urlsafe(32)
        token_id = secrets.token_hex(4)
        self.execute("INSERT INTO tokens (token_id, token_hash, role, site, label, "
                     "created_unix_s) VALUES (?, ?, ?, ?, ?, ?)",
                     (token_id, hash_token(token), role, site, label, time.time()))
        return token_id, token

    def lookup_token(self, token: str) -> TokenInfo | None:
        rows = self.query("SELECT token_id, role, site, label, created_unix_s, revoked_unix_s "
                          "FROM tokens WHERE token_hash = ?", (hash_token(token),))
        return TokenInfo(*rows[0]) if rows else None

    def list_tokens(self) -> list[TokenInfo]:
        return [TokenInfo(*r) for r in self.query(
            "SELECT token_id, role, site, label, created_unix_s, revoked_unix_s FROM tokens "
            "ORDER BY created_unix_s")]

    def revoke_token(self, token_id: str) -> int:
        """Revoke by token id, or every token of a site with ``site:NAME``; returns count."""
        now = time.time()
        if token_id.startswith("site:"):
            return self.execute("UPDATE tokens SET revoked_unix_s = ? WHERE site = ? AND "
                                "revoked_unix_s IS NULL", (now, token_id[5:]))
        return self.execute("UPDATE tokens SET revoked_unix_s = ? WHERE token_id = ? AND "
                            "revoked_unix_s IS NULL", (now, token_id))

    # segments --------------------------------------------------------------------------
    _SEG_COLS = ("site", "name", "t_start_unix_s", "t_end_unix_s", "n_frames",
                 "dropped_frames", "fps", "video_file", "frames_file", "meta_file",
                 "total_bytes", "manifest", "clock", "received_unix_s")

    def add_segment(self, row: dict) -> bool:
        """Insert a finished segment; False when (site, name) was already there."""
        cols = self._SEG_COLS
        n = self.execute(f"INSERT INTO segments ({', '.join(cols)}) VALUES "
                         f"({', '.join('?' * len(cols))}) ON CONFLICT (site, name) DO NOTHING",
                         tuple(row[c] for c in cols))
        return n == 1

    def _seg_dict(self, r) -> dict:
        d = dict(zip(self._SEG_COLS, r))
        d["manifest"] = json.loads(d["manifest"])
        d["clock"] = json.loads(d["clock"]) if d["clock"] else None
        return d

    def get_segment(self, site: str, name: str) -> dict | None:
        rows = self.query(f"SELECT {', '.join(self._SEG_COLS)} FROM segments WHERE site = ? "
                          "AND name = ?", (site, name))
        return self._seg_dict(rows[0]) if rows else None

    def segments(self, site: str | None = None, t_from: float | None = None,
                 t_to: float | None = None, limit: int | None = None) -> list[dict]:
        """Segments overlapping [t_from, t_to], by site and start time."""
        where, params = [], []
        if site is not None:
            where.append("site = ?")
            params.append(site)
        if t_from is not None:
            where.append("t_end_unix_s >= ?")
            params.append(float(t_from))
        if t_to is not None:
            where.append("t_start_unix_s <= ?")
            params.append(float(t_to))
        sql = f"SELECT {', '.join(self._SEG_COLS)} FROM segments"
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY site, t_start_unix_s, name"
        if limit is not None:
            sql += f" LIMIT {int(limit)}"
        return [self._seg_dict(r) for r in self.query(sql, tuple(params))]

    def gaps(self, site: str, t_from: float | None = None, t_to: float | None = None,
             min_gap_s: float = 1.0) -> list[dict]:
        """Intervals without video longer than ``min_gap_s`` (between segments, and at the
        ends of [t_from, t_to] when given)."""
        segs = self.segments(site, t_from, t_to)
        gaps = []
        prev_end = t_from
        for s in segs:
            if prev_end is not None and s["t_start_unix_s"] - prev_end > min_gap_s:
                gaps.append({"t_start_unix_s": prev_end, "t_end_unix_s": s["t_start_unix_s"],
                             "duration_s": s["t_start_unix_s"] - prev_end})
            prev_end = s["t_end_unix_s"] if prev_end is None else max(prev_end, s["t_end_unix_s"])
        if t_to is not None and prev_end is not None and t_to - prev_end > min_gap_s:
            gaps.append({"t_start_unix_s": prev_end, "t_end_unix_s": t_to,
                         "duration_s": t_to - prev_end})
        elif t_to is not None and prev_end is None and t_from is None:
            pass
        return gaps

    # heartbeats ------------------------------------------------------------------------
    def add_heartbeat(self, site: str, payload: dict) -> None:
        self.execute("INSERT INTO heartbeats (site, received_unix_s, payload) VALUES (?, ?, ?)",
                     (site, time.time(), json.dumps(payload)))

    def heartbeats(self, site: str, limit: int = 100) -> list[dict]:
        rows = self.query("SELECT received_unix_s, payload FROM heartbeats WHERE site = ? "
                          f"ORDER BY received_unix_s DESC LIMIT {int(limit)}", (site,))
        return [{"received_unix_s": r[0], **json.loads(r[1])} for r in rows]

    # calibration -----------------------------------------------------------------------
    def add_calibration(self, site: str, lat_deg: float, lon_deg: float, alt_m: float,
                        camera_toml: str | None, source: str) -> None:
        self.execute("INSERT INTO calibrations (site, registered_unix_s, lat_deg, lon_deg, "
                     "alt_m, camera_toml, source) VALUES (?, ?, ?, ?, ?, ?, ?)",
                     (site, time.time(), lat_deg, lon_deg, alt_m, camera_toml, source))

    def calibration(self, site: str, at_unix_s: float | None = None) -> dict | None:
        """The latest calibration of a site registered at or before ``at_unix_s`` (default:
        now) that has a camera.toml; position from the latest registration."""
        rows = self.query("SELECT registered_unix_s, lat_deg, lon_deg, alt_m, camera_toml, "
                          "source FROM calibrations WHERE site = ? ORDER BY registered_unix_s "
                          "DESC", (site,))
        if not rows:
            return None
        keys = ("registered_unix_s", "lat_deg", "lon_deg", "alt_m", "camera_toml", "source")
        latest = dict(zip(keys, rows[0]))
        with_cam = [dict(zip(keys, r)) for r in rows if r[4]]
        if at_unix_s is not None:
            older = [c for c in with_cam if c["registered_unix_s"] <= at_unix_s]
            with_cam = older or with_cam
        latest["camera_toml"] = with_cam[0]["camera_toml"] if with_cam else None
        return latest

    # sites -----------------------------------------------------------------------------
    def sites(self) -> list[str]:
        rows = self.query("SELECT site FROM tokens WHERE site IS NOT NULL UNION "
                          "SELECT site FROM segments UNION SELECT site FROM calibrations "
                          "UNION SELECT site FROM heartbeats")
        return sorted({r[0] for r in rows if r[0]})

    def site_summary(self, site: str) -> dict:
        rows = self.query("SELECT COUNT(*), MIN(t_start_unix_s), MAX(t_end_unix_s), "
                          "SUM(total_bytes), SUM(dropped_frames), MAX(received_unix_s) "
                          "FROM segments WHERE site = ?", (site,))
        n, t0, t1, nbytes, dropped, last_rx = rows[0]
        last = self.query("SELECT name FROM segments WHERE site = ? ORDER BY t_start_unix_s "
                          "DESC LIMIT 1", (site,))
        hb = self.heartbeats(site, limit=1)
        cal = self.calibration(site)
        return {"site": site, "segments": int(n or 0), "first_unix_s": t0, "last_unix_s": t1,
                "bytes": int(nbytes or 0), "dropped_frames": int(dropped or 0),
                "last_segment": last[0][0] if last else None, "last_received_unix_s": last_rx,
                "health": hb[0] if hb else None,
                "calibrated": bool(cal and cal["camera_toml"]),
                "location": None if not cal else {k: cal[k] for k in ("lat_deg", "lon_deg",
                                                                       "alt_m")}}


def open_catalogue(data_dir: str | Path, url: str | None = None) -> Catalogue:
    """Open (creating) the catalogue: ``DATA/catalogue.sqlite``, or a ``postgresql://`` URL."""
    if url and url.startswith(("postgresql://", "postgres://")):
        try:
            import psycopg  # type: ignore
        except ImportError:
            raise ConfigError(None, "--db", "psycopg installed for a PostgreSQL URL "
                              "(pip install 'psycopg[binary]')", url) from None
        return Catalogue(psycopg.connect(url), "postgresql")
    if url and not url.startswith("sqlite:///"):
        raise ConfigError(None, "--db", "sqlite:///PATH or postgresql://...", url)
    path = Path(url[len("sqlite:///"):]) if url else Path(data_dir) / "catalogue.sqlite"
    key = "--db" if url else "--data"
    if path.is_dir():
        raise ConfigError(None, key, "an SQLite catalogue file (it is a folder)", str(path))
    ensure_output_file(path, key)
    try:
        conn = sqlite3.connect(str(path), check_same_thread=False, timeout=30,
                               isolation_level="DEFERRED")
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=FULL")
        conn.execute("PRAGMA busy_timeout=30000")
    except sqlite3.DatabaseError as exc:
        raise ConfigError(None, key, f"an SQLite catalogue file ({exc})", str(path)) from None
    return Catalogue(conn, "sqlite")
