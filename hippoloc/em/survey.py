"""What an SDR user looks at first: the readings per beacon with why each is valid or not
(``hippoloc rss``), and the band over time with the beacons' channels and search windows
(``hippoloc spectrum``). Both read the dataset's I/Q the way replay does."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..atomic import atomic_path
from ..errors import HippolocError
from .rss import CHANNEL_HALF_BINS, RssExtractor

RSS_COLUMNS = ["t_s", "beacon", "rss_db", "snr_db", "offset_hz", "valid", "reason", "power_db"]


def _iq(ds):
    if ds.iq is None:
        raise HippolocError("no I/Q in this dataset ([iq]): nothing to read RSS or a spectrum from",
                            ds.manifest_path)
    if ds.tank.em is None:
        raise HippolocError("the tank config has no [em] section: no beacons to look for", ds.manifest_path)
    return ds.iq.open()


def rss_rows(ds, progress=None):
    """(t_s, beacon id, rss_db, snr_db, offset_hz, valid, reason, power_db) per reading and
    beacon: rss_db only where the reading is valid, power_db (the channel's power as measured)
    on every row, so that a rejected reading shows what was there."""
    rec = _iq(ds)
    ex = RssExtractor(ds.tank.em)
    block = ex.block_samples(rec.sample_rate_hz)
    total = rec.count_blocks(block)
    ids = ds.tank.em.ids
    for k, blk in enumerate(rec.iter_blocks(block)):
        r = ex.process(blk)
        if progress:
            progress(k + 1, total)
        if r is None:
            continue
        for b, bid in enumerate(ids):
            yield (r.t_s, bid, float(r.rss_db[b]), float(r.snr_db[b]), float(r.offset_hz[b]),
                   r.reasons[b] == "ok", r.reasons[b], float(r.power_db[b]))


def write_rss_csv(path: Path, rows) -> dict:
    """The table as CSV (empty field for a missing RSS), atomically; counts of the reasons."""
    counts: dict = {}
    with atomic_path(Path(path)) as tmp, open(tmp, "w", newline="") as f:
        f.write(",".join(RSS_COLUMNS) + "\n")
        for t, bid, rss, snr, off, valid, reason, power in rows:
            counts[(bid, reason)] = counts.get((bid, reason), 0) + 1
            rss_s = "" if np.isnan(rss) else f"{rss:.3f}"
            # empty: no power above the floor in the channel at all (SNR minus infinity)
            snr_s = "" if not np.isfinite(snr) else f"{snr:.2f}"
            power_s = "" if not np.isfinite(power) else f"{power:.3f}"
            f.write(f"{t:.6f},{bid},{rss_s},{snr_s},{off:.1f},{int(valid)},{reason},{power_s}\n")
    return counts


def waterfall(ds, nfft: int = 1024, max_rows: int = 1500, progress=None):
    """Power (dBFS per bin) over time and frequency: one row per reading (consecutive readings
    averaged when there are more than ``max_rows``), Hann-windowed segments averaged within a
    reading. Returns (t_s (rows,), f_hz absolute (nfft,), power_db (rows, nfft))."""
    rec = _iq(ds)
    ex = RssExtractor(ds.tank.em)
    block = ex.block_samples(rec.sample_rate_hz)
    total = rec.count_blocks(block)
    group = max(1, int(np.ceil(total / max_rows)))
    win = np.hanning(nfft).astype(np.float32)
    norm = 1.0 / (nfft * float(np.sum(win.astype(np.float64) ** 2)))
    rows, times, acc, n_acc, t_acc = [], [], np.zeros(nfft), 0, 0.0
    fs = fc = None
    for k, blk in enumerate(rec.iter_blocks(block)):
        fs, fc = blk.sample_rate_hz, blk.center_frequency_hz
        n_seg = blk.n_samples // nfft
        if n_seg == 0:
            continue
        x = blk.data[: 2 * n_seg * nfft].astype(np.float32) / 127.5 - 1.0
        z = (x[0::2] + 1j * x[1::2]).reshape(n_seg, nfft) * win
        acc += (np.abs(np.fft.fft(z, axis=1)) ** 2).mean(axis=0) * norm
        t_acc += blk.t0_s + 0.5 * n_seg * nfft / fs
        n_acc += 1
        if n_acc == group:
            rows.append(acc / n_acc)
            times.append(t_acc / n_acc)
            acc, n_acc, t_acc = np.zeros(nfft), 0, 0.0
        if progress:
            progress(k + 1, total)
    if n_acc:
        rows.append(acc / n_acc)
        times.append(t_acc / n_acc)
    if not rows:
        raise HippolocError("the recording is shorter than one FFT segment", ds.iq.path)
    f = fc + np.fft.fftshift(np.fft.fftfreq(nfft, 1 / fs))
    power = 10 * np.log10(np.maximum(np.fft.fftshift(np.array(rows), axes=1), 1e-20))
    return np.array(times), f, power


def beacon_bands(ds, fs: float):
    """Per beacon: (id, nominal Hz, channel half width Hz, search window half width Hz)."""
    em = ds.tank.em
    bin_hz = fs / em.processing.fft_size
    return [(b.id, b.frequency_hz, (CHANNEL_HALF_BINS + 0.5) * bin_hz, em.processing.search_window_hz)
            for b in em.beacons]
