"""Single-event metrics of an A-weighted level time series: LAmax, SEL, 10 dB-down duration."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["EventMetrics", "event_metrics"]


@dataclass(frozen=True)
class EventMetrics:
    """Metrics of one event.

    ``lamax_db`` at ``t_max_unix_s``; ``sel_db`` = 10 log10(sum 10^(L_i/10) dt_i / 1 s) over
    the 10 dB-down interval [``t10_start_unix_s``, ``t10_end_unix_s``] of length
    ``t10_s``; ``complete`` is False when the level had not fallen 10 dB below the maximum
    at an end of the record (then SEL and t10 are lower bounds).
    """

    lamax_db: float
    t_max_unix_s: float
    sel_db: float
    t10_s: float
    t10_start_unix_s: float
    t10_end_unix_s: float
    complete: bool
    i_max: int


def event_metrics(t_unix_s, dt_s, la_db, window: tuple[float, float] | None = None,
                  lmax_db=None) -> EventMetrics:
    """LAmax, SEL and 10 dB-down duration of the event whose maximum lies in ``window``.

    Parameters
    ----------
    t_unix_s, dt_s, la_db : (N,) interval centres, lengths (s) and A-weighted Leq (dB)
    window : (t0, t1) reception times to search for the maximum; None: the whole record
    lmax_db : optional (N,) maximum levels per interval (e.g. LAFmax); the event maximum is
        taken from these when given, the 10 dB-down interval and SEL from ``la_db``.
    """
    t = np.asarray(t_unix_s, float)
    dt = np.broadcast_to(np.asarray(dt_s, float), t.shape)
    la = np.asarray(la_db, float)
    peak = la if lmax_db is None else np.asarray(lmax_db, float)
    sel = np.ones(len(t), bool) if window is None else (t >= window[0]) & (t <= window[1])
    sel &= np.isfinite(peak)
    if not np.any(sel):
        raise ValueError("no levels inside the event window")
    idx = np.flatnonzero(sel)
    i_max = int(idx[np.argmax(peak[idx])])
    i_la = int(idx[np.argmax(la[idx])])
    thresh = la[i_la] - 10.0
    lo = i_la
    while lo > 0 and la[lo - 1] >= thresh:
        lo -= 1
    hi = i_la
    while hi < len(t) - 1 and la[hi + 1] >= thresh:
        hi += 1
    complete = lo > 0 and hi < len(t) - 1
    seg = slice(lo, hi + 1)
    e = np.sum(10.0 ** (la[seg] / 10.0) * dt[seg])
    return EventMetrics(
        lamax_db=float(peak[i_max]), t_max_unix_s=float(t[i_max]),
        sel_db=float(10.0 * np.log10(e)), t10_s=float(np.sum(dt[seg])),
        t10_start_unix_s=float(t[lo] - dt[lo] / 2), t10_end_unix_s=float(t[hi] + dt[hi] / 2),
        complete=bool(complete), i_max=i_max)
