"""Strict CSV input (ground truth, depth) and atomic CSV output (estimates)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from .atomic import atomic_path
from .errors import HippolocError


def read_csv_rows(path: Path, what: str) -> list[list[str]]:
    """Every row of a CSV file, or one error naming the file: missing, not UTF-8, not CSV (a
    field over the csv module's limit, a NUL byte), unreadable."""
    if not path.is_file():
        raise HippolocError(f"{what} file not found", path)
    try:
        with open(path, newline="") as f:
            return list(csv.reader(f))
    except UnicodeDecodeError:
        raise HippolocError(f"{what}: not UTF-8 text", path) from None
    except csv.Error as exc:          # e.g. a field over the csv module's size limit
        raise HippolocError(f"{what}: not a readable CSV ({exc})", path) from None
    except PermissionError as exc:
        raise HippolocError(f"cannot read the {what}: {exc.strerror}", path) from None


def read_numeric_csv(path: str | Path, columns: list[str], what: str = "CSV",
                     may_be_empty=(), nonfinite_hint: str = "expected a finite number",
                     ranges: dict | None = None) -> dict[str, np.ndarray]:
    """Read the named columns of a CSV with a header line; every value must be a finite number
    (an empty field in a column of ``may_be_empty`` is NaN, a missing value) within its
    ``ranges[column]`` = (low, high, why) if given, and ``t_s`` (if present) must increase
    strictly (two readings at one time are a broken log). Errors name the file, line and
    column."""
    ranges = ranges or {}
    path = Path(path)
    rows = read_csv_rows(path, what)
    if not rows:
        raise HippolocError(f"{what}: empty file (expected a header {','.join(columns)})", path)
    header = [h.strip() for h in rows[0]]
    missing = [c for c in columns if c not in header]
    if missing:
        raise HippolocError(f"{what}: header lacks column(s) {', '.join(missing)} "
                            f"(expected {','.join(columns)})", path)
    pos = [header.index(c) for c in columns]
    data = np.empty((len(rows) - 1, len(columns)))
    n = 0
    for lineno, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise HippolocError(f"line {lineno}: {len(row)} fields, header has {len(header)}", path)
        for j, (c, p) in enumerate(zip(columns, pos)):
            text = row[p].strip()
            if text == "" and c in may_be_empty:
                data[n, j] = np.nan
                continue
            try:
                if "_" in text:
                    raise ValueError   # Python reads 1_000 as 1000; no CSV writer means that
                v = float(text)
            except ValueError:
                raise HippolocError(f"line {lineno}: {c} is {text!r}, not a number", path) from None
            if not math.isfinite(v):
                raise HippolocError(f"line {lineno}: {c} is {text}, {nonfinite_hint}", path)
            if c in ranges and not ranges[c][0] <= v <= ranges[c][1]:
                lo, hi, why = ranges[c]
                raise HippolocError(f"line {lineno}: {c} is {text}, outside {lo:g} to {hi:g} ({why})", path)
            data[n, j] = v
        n += 1
    data = data[:n]
    if n == 0:
        raise HippolocError(f"{what}: no data rows", path)
    if "t_s" in columns:
        t = data[:, columns.index("t_s")]
        bad = np.flatnonzero(np.diff(t) <= 0)
        if bad.size:
            how = "goes backwards" if t[bad[0] + 1] < t[bad[0]] else "repeats the line before's time"
            raise HippolocError(f"line {bad[0] + 3}: t_s {how}", path)
    return {c: data[:, j].copy() for j, c in enumerate(columns)}


def write_csv_atomic(path: str | Path, header: list[str], rows: np.ndarray, fmt: str = "%.6f") -> None:
    """Write a numeric table; NaN is written as an empty field (a missing value)."""
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as f:
            f.write(",".join(header) + "\n")
            for row in np.asarray(rows, float):
                f.write(",".join("" if math.isnan(v) else fmt % v for v in row) + "\n")


ESTIMATE_COLUMNS = ["t_s", "x_m", "y_m", "z_m", "pxx_m2", "pxy_m2", "pxz_m2", "pyy_m2", "pyz_m2", "pzz_m2",
                    "hpl_m", "integrity"]


def tank_frame(x, P, plane_z_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """States x (K, dims) and covariances (K, dims, dims) as tank-frame positions (K, 3) and 3x3
    covariances: a 2-D state sits at depth ``plane_z_m``, with zero variance in z."""
    x = np.atleast_2d(np.asarray(x, float))
    k, d = x.shape
    p3 = x if d == 3 else np.column_stack([x, np.full(k, plane_z_m)])
    P3 = np.zeros((k, 3, 3))
    P3[:, :d, :d] = np.asarray(P, float).reshape(k, d, d)
    return p3, P3


def estimate_rows(t_s, p3: np.ndarray, P3: np.ndarray) -> np.ndarray:
    """Rows (K, 10) of the estimates CSV: time, position, upper triangle of the covariance."""
    iu = np.triu_indices(3)
    return np.column_stack([np.atleast_1d(t_s), p3, P3[:, iu[0], iu[1]]])


def estimate_line(row, hpl_m: float, state: str) -> str:
    """One line of the estimates CSV: a row of ``estimate_rows``, the horizontal protection
    level (inf where none can be given) and the integrity state (ok / degraded / lost)."""
    return ",".join(f"{v:.7g}" for v in row) + f",{hpl_m:.7g},{state}"


def write_estimates(path: str | Path, rows: np.ndarray, hpl_m, states) -> None:
    """Estimates CSV from ``estimate_rows`` with each estimate's protection level and
    integrity state, written atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as f:
            f.write(",".join(ESTIMATE_COLUMNS) + "\n")
            for row, h, st in zip(np.asarray(rows, float), hpl_m, states):
                f.write(estimate_line(row, float(h), st) + "\n")
