"""Node status for the web page: one row per site from the catalogue and its heartbeats."""

from __future__ import annotations

import time

__all__ = ["node_status"]


def _num(x):
    return x if isinstance(x, (int, float)) and not isinstance(x, bool) else None


def node_status(server, hours: float = 24.0, min_gap_s: float = 2.0,
                now: float | None = None) -> dict:
    """Per site: last segment, queue, clock, disk, temperature, stale flag, and coverage of
    the last ``hours`` (gaps without video longer than ``min_gap_s``)."""
    cat = server.catalogue
    now = time.time() if now is None else now
    t0 = now - hours * 3600.0
    window = now - t0
    out = []
    for site in cat.sites():
        s = cat.site_summary(site)
        hb = s["health"] or {}
        interval = _num(hb.get("interval_s")) or 60.0
        rx = _num(hb.get("received_unix_s"))
        stale_after = max(server.stale_after_s, 3 * float(interval))
        stale = rx is None or now - rx > stale_after
        clock = hb.get("clock") if isinstance(hb.get("clock"), dict) else {}
        synced = hb.get("clock_synchronized", clock.get("synchronized"))
        offset = _num(hb.get("clock_offset_s"))
        if offset is None:
            offset = _num(clock.get("offset_s"))
        gaps = cat.gaps(site, t0, now, min_gap_s)
        gap_s = sum(g["duration_s"] for g in gaps)
        segs = cat.segments(site, t0, now)
        free, total = _num(hb.get("disk_free_bytes")), _num(hb.get("disk_total_bytes"))
        out.append({
            "site": site,
            "stale": bool(stale),
            "stale_after_s": stale_after,
            "last_heartbeat_unix_s": rx,
            "heartbeat_age_s": None if rx is None else now - rx,
            "last_segment": s["last_segment"],
            "last_segment_end_unix_s": s["last_unix_s"],
            "last_segment_age_s": None if s["last_unix_s"] is None else now - s["last_unix_s"],
            "segments": s["segments"],
            "segments_window": len(segs),
            "dropped_frames": s["dropped_frames"],
            "queue_length": _num(hb.get("queue_length")),
            "queue_bytes": _num(hb.get("queue_bytes")),
            "clock_offset_s": offset,
            "clock_synchronized": synced if isinstance(synced, bool) else None,
            "clock_source": clock.get("source"),
            "clock_stratum": _num(clock.get("stratum")),
            "clock_max_error_s": _num(clock.get("max_error_s")),
            "disk_free_bytes": free,
            "disk_total_bytes": total,
            "disk_free_fraction": free / total if free is not None and total else None,
            "cpu_temperature_c": _num(hb.get("cpu_temperature_c")),
            "recording": hb.get("recording") if isinstance(hb.get("recording"), bool) else None,
            "last_error": hb.get("last_error") if isinstance(hb.get("last_error"), str) else None,
            "calibrated": s["calibrated"],
            "location": s["location"],
            "coverage_fraction": max(0.0, 1.0 - gap_s / window) if window > 0 else None,
            "gaps": [{"t_start_unix_s": g["t_start_unix_s"], "t_end_unix_s": g["t_end_unix_s"],
                      "duration_s": g["duration_s"]} for g in gaps],
        })
    return {"t_unix_s": now, "window_start_unix_s": t0, "window_end_unix_s": now,
            "hours": hours, "min_gap_s": min_gap_s, "sites": out}
