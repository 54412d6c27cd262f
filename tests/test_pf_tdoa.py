"""The particle filter on TDOAs (issue 11): it used to collapse (hundreds of resets, 1e-27 m^2
covariances, a LinAlgError from the summary)."""

import dataclasses
from pathlib import Path

import numpy as np

from foreign.acoustic import make_recording
from hippoloc.dataset import load_dataset
from hippoloc.localization.replay import replay, summarize

BUNDLED = Path(__file__).resolve().parents[1] / "datasets" / "acoustic-reverb-water"


def test_pf_on_tdoas_stays_within_1_5x_the_ekf():
    ds = load_dataset(BUNDLED)
    ekf = summarize(replay(ds, "ekf"), ds.truth())
    pf = summarize(replay(ds, "pf", seed=3), ds.truth())
    assert pf["rmse_m"] <= 1.5 * ekf["rmse_m"], (pf["rmse_m"], ekf["rmse_m"])
    assert pf["filter_restarts"] <= 2, pf


def test_pf_on_an_independent_gapless_recording(tmp_path):
    make_recording(tmp_path, duration_s=10.0, seed=5)
    from hippoloc.acoustic.tdoa import TdoaSettings

    ds = load_dataset(tmp_path)
    st = TdoaSettings(mode="xcorr")
    ekf = summarize(replay(ds, "ekf", tdoa_settings=st, start_near=(0.8, 0.8)), ds.truth())
    pf = summarize(replay(ds, "pf", tdoa_settings=st, start_near=(0.8, 0.8), seed=1), ds.truth())
    assert pf["rmse_m"] <= 1.5 * max(ekf["rmse_m"], 0.005), (pf["rmse_m"], ekf["rmse_m"])


def test_a_singular_covariance_does_not_crash_the_summary():
    ds = load_dataset(BUNDLED)
    r = replay(ds, "ekf")
    r.estimates = [dataclasses.replace(e, P=np.zeros_like(e.P)) for e in r.estimates]
    r.estimates[-1] = dataclasses.replace(r.estimates[-1], P=np.full_like(r.estimates[-1].P, np.nan))
    s = summarize(r, ds.truth())
    assert s["within_2sigma"] < 0.05 and np.isfinite(s["rmse_m"])
