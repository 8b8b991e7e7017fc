"""Small readers shared by the calibration tools: numeric CSV tables and detection tables.

Every error names the file and the 1-based line (the header is line 1) and says what was
expected.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from skyfix.errors import DataError

__all__ = ["read_numeric_csv", "read_table", "write_json"]


def read_numeric_csv(path: str | Path, required: tuple[str, ...],
                     optional: tuple[str, ...] = (), text: tuple[str, ...] = (),
                     min_rows: int = 1) -> dict[str, np.ndarray]:
    """Read a CSV with a header row into ``{column: array}``.

    Parameters
    ----------
    path : CSV file; blank lines and lines starting with ``#`` are skipped
    required : numeric columns that must be present (float64, finite)
    optional : numeric columns read when present (an empty cell becomes NaN)
    text : string columns read when present (kept as str arrays)
    min_rows : fewer data rows than this is a DataError

    Returns
    -------
    dict mapping each present column name to an ndarray, plus ``"_line"`` (int64 line
    numbers of the rows, for later error messages).
    """
    path = Path(path)
    try:
        fh = path.open("r", encoding="utf-8", newline="")
    except FileNotFoundError:
        raise
    except OSError as exc:
        raise DataError(path, f"cannot read: {exc}") from None
    with fh:
        lines = [(i, ln) for i, ln in enumerate(fh.read().splitlines(), start=1)
                 if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise DataError(path, f"empty file: expected a header with columns {', '.join(required)}")
    header_line, header = lines[0]
    names = [c.strip() for c in next(csv.reader([header]))]
    missing = [c for c in required if c not in names]
    if missing:
        raise DataError(path, f"missing column(s) {missing}: expected a header with "
                        f"{', '.join(required)} (got {names})", line=header_line)
    idx = {c: names.index(c) for c in (*required, *optional, *text) if c in names}
    out: dict[str, list] = {c: [] for c in idx}
    line_numbers = []
    for lineno, row_text in lines[1:]:
        row = next(csv.reader([row_text]))
        if len(row) < len(names):
            raise DataError(path, f"expected {len(names)} fields ({', '.join(names)}), "
                            f"got {len(row)}: {row_text!r}", line=lineno)
        for c, j in idx.items():
            cell = row[j].strip()
            if c in text:
                out[c].append(cell)
                continue
            if cell == "" and c in optional:
                out[c].append(math.nan)
                continue
            try:
                v = float(cell)
            except ValueError:
                raise DataError(path, f"column '{c}' must be a number, got {cell!r}",
                                line=lineno) from None
            if not math.isfinite(v):
                raise DataError(path, f"column '{c}' must be finite, got {cell!r}", line=lineno)
            out[c].append(v)
        line_numbers.append(lineno)
    if len(line_numbers) < min_rows:
        raise DataError(path, f"expected at least {min_rows} data row(s), got {len(line_numbers)}")
    res = {c: (np.asarray(v, dtype=str) if c in text else np.asarray(v, float))
           for c, v in out.items()}
    res["_line"] = np.asarray(line_numbers, np.int64)
    return res


def read_table(path: str | Path, required: tuple[str, ...],
               optional: tuple[str, ...] = (), text: tuple[str, ...] = ()
               ) -> dict[str, np.ndarray]:
    """Read numeric columns from a Parquet or CSV table (by suffix) into ``{column: array}``.

    Parquet rows get ``_line`` = row index + 1 (there is no header line); CSV rows their
    file line. Non-finite values in required columns are a DataError.
    """
    path = Path(path)
    if path.suffix.lower() in (".parquet", ".pq"):
        import pyarrow.parquet as pq

        try:
            table = pq.read_table(path)
        except FileNotFoundError:
            raise
        except Exception as exc:  # pyarrow raises several types for a bad file
            raise DataError(path, f"not a readable Parquet file: {exc}") from None
        names = table.column_names
        missing = [c for c in required if c not in names]
        if missing:
            raise DataError(path, f"missing column(s) {missing}: expected {', '.join(required)}")
        out = {}
        for c in text:
            if c in names:
                out[c] = np.asarray(table.column(c).to_numpy(zero_copy_only=False)).astype(str)
        for c in (*required, *optional):
            if c in names and c not in text:
                a = table.column(c).to_numpy(zero_copy_only=False)
                try:
                    out[c] = np.asarray(a, float)
                except (TypeError, ValueError):
                    out[c] = np.asarray(a)
        for c in required:
            bad = np.flatnonzero(~np.isfinite(out[c]))
            if bad.size:
                raise DataError(path, f"column '{c}' must be finite, got {out[c][bad[0]]!r} "
                                f"in row {bad[0]}")
        out["_line"] = np.arange(1, table.num_rows + 1)
        return out
    return read_numeric_csv(path, required, optional, text)


def write_json(path: str | Path, obj) -> Path:
    """Write ``obj`` as indented JSON (NaN written as null); atomic."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)

    def clean(o):
        if isinstance(o, dict):
            return {str(k): clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        if isinstance(o, np.ndarray):
            return clean(o.tolist())
        if isinstance(o, (np.floating, float)):
            f = float(o)
            return f if math.isfinite(f) else None
        if isinstance(o, (np.integer,)):
            return int(o)
        if isinstance(o, np.bool_):
            return bool(o)
        return o

    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(clean(obj), indent=2) + "\n", encoding="utf-8")
    tmp.replace(path)
    return path
