"""Heartbeat payload: disk free, CPU temperature, clock, last segment, queue length."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

from skyfix.node.segment import Spool

__all__ = ["cpu_temperature_c", "health_payload"]


def cpu_temperature_c(root: Path = Path("/sys/class/thermal")) -> float | None:
    """CPU temperature (deg C) from the kernel's thermal zones, or None where unreadable.

    Prefers a zone whose type names the CPU or SoC (``cpu-thermal`` on a Raspberry Pi),
    else the first readable zone.
    """
    best = None
    try:
        zones = sorted(root.glob("thermal_zone*"))
    except OSError:
        return None
    for z in zones:
        try:
            t = int((z / "temp").read_text().strip()) / 1000.0
            kind = (z / "type").read_text().strip().lower() if (z / "type").exists() else ""
        except (OSError, ValueError):
            continue
        if any(k in kind for k in ("cpu", "soc", "x86_pkg", "package")):
            return t
        if best is None:
            best = t
    return best


def health_payload(site: str, spool: Spool, clock: dict, *, recording: bool,
                   last_error: str | None = None, started_unix_s: float | None = None,
                   interval_s: float = 60.0) -> dict:
    """The heartbeat JSON the node sends (and logs)."""
    segs = spool.segments()
    pending = [s for s in segs if not s.uploaded]
    du = shutil.disk_usage(spool.dir)
    last = segs[-1] if segs else None
    last_t = None
    if last is not None:
        try:
            last_t = last.meta().get("t_end_unix_s")
        except (OSError, ValueError):
            last_t = None
    partial = len(list(spool.partial_dir.iterdir())) if spool.partial_dir.exists() else 0
    from skyfix import __version__

    return {
        "site": site, "t_unix_s": time.time(), "version": __version__,
        "interval_s": interval_s,
        "disk_free_bytes": du.free, "disk_total_bytes": du.total,
        "spool_bytes": spool.usage_bytes(),
        "cpu_temperature_c": cpu_temperature_c(),
        "clock": clock,
        "clock_offset_s": clock.get("offset_s"), "clock_synchronized": clock.get("synchronized"),
        "last_segment": last.name if last else None, "last_segment_end_unix_s": last_t,
        "queue_length": len(pending),
        "queue_bytes": sum(s.size_bytes() for s in pending),
        "partial_segments": partial, "recording": recording, "last_error": last_error,
        "uptime_s": None if started_unix_s is None else time.time() - started_unix_s,
    }
