"""Streaming readers for SigMF (``cu8``) and raw rtl_sdr ``.cu8`` recordings.

A recording is a list of captures (contiguous runs of samples at a start time); blocks never
straddle two captures, so gaps between bursts keep correct timestamps. Data is read with plain
file reads of one block at a time, so a multi-gigabyte recording is never loaded whole.

The sigmf package parses and validates the metadata (schema, non-conforming datasets); the
samples are read here because sigmf memory-maps the whole data file and converts every sample
to complex64 on read, and RSS extraction works on the raw bytes (hippoloc.em.rss).
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import HippolocError
from .blocks import IQBlock

BYTES_PER_SAMPLE = 2  # cu8: one byte I, one byte Q


@dataclass(frozen=True)
class Capture:
    sample_start: int      # index of the first sample in the data file
    n_samples: int
    t0_s: float            # seconds from the start of the recording
    center_frequency_hz: float


@dataclass(frozen=True)
class IQRecording:
    """A cu8 data file described by its captures."""

    data_path: Path
    sample_rate_hz: float
    captures: tuple[Capture, ...]
    header_bytes: int = 0

    @property
    def n_samples(self) -> int:
        return sum(c.n_samples for c in self.captures)

    @property
    def duration_s(self) -> float:
        last = self.captures[-1]
        return last.t0_s + last.n_samples / self.sample_rate_hz

    def count_blocks(self, block_samples: int) -> int:
        return sum(-(-c.n_samples // block_samples) for c in self.captures)

    def iter_blocks(self, block_samples: int) -> Iterator[IQBlock]:
        """Yield blocks of ``block_samples`` samples (the last one of a capture may be shorter)."""
        if block_samples <= 0:
            raise ValueError("block_samples must be > 0")
        with open(self.data_path, "rb") as f:
            for cap in self.captures:
                f.seek(self.header_bytes + cap.sample_start * BYTES_PER_SAMPLE)
                done = 0
                while done < cap.n_samples:
                    n = min(block_samples, cap.n_samples - done)
                    data = np.fromfile(f, dtype=np.uint8, count=n * BYTES_PER_SAMPLE)
                    if data.size != n * BYTES_PER_SAMPLE:
                        raise HippolocError(
                            f"truncated: data ends inside capture at sample {cap.sample_start + done}",
                            self.data_path)
                    yield IQBlock(cap.t0_s + done / self.sample_rate_hz, self.sample_rate_hz,
                                  cap.center_frequency_hz, data)
                    done += n


def _sample_count(path: Path, header_bytes: int = 0) -> int:
    if not path.is_file():
        raise HippolocError("I/Q data file not found", path)
    size = os.path.getsize(path) - header_bytes
    if size % BYTES_PER_SAMPLE:
        raise HippolocError(f"truncated: {size} bytes is not a whole number of cu8 samples", path)
    if size <= 0:
        raise HippolocError("empty recording: no samples", path)
    return size // BYTES_PER_SAMPLE


def open_cu8(path: str | Path, sample_rate_hz: float, center_frequency_hz: float,
             start_s: float = 0.0) -> IQRecording:
    """A raw ``rtl_sdr`` dump: one continuous capture starting at ``start_s``."""
    path = Path(path)
    n = _sample_count(path)
    return IQRecording(path, float(sample_rate_hz), (Capture(0, n, float(start_s), float(center_frequency_hz)),))


def _parse_datetime(text: str, where: str, path: Path) -> _dt.datetime:
    try:
        t = _dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    except (ValueError, AttributeError, TypeError):
        raise HippolocError(f"{where}: core:datetime {text!r} is not an ISO-8601 time", path) from None
    if t.tzinfo is None:
        # SigMF times are UTC ("...Z"); a naive one cannot be compared with the others
        raise HippolocError(f"{where}: core:datetime {text!r} has no time zone (SigMF wants UTC, "
                            "ending in Z)", path)
    return t


def sigmf_meta_path(path: str | Path) -> Path:
    path = Path(path)
    if path.suffix == ".sigmf-data":
        return path.with_suffix(".sigmf-meta")
    if path.suffix != ".sigmf-meta":
        return path.with_name(path.name + ".sigmf-meta")
    return path


def open_sigmf(path: str | Path) -> IQRecording:
    """Open a SigMF recording (``.sigmf-meta``, its ``.sigmf-data``, or the common stem).

    Capture times: when every capture carries ``core:datetime`` the times are taken from it
    (relative to the first capture), so gaps between bursts are kept; otherwise a capture starts
    at ``core:sample_start / core:sample_rate``.
    """
    import sigmf
    from sigmf.sigmffile import get_dataset_filename_from_metadata

    meta_path = sigmf_meta_path(path)
    if not meta_path.is_file():
        raise HippolocError("SigMF metadata file not found", meta_path)
    try:
        meta = json.loads(meta_path.read_text())
    except RecursionError:
        raise HippolocError("corrupt SigMF metadata: nested too deeply", meta_path) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise HippolocError(f"corrupt SigMF metadata: not valid JSON ({exc})", meta_path) from None
    try:
        sf = sigmf.SigMFFile(metadata=meta)
        sf.validate()
    except Exception as exc:  # sigmf raises jsonschema and its own errors here
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise HippolocError(f"not valid SigMF metadata: {msg}", meta_path) from None
    glob = meta["global"]
    datatype = glob.get("core:datatype")
    if datatype != "cu8":
        raise HippolocError(
            f"core:datatype is {datatype!r}; hippoloc reads RTL-SDR recordings, datatype 'cu8'",
            meta_path)
    if glob.get("core:num_channels", 1) != 1:
        raise HippolocError("core:num_channels must be 1", meta_path)
    fs = glob.get("core:sample_rate")
    if not isinstance(fs, (int, float)) or fs <= 0:
        raise HippolocError("core:sample_rate is missing or not > 0", meta_path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            data_path = get_dataset_filename_from_metadata(meta_path, meta)
    except Exception as exc:
        raise HippolocError(str(exc), meta_path) from None
    if data_path is None:
        raise HippolocError(f"data file {meta_path.with_suffix('.sigmf-data').name} not found", meta_path)
    caps = meta.get("captures") or []
    if not caps:
        raise HippolocError("no captures", meta_path)
    header = int(caps[0].get("core:header_bytes", 0)) if glob.get("core:dataset") else 0
    total = _total_samples(glob, Path(data_path), header)
    return IQRecording(Path(data_path), float(fs), _captures(caps, fs, total, meta_path, Path(data_path)), header)


def _total_samples(glob: dict, data_path: Path, header: int) -> int:
    """The samples the data file holds: up to the last flush for a recording of hippoloc's."""
    flushed = glob.get("hippoloc:flushed_samples")
    if isinstance(flushed, int) and flushed >= 0:
        # a recording by hippoloc.recording: valid up to its last flush, whatever follows
        size = os.path.getsize(data_path) - header
        if size < flushed * BYTES_PER_SAMPLE:
            raise HippolocError(f"truncated: the metadata declares {flushed} flushed samples, "
                                f"{size // BYTES_PER_SAMPLE} are present", data_path)
        if flushed == 0:
            raise HippolocError("empty recording: no samples", data_path)
        total = flushed
    else:
        total = _sample_count(data_path, header)
    return total


