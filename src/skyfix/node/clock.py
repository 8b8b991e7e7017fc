"""Clock synchronization state of the node, from chrony or systemd-timesyncd.

:func:`clock_sync_state` returns a small dict written into every segment's JSON and sent in
heartbeats. ``offset_s`` is the system clock minus the reference (NTP) time, seconds;
``max_error_s`` a bound on the clock error where the daemon gives one (chrony:
|offset| + root dispersion + root delay / 2). When neither daemon answers, ``source`` is
``"unknown"`` and the numbers are None: the analysis must then treat the clock as unknown.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import time
from typing import Callable

__all__ = ["clock_sync_state", "parse_chronyc_tracking_csv", "parse_timesync_status"]

Runner = Callable[[list[str]], str | None]


def _run(cmd: list[str]) -> str | None:
    if shutil.which(cmd[0]) is None:
        return None
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=3)
    except (OSError, subprocess.SubprocessError):
        return None
    return p.stdout if p.returncode == 0 and p.stdout.strip() else None


def _unknown(note: str) -> dict:
    return {"source": "unknown", "synchronized": None, "offset_s": None, "stratum": None,
            "max_error_s": None, "note": note}


def parse_chronyc_tracking_csv(text: str) -> dict:
    """Parse ``chronyc -c tracking`` (one CSV line).

    chrony's "System time" field is the correction to apply: positive when the system clock
    is slow. We report ``offset_s = -correction`` (system minus NTP time).
    """
    f = text.strip().splitlines()[0].split(",")
    if len(f) < 14:
        raise ValueError(f"chronyc -c tracking: expected 14 fields, got {len(f)}")
    correction = float(f[4])
    root_delay, root_disp = float(f[10]), float(f[11])
    stratum = int(f[2])
    leap = f[13].strip()
    synced = leap != "Not synchronised" and 0 < stratum < 16
    return {"source": "chrony", "synchronized": synced, "offset_s": -correction,
            "stratum": stratum, "reference": f[1], "last_offset_s": float(f[5]),
            "rms_offset_s": float(f[6]), "frequency_ppm": float(f[7]),
            "root_delay_s": root_delay, "root_dispersion_s": root_disp,
            "max_error_s": abs(correction) + root_disp + root_delay / 2,
            "update_interval_s": float(f[12]), "leap_status": leap}


_UNITS = {"ns": 1e-9, "us": 1e-6, "µs": 1e-6, "ms": 1e-3, "s": 1.0, "min": 60.0, "h": 3600.0}


def _duration_s(text: str) -> float:
    total = 0.0
    found = False
    for num, unit in re.findall(r"([+-]?\d+(?:\.\d+)?)\s*(ns|us|µs|ms|min|s|h)\b", text):
        total += float(num) * _UNITS[unit]
        found = True
    if not found:
        raise ValueError(f"not a duration: {text!r}")
    return total


def parse_timesync_status(text: str) -> dict:
    """Parse ``timedatectl timesync-status`` (systemd-timesyncd)."""
    fields = {}
    for line in text.splitlines():
        if ":" in line:
            k, v = line.split(":", 1)
            fields[k.strip()] = v.strip()
    if "Offset" not in fields and "Stratum" not in fields:
        raise ValueError("timedatectl timesync-status: no Offset or Stratum")
    offset = _duration_s(fields["Offset"]) if "Offset" in fields else None
    stratum = int(fields["Stratum"]) if fields.get("Stratum", "").isdigit() else None
    root = _duration_s(fields["Root distance"].split("(")[0]) if "Root distance" in fields else None
    return {"source": "timesyncd", "synchronized": stratum is not None and 0 < stratum < 16,
            "offset_s": offset, "stratum": stratum, "reference": fields.get("Server"),
            "root_distance_s": root,
            "max_error_s": (abs(offset) + root) if offset is not None and root is not None else None}


def clock_sync_state(run: Runner = _run) -> dict:
    """The clock's synchronization state now (never raises; unknown when nothing answers)."""
    state = None
    out = run(["chronyc", "-c", "tracking"])
    if out:
        try:
            state = parse_chronyc_tracking_csv(out)
        except (ValueError, IndexError):
            state = None
    if state is None:
        out = run(["timedatectl", "timesync-status"])
        if out:
            try:
                state = parse_timesync_status(out)
            except (ValueError, KeyError):
                state = None
    if state is None:
        out = run(["timedatectl", "show", "-p", "NTPSynchronized", "--value"])
        if out and out.strip() in ("yes", "no"):
            state = _unknown("timedatectl reports NTPSynchronized only")
            state.update(source="timedatectl", synchronized=out.strip() == "yes")
        else:
            state = _unknown("no chrony or timedatectl answer")
    state["checked_unix_s"] = time.time()
    return state
