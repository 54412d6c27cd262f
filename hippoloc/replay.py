"""Replay a recorded or simulated dataset: extraction, estimation, summary against truth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from .dataset import Dataset
from .calibration.file import load_calibration
from .em.model import RssModel
from .em.rss import RssExtractor
from .errors import HippolocError
from .estimation.depth import DepthModel
from .pipeline import Counters, EMLocalizer, Estimate

WARMUP_S = 1.0  # estimates before this time after the first one are left out of the error figures


@dataclass
class ReplayResult:
    estimates: list[Estimate]
    counters: Counters
    model: RssModel
    duration_s: float
    clipped_readings: int
    depth_sigma_m: float | None = None   # set when depth was fused (3-D)

    def arrays(self):
        t = np.array([e.t_s for e in self.estimates])
        x = np.array([e.x for e in self.estimates])
        P = np.array([e.P for e in self.estimates])
        return t, x, P


def build_model(ds: Dataset, dims: int | None, calibration_path=None) -> RssModel:
    dims = dims or ds.dimensions
    plane = ds.plane_depth_m
    if dims == 2 and plane is None:
        raise HippolocError("2-D estimation needs estimation.plane_depth_m in the manifest", ds.manifest_path)
    cal_path = calibration_path or ds.calibration_path
    cal = load_calibration(cal_path) if cal_path else None
    return RssModel.from_config(ds.tank.em, ds.tank.water, cal, dims=dims, plane_z_m=plane,
                                calibration_path=cal_path)


def iter_readings(ds: Dataset, progress=None):
    """(t_s, rss_db, clipped_fraction) per reading: extracted from the I/Q, or read from the
    dataset's RSS file; and a function giving the recording's duration once iterated."""
    if ds.iq is None:
        t, rss, _ = ds.rss()
        span = float(t[-1] - t[0]) + (float(np.median(np.diff(t))) if t.size > 1 else 0.0)
        return ((float(a), b, 0.0) for a, b in zip(t, rss)), (lambda: span)
    rec = ds.iq.open()
    extractor = RssExtractor(ds.tank.em)
    block = extractor.block_samples(rec.sample_rate_hz)
    total = rec.count_blocks(block)

    def gen():
        for k, blk in enumerate(rec.iter_blocks(block)):
            reading = extractor.process(blk)
            if progress:
                progress(k + 1, total)
            if reading is not None:
                yield reading.t_s, reading.rss_db, reading.clipped_fraction

    return gen(), (lambda: rec.duration_s)


def replay(ds: Dataset, method: str = "ekf", dims: int | None = None, calibration_path=None,
           q_m2_per_s: float = 0.01, n_particles: int = 2000, seed: int = 0,
           progress=None) -> ReplayResult:
    model = build_model(ds, dims, calibration_path)
    size = np.asarray(ds.tank.tank.size_m)
    low, high = np.zeros(model.dims), size[: model.dims]
    depth_model = DepthModel(ds.depth_sigma_m) if ds.depth_path is not None else None
    loc = EMLocalizer(model, low, high, method, q_m2_per_s, n_particles, seed, depth_model)
    depth = ds.depth()          # read (and so checked) even when a 2-D replay does not use it
    if model.dims != 3:
        depth = None
    depth_i = 0
    estimates, clipped = [], 0
    readings, duration_s = iter_readings(ds, progress)
    for t_s, rss_db, clip in readings:
        clipped += int(clip > 1e-3)
        if depth is not None:   # fuse depth samples that came before this reading
            while depth_i < depth["t_s"].size and depth["t_s"][depth_i] <= t_s:
                loc.add_depth(depth["t_s"][depth_i], depth["depth_m"][depth_i])
                depth_i += 1
        est = loc.add_rss(t_s, rss_db)
        if est is not None:
            estimates.append(est)
    if loc.counters.readings == 0:
        raise HippolocError("empty recording: no block long enough for one RSS reading",
                            ds.iq.path if ds.iq else ds.rss_path)
    duration_s = duration_s()
    return ReplayResult(estimates, loc.counters, model, duration_s, clipped,
                        ds.depth_sigma_m if depth is not None else None)


def summarize(result: ReplayResult, truth: dict | None) -> dict:
    """Figures of a replay; against ground truth when present (docs/replay.md)."""
    c = result.counters
    s = {
        "readings": c.readings,
        "readings_used": c.readings_used,
        "update_rate_hz": c.readings_used / result.duration_s if result.duration_s > 0 else 0.0,
        "beacon_readings": c.beacon_readings,
        "rejected_missing": c.missing,
        "rejected_gated": c.gated,
        "filter_restarts": c.restarts,
        "clipped_readings": result.clipped_readings,
    }
    if truth is None or not result.estimates:
        return s
    t, x, P = result.arrays()
    keep = t >= t[0] + WARMUP_S
    t, x, P = t[keep], x[keep], P[keep]
    if t.size == 0:
        return s
    d = result.model.dims
    true = np.column_stack([np.interp(t, truth["t_s"], truth[c]) for c in ("x_m", "y_m", "z_m")])[:, :d]
    err = x - true
    dist = np.linalg.norm(err, axis=1)
    nees = np.einsum("ki,ki->k", err, np.linalg.solve(P, err[..., None])[..., 0])
    fisher = result.model.fisher(true)
    if result.depth_sigma_m is not None:
        fisher[:, 2, 2] += result.depth_sigma_m**-2   # the depth sensor's information on z
    crlb = np.linalg.pinv(fisher)
    s.update({
        "rmse_m": float(np.sqrt(np.mean(dist**2))),
        "median_m": float(np.median(dist)),
        "p95_m": float(np.percentile(dist, 95)),
        "crlb_rms_m": float(np.sqrt(np.mean(np.trace(crlb, axis1=1, axis2=2)))),
        # Share of time the truth is inside the 2-sigma ellipse (Mahalanobis distance <= 2);
        # for a consistent filter that is chi2(dims).cdf(4): 0.865 in 2-D, 0.739 in 3-D.
        "within_2sigma": float(np.mean(nees <= 4.0)),
        "within_2sigma_expected": float(chi2.cdf(4.0, d)),
        "nees_mean": float(np.mean(nees)),
        "dims": d,
    })
    return s