def _captures(caps: list, fs: float, total: int, meta_path: Path, data_path: Path) -> tuple:
    """The captures, each with its start time: from ``core:datetime`` when every capture has
    one (gaps kept), else from the sample counts."""
    starts = [c.get("core:sample_start", 0) for c in caps]
    if starts != sorted(starts) or len(set(starts)) != len(starts):
        raise HippolocError("captures are not in increasing core:sample_start order", meta_path)
    dated = ["core:datetime" in c for c in caps]
    use_datetime = all(dated)
    if any(dated) and not use_datetime:
        # one undated capture would silently switch every time to sample counts (gaps lost)
        i = dated.index(False)
        raise HippolocError(f"captures[{i}]: core:datetime missing while other captures have one "
                            "(give it to every capture, or to none)", meta_path)
    t_first = _parse_datetime(caps[0]["core:datetime"], "captures[0]", meta_path) if use_datetime else None
    captures = []
    for i, c in enumerate(caps):
        where = f"captures[{i}]"
        start = starts[i]
        end = starts[i + 1] if i + 1 < len(caps) else total
        if start >= total:
            raise HippolocError(
                f"truncated: {where} starts at sample {start} but the data has {total} samples",
                data_path)
        if "core:frequency" not in c:
            raise HippolocError(f"{where}: core:frequency missing", meta_path)
        if use_datetime:
            t0 = (_parse_datetime(c["core:datetime"], where, meta_path) - t_first).total_seconds()
            if captures:
                prev = captures[-1]
                prev_end = prev.t0_s + prev.n_samples / fs
                # a capture cannot start before the one before it ended (1 ms of clock slack)
                if t0 < prev_end - 1e-3:
                    raise HippolocError(f"{where}: core:datetime {c['core:datetime']} is before the end "
                                        f"of captures[{i - 1}] ({prev_end - t0:.3f} s earlier): the "
                                        "captures' times are out of order", meta_path)
        else:
            t0 = start / fs
        captures.append(Capture(start, end - start, t0, float(c["core:frequency"])))
    return tuple(captures)
