"""RSS readings as CSV (docs/dataset-format.md, ``[rss]``): what a sweep records when it keeps
no raw I/Q.

    t_s,rss_B1_db,...,rss_BN_db,snr_B1_db,...,snr_BN_db[,point]

An empty field is a missing reading (below the SNR threshold); ``snr_*`` columns are optional.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from .errors import HippolocError


def rss_header(ids, with_point: bool = False) -> list[str]:
    cols = ["t_s"] + [f"rss_{i}_db" for i in ids] + [f"snr_{i}_db" for i in ids]
    return cols + (["point"] if with_point else [])


def format_row(values) -> str:
    return ",".join("" if (v is None or (isinstance(v, float) and math.isnan(v))) else
                    (str(v) if isinstance(v, (int, np.integer)) else f"{v:.6g}") for v in values)


def read_rss_csv(path: str | Path, ids) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Times (K,), RSS (K, N) and SNR (K, N) or None; NaN where a reading is missing."""
    path = Path(path)
    if not path.is_file():
        raise HippolocError("RSS file not found", path)
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise HippolocError("RSS file is empty (expected a header)", path)
    header = [h.strip() for h in rows[0]]
    need = ["t_s"] + [f"rss_{i}_db" for i in ids]
    missing = [c for c in need if c not in header]
    if missing:
        raise HippolocError(f"header lacks column(s) {', '.join(missing)}", path)
    unknown = [h for h in header if h.startswith("rss_") and h[4:-3] not in ids]
    if unknown:
        raise HippolocError(f"column {unknown[0]} names a beacon the tank does not have", path)
    has_snr = all(f"snr_{i}_db" in header for i in ids)
    cols = need + ([f"snr_{i}_db" for i in ids] if has_snr else [])
    pos = [header.index(c) for c in cols]
    out = np.full((len(rows) - 1, len(cols)), np.nan)
    n = 0
    for lineno, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        if len(row) != len(header):
            raise HippolocError(f"line {lineno}: {len(row)} fields, header has {len(header)}", path)
        for j, (c, p) in enumerate(zip(cols, pos)):
            text = row[p].strip()
            if text == "" and c != "t_s":
                continue
            try:
                v = float(text)
            except ValueError:
                raise HippolocError(f"line {lineno}: {c} is {text!r}, not a number", path) from None
            if not math.isfinite(v):
                raise HippolocError(f"line {lineno}: {c} is {text}; leave a missing reading empty", path)
            out[n, j] = v
        n += 1
    out = out[:n]
    if n == 0:
        raise HippolocError("RSS file has no readings", path)
    if np.any(np.diff(out[:, 0]) < 0):
        raise HippolocError(f"line {int(np.flatnonzero(np.diff(out[:, 0]) < 0)[0]) + 3}: t_s goes backwards", path)
    k = len(ids)
    return out[:, 0], out[:, 1:1 + k], (out[:, 1 + k:] if has_snr else None)
