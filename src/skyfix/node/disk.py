"""Disk budget of the node's spool.

Before each new segment :func:`enforce_budget` makes room for one more segment: it deletes
partial leftovers (``partial/``), then uploaded segments, oldest first; when that is not enough and nothing uploaded is left, the
``full_policy`` decides: ``stop`` (recording pauses until the uploader frees space; logged as
an error each time) or ``overwrite_oldest`` (the oldest *not uploaded* segment is deleted and
named in an error log line: data is lost, on purpose).
"""

from __future__ import annotations

import logging
import shutil
from dataclasses import dataclass, field

from skyfix.node.segment import Spool

log = logging.getLogger(__name__)

__all__ = ["BudgetResult", "enforce_budget"]


@dataclass
class BudgetResult:
    ok: bool                               # room for the next segment
    deleted_partial: list[str] = field(default_factory=list)
    deleted_uploaded: list[str] = field(default_factory=list)
    deleted_not_uploaded: list[str] = field(default_factory=list)
    usage_bytes: int = 0
    free_bytes: int = 0
    message: str = ""


def enforce_budget(spool: Spool, budget_bytes: int, min_free_bytes: int, policy: str,
                   reserve_bytes: int, *, disk_free=None) -> BudgetResult:
    """Free space so that one more segment of ``reserve_bytes`` fits.

    Parameters
    ----------
    budget_bytes : most the spool may hold
    min_free_bytes : free space to leave on the file system
    policy : "stop" or "overwrite_oldest"
    reserve_bytes : expected size of the next segment
    disk_free : callable returning free bytes (tests); default shutil.disk_usage
    """
    free_fn = disk_free or (lambda: shutil.disk_usage(spool.dir).free)
    res = BudgetResult(True)

    def fits() -> bool:
        res.usage_bytes = spool.usage_bytes()
        res.free_bytes = int(free_fn())
        return (res.usage_bytes + reserve_bytes <= budget_bytes
                and res.free_bytes - reserve_bytes >= min_free_bytes)

    if fits():
        return res
    if spool.partial_dir.exists():  # interrupted/refused leftovers go first, oldest first
        for d in sorted(p for p in spool.partial_dir.iterdir() if p.is_dir()):
            shutil.rmtree(d, ignore_errors=True)
            res.deleted_partial.append(d.name)
            log.warning("disk budget: deleted partial segment %s", d.name)
            if fits():
                return res
    for seg in [s for s in spool.segments() if s.uploaded]:
        spool.delete(seg)
        res.deleted_uploaded.append(seg.name)
        if fits():
            log.info("disk budget: deleted %d uploaded segment(s), oldest first",
                     len(res.deleted_uploaded))
            return res
    if policy == "overwrite_oldest":
        for seg in spool.pending():
            spool.delete(seg)
            res.deleted_not_uploaded.append(seg.name)
            log.error("DISK FULL: deleted segment %s that was NEVER UPLOADED "
                      "(full_policy = overwrite_oldest)", seg.name)
            if fits():
                return res
    res.ok = fits()
    if not res.ok:
        res.message = (f"DISK FULL: spool holds {res.usage_bytes} bytes of a "
                       f"{budget_bytes}-byte budget, {res.free_bytes} bytes free "
                       f"(min_free_bytes {min_free_bytes}); nothing uploaded left to delete; "
                       f"recording STOPPED until the uploader frees space (full_policy = {policy})")
        log.error(res.message)
    return res
