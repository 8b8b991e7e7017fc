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


def parse_hex_lines(text: str, report: ReadReport) -> tuple[list[str], np.ndarray, bool]:
    """Messages and receive times from hex text; returns (msgs, t_s, relative_counter)."""
    msgs, ts = [], []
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
    return msgs, np.asarray(ts, float), relative


def parse_beast(data: bytes, report: ReadReport) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Beast binary frames -> (Mode-S hex messages, counter seconds, signal bytes).

    Mode A/C and status frames are skipped; garbage between frames is counted once per
    resynchronization.
    """
    msgs, ts, sig = [], [], []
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
        i = j
        if kind not in (0x32, 0x33):
            continue
        ts.append(int.from_bytes(body[:6], "big") / COUNTER_HZ)
        sig.append(body[6])
        msgs.append(body[7:].hex().upper())
    return msgs, np.asarray(ts, float), np.asarray(sig, float)


def decode_messages(msgs: list[str], t_s: np.ndarray, report: ReadReport, path, fmt: str,
                    *, receiver: tuple[float, float] | None = None) -> pd.DataFrame:
    """Decode Mode-S messages (hex) received at ``t_s`` into the raw position table.

    Airborne positions (BDS 0,5; barometric for type codes 9-18, GNSS height for 20-22),
    surface positions (BDS 0,6, need ``receiver``), velocity (BDS 0,9: ground speed,
    track, vertical rate and the GNSS-minus-baro difference, attached to positions within
    10 s) and identification (BDS 0,8: callsign). Messages failing CRC are counted bad.
    """
    pms = require_pymodes(path, fmt)
    empty = pd.DataFrame({c: [] for c in RAW_COLUMNS})
    if not msgs:
        return empty
    order = np.argsort(t_s, kind="stable")
    msgs = [msgs[k] for k in order]
    t_s = np.asarray(t_s, float)[order]
    sref = tuple(receiver) if receiver is not None else None
    decoded = pms.decode(msgs, timestamps=[float(x) for x in t_s], surface_ref=sref)
    pos, vel, ident = [], [], []
    unresolved = 0
    for k, (m, t, d) in enumerate(zip(msgs, t_s, decoded)):
        if "error" in d:
            report.add_bad(f"message {k}", f"undecodable ({d['error']})", m)
            continue
        df_ = d.get("df")
        if df_ not in (17, 18):
            continue  # Mode-S replies: no position, altitude without time-stable pairing
        if d.get("crc_valid") is False:
            report.add_bad(f"message {k}", "CRC check failed", m)
            continue
        bds = d.get("bds")
        icao = str(d.get("icao", "")).lower()
        if bds in ("0,5", "0,6"):
            report.n_positions += 1
            lat, lon = d.get("latitude"), d.get("longitude")
            if (lat is None or lon is None) and receiver is not None and bds == "0,5":
                try:
                    r = pms.decode(m, reference=sref)
                    lat, lon = r.get("latitude"), r.get("longitude")
                except Exception:  # noqa: BLE001 - pyModeS raises several kinds
                    lat = lon = None
            if lat is None or lon is None:
                unresolved += 1
                continue
            tc = d.get("typecode") or 0
            alt_ft = d.get("altitude")
            alt = float(alt_ft) * FT_M if alt_ft is not None else math.nan
            geometric = 20 <= tc <= 22
            pos.append({"t_unix_s": t, "icao": icao, "callsign": "", "lat_deg": lat,
                        "lon_deg": lon, "alt_baro_m": math.nan if geometric else alt,
                        "alt_geom_m": alt if geometric else math.nan,
                        "groundspeed_mps": (d.get("groundspeed") or math.nan) * KT_MPS
                        if bds == "0,6" else math.nan,
                        "track_deg": (d.get("track") or math.nan) if bds == "0,6"
                        else math.nan,
                        "vertical_rate_mps": math.nan, "on_ground": bds == "0,6"})
        elif bds == "0,9":
            gs, trk, vr = d.get("groundspeed"), d.get("track"), d.get("vertical_rate")
            gmb = d.get("geo_minus_baro")
            vel.append({"t_unix_s": t, "icao": icao,
                        "groundspeed_mps": gs * KT_MPS if gs is not None else math.nan,
                        "track_deg": trk if trk is not None else math.nan,
                        "vertical_rate_mps": vr * FPM_MPS if vr is not None else math.nan,
                        "geo_minus_baro_m": gmb * FT_M if gmb is not None else math.nan})
        elif bds == "0,8" and d.get("callsign"):
            ident.append({"t_unix_s": t, "icao": icao,
                          "callsign": str(d["callsign"]).strip("_ #")})
    if unresolved:
        report.notes.append(f"{unresolved} position messages could not be placed (no even/odd "
                            "pair within 10 s and no receiver position to decode locally)")
    out = pd.DataFrame(pos, columns=list(RAW_COLUMNS)) if pos else empty
    # pyModeS gives both frames of an even/odd pair the position of the newer one: keep it
    # at the newer frame's time only
    if len(out):
        out = out.drop_duplicates(["icao", "lat_deg", "lon_deg"], keep="last")
    if len(out) and vel:
        v = pd.DataFrame(vel)
        out["geo_minus_baro_m"] = np.nan
        out = attach_nearest(out, v, ["groundspeed_mps", "track_deg", "vertical_rate_mps",
                                      "geo_minus_baro_m"])
        derived = out["alt_baro_m"] + out["geo_minus_baro_m"]
        out["alt_geom_m"] = out["alt_geom_m"].where(out["alt_geom_m"].notna(), derived)
        out = out.drop(columns=["geo_minus_baro_m"])
    if ident:
        ids = pd.DataFrame(ident).assign(lat_deg=np.nan, lon_deg=np.nan)
        out = pd.concat([out, ids], ignore_index=True) if len(out) else ids
    return out
