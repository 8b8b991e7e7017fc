"""Raw Mode-S / ADS-B: hex messages with receive times, and Beast binary captures.

Decoding is pyModeS's (GPL-3, the ``adsb`` extra), imported inside the functions only:
:class:`pyModeS.PipeDecoder` pairs even/odd airborne CPR frames (global decoding, within
10 s) and then decodes later frames locally against the last position; frames it cannot
place are decoded locally against a receiver position when one is given (within 180 NM).

Hex input, one message per line, any of::

    1457996402.12,8D40621D58C382D690C8AC2863A7      time, message (or message, time)
    2016-03-14T23:00:02.12Z 8D40621D58C382D690C8AC2863A7
    @0000015BE1A38D40621D58C382D690C8AC2863A7;       AVR with 48-bit 12 MHz counter
    *8D40621D58C382D690C8AC2863A7;                   AVR without time: counted as bad

Beast binary: frames ``0x1a <type> <6-byte 12 MHz counter> <signal> <message>``, type
'1' Mode A/C (2 bytes), '2' Mode-S short (7), '3' Mode-S long (14), '4' status; every
0x1a byte inside a frame is doubled. The counter gives receiver-relative seconds: pass
``counter_t0_unix_s`` (the UTC time of counter zero) to get UTC.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pandas as pd

from skyfix.adsb._table import FPM_MPS, FT_M, KT_MPS, ReadReport, attach_nearest
from skyfix.adsb.jsonfmt import RAW_COLUMNS, _time_s
from skyfix.errors import SkyfixError

_HEX_RE = re.compile(r"^[0-9A-Fa-f]{14}$|^[0-9A-Fa-f]{28}$")
_SPLIT_RE = re.compile(r"[,;\s]+")
BEAST_LEN = {0x31: 2, 0x32: 7, 0x33: 14, 0x34: 14}
COUNTER_HZ = 12e6


def require_pymodes(path, fmt: str):
    """Import pyModeS (>= 3) or raise a SkyfixError telling the user how to install it."""
    try:
        import pyModeS
    except ImportError:
        raise SkyfixError(
            f"{path}: reading {fmt} needs the ADS-B decoder pyModeS (GPL-3), which is not "
            "installed: pip install 'skyfix[adsb]'") from None
    if not hasattr(pyModeS, "PipeDecoder"):
        raise SkyfixError(
            f"{path}: pyModeS {getattr(pyModeS, '__version__', '?')} is too old; skyfix "
            "decodes with the pyModeS 3 API: pip install -U 'pyModeS>=3'")
    return pyModeS


def parse_hex_lines(text: str, report: ReadReport
                    ) -> tuple[list[str], np.ndarray, bool, list[str]]:
    """Messages and receive times from hex text.

    Returns (msgs, t_s, relative_counter, where) with ``where`` the line of each message.
    """
    msgs, ts, where = [], [], []
    relative = False
    for i, ln in enumerate(text.splitlines(), start=1):
        s = ln.strip()
        if not s or s.startswith("#"):
            continue
        report.n_records += 1
        msg, t = None, math.nan
        if s.startswith("@") and len(s) >= 13:  # AVR with MLAT counter
            body = s[1:].rstrip(";").strip()
            if re.fullmatch(r"[0-9A-Fa-f]{12}", body[:12]) and _HEX_RE.match(body[12:]):
                t = int(body[:12], 16) / COUNTER_HZ
                msg = body[12:]
                relative = True
        else:
            for tok in _SPLIT_RE.split(s.replace("*", " ")):
                if not tok:
                    continue
                if msg is None and _HEX_RE.match(tok):
                    msg = tok
                elif not math.isfinite(t):
                    t = _time_s(tok)
        if msg is None:
            if i == 1 and not any(_HEX_RE.match(x) for x in _SPLIT_RE.split(s)):
                report.n_records -= 1  # a header line
                continue
            report.add_bad(f"line {i}", "no 14- or 28-digit hex Mode-S message", ln)
            continue
        if not math.isfinite(t):
            report.add_bad(f"line {i}", "message without a receive time", ln)
            continue
        msgs.append(msg.upper())
        ts.append(t)
        where.append(f"line {i}")
    return msgs, np.asarray(ts, float), relative, where


def parse_beast(data: bytes, report: ReadReport
                ) -> tuple[list[str], np.ndarray, np.ndarray, list[str]]:
    """Beast binary frames -> (Mode-S hex messages, counter seconds, signal bytes, where).

    Mode A/C and status frames are skipped; garbage between frames is counted once per
    resynchronization.
    """
    msgs, ts, sig, where = [], [], [], []
    i, n = 0, len(data)
    in_garbage = False
    while i < n:
        if data[i] != 0x1A or i + 1 >= n or data[i + 1] not in BEAST_LEN:
            if not in_garbage:
                report.n_records += 1
                report.add_bad(f"byte {i}", "bytes outside a Beast frame (resynchronizing)")
                in_garbage = True
            i += 1
            continue
        in_garbage = False
        kind = data[i + 1]
        need = 7 + BEAST_LEN[kind]
        j = i + 2
        chunk = data[j:j + need]
        if len(chunk) == need and 0x1A not in chunk:
            body, j = chunk, j + need
        else:  # unescape 0x1a 0x1a; a lone 0x1a starts the next frame: truncated
            out = bytearray()
            while len(out) < need and j < n:
                c = data[j]
                if c == 0x1A:
                    if j + 1 < n and data[j + 1] == 0x1A:
                        out.append(0x1A)
                        j += 2
                        continue
                    break
                out.append(c)
                j += 1
            body = bytes(out)
        report.n_records += 1
        if len(body) < need:
            report.add_bad(f"byte {i}", f"truncated Beast frame ({len(body)} of {need} bytes)")
            i = j
            continue
        start, i = i, j
        if kind not in (0x32, 0x33):
            continue
        where.append(f"byte {start}")
        ts.append(int.from_bytes(body[:6], "big") / COUNTER_HZ)
        sig.append(body[6])
        msgs.append(body[7:].hex().upper())
    return msgs, np.asarray(ts, float), np.asarray(sig, float), where


FRAME_COLUMNS = ("where", "t_unix_s", "icao", "kind", "lat_deg", "lon_deg", "alt_baro_m",
                 "alt_geom_m", "groundspeed_mps", "track_deg", "vertical_rate_mps",
                 "geo_minus_baro_m", "callsign")


def decode_frames(msgs: list[str], t_s, *, receiver: tuple[float, float] | None = None,
                  where: list[str] | None = None, report: ReadReport | None = None,
                  path=None, fmt: str = "hex") -> pd.DataFrame:
    """Decode ADS-B frames (DF17/18) with pyModeS; one row per frame, SI units.

    ``kind`` is "position" (BDS 0,5 airborne: barometric altitude for type codes 9-18,
    GNSS height for 20-22; BDS 0,6 surface), "velocity" (BDS 0,9: ground speed, track,
    vertical rate, GNSS-minus-baro difference) or "ident" (BDS 0,8: callsign). Positions
    that cannot be placed have NaN lat/lon. Other downlink formats are skipped; frames that
    fail the CRC or do not parse are counted bad in ``report``. Rows follow time order.
    """
    pms = require_pymodes(path, fmt)
    report = report if report is not None else ReadReport(str(path), fmt)
    if not msgs:
        return pd.DataFrame({c: [] for c in FRAME_COLUMNS})
    t_s = np.asarray(t_s, float)
    order = np.argsort(t_s, kind="stable")
    msgs = [msgs[k] for k in order]
    where = [where[k] for k in order] if where else [f"message {k}" for k in order]
    t_s = t_s[order]
    sref = tuple(receiver) if receiver is not None else None
    decoded = pms.decode(msgs, timestamps=[float(x) for x in t_s], surface_ref=sref)
    nan = math.nan
    rows = []
    for w, m, t, d in zip(where, msgs, t_s, decoded):
        if "error" in d:
            report.add_bad(w, f"undecodable ({d['error']})", m)
            continue
        if d.get("df") not in (17, 18):
            continue  # Mode-S replies: no position
        if d.get("crc_valid") is False:
            report.add_bad(w, "CRC check failed", m)
            continue
        bds = d.get("bds")
        row = dict.fromkeys(FRAME_COLUMNS, nan)
        row.update(where=w, t_unix_s=float(t), icao=str(d.get("icao", "")).lower(),
                   callsign="")
        if bds in ("0,5", "0,6"):
            lat, lon = d.get("latitude"), d.get("longitude")
            if (lat is None or lon is None) and sref is not None and bds == "0,5":
                try:
                    r = pms.decode(m, reference=sref)
                    lat, lon = r.get("latitude"), r.get("longitude")
                except Exception:  # noqa: BLE001 - pyModeS raises several kinds
                    lat = lon = None
            tc = d.get("typecode") or 0
            alt_ft = d.get("altitude")
            alt = float(alt_ft) * FT_M if alt_ft is not None else nan
            geometric = 20 <= tc <= 22
            row.update(kind="position", lat_deg=nan if lat is None else float(lat),
                       lon_deg=nan if lon is None else float(lon),
                       alt_baro_m=nan if geometric else alt, alt_geom_m=alt if geometric
                       else nan)
            if bds == "0,6":
                gs, trk = d.get("groundspeed"), d.get("track")
                row.update(kind="surface", groundspeed_mps=nan if gs is None else gs * KT_MPS,
                           track_deg=nan if trk is None else float(trk))
        elif bds == "0,9":
            gs, trk, vr = d.get("groundspeed"), d.get("track"), d.get("vertical_rate")
            gmb = d.get("geo_minus_baro")
            row.update(kind="velocity", groundspeed_mps=nan if gs is None else gs * KT_MPS,
                       track_deg=nan if trk is None else float(trk),
                       vertical_rate_mps=nan if vr is None else vr * FPM_MPS,
                       geo_minus_baro_m=nan if gmb is None else gmb * FT_M)
        elif bds == "0,8" and d.get("callsign"):
            row.update(kind="ident", callsign=str(d["callsign"]).strip("_ #"))
        else:
            continue
        rows.append(row)
    return pd.DataFrame(rows, columns=list(FRAME_COLUMNS))


def decode_messages(msgs: list[str], t_s: np.ndarray, report: ReadReport, path, fmt: str,
                    *, receiver: tuple[float, float] | None = None,
                    where: list[str] | None = None) -> pd.DataFrame:
    """Decode Mode-S messages received at ``t_s`` into the raw position table: one row per
    placed position, with the nearest velocity (within 10 s) attached, and identification
    rows (no position) carrying callsigns. A barometric position plus the GNSS-minus-baro
    difference of a velocity message gives ``alt_geom_m`` (as dump1090 / readsb do)."""
    fr = decode_frames(msgs, t_s, receiver=receiver, where=where, report=report, path=path,
                       fmt=fmt)
    empty = pd.DataFrame({c: [] for c in RAW_COLUMNS})
    if fr.empty:
        return empty
    is_pos = fr["kind"].isin(["position", "surface"]).to_numpy()
    report.n_positions += int(np.count_nonzero(is_pos))
    pos = fr[is_pos & fr["lat_deg"].notna().to_numpy()].copy()
    unresolved = int(np.count_nonzero(is_pos)) - len(pos)
    if unresolved:
        report.notes.append(f"{unresolved} position messages could not be placed (no even/odd "
                            "pair within 10 s and no receiver position to decode locally)")
    pos["on_ground"] = (pos["kind"] == "surface").to_numpy()
    # pyModeS gives both frames of an even/odd pair the position of the newer one: keep it
    # at the newer frame's time only
    pos = pos.drop_duplicates(["icao", "lat_deg", "lon_deg"], keep="last")
    vel = fr[fr["kind"] == "velocity"]
    if len(pos) and len(vel):
        pos = attach_nearest(pos, vel, ["groundspeed_mps", "track_deg", "vertical_rate_mps",
                                        "geo_minus_baro_m"])
        derived = pos["alt_baro_m"] + pos["geo_minus_baro_m"]
        pos["alt_geom_m"] = pos["alt_geom_m"].where(pos["alt_geom_m"].notna(), derived)
    out = pos[list(RAW_COLUMNS)] if len(pos) else empty
    ident = fr[fr["kind"] == "ident"]
    if len(ident):
        ids = ident[["t_unix_s", "icao", "callsign"]].assign(lat_deg=np.nan, lon_deg=np.nan)
        out = pd.concat([out, ids], ignore_index=True) if len(out) else ids
    return out
