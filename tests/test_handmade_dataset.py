"""A dataset written by hand as docs/dataset-format.md describes it: a raw rtl_sdr .cu8 file,
a tank config, a ground-truth CSV and a manifest."""

import tracemalloc

import numpy as np

from hippoloc.calibration.file import write_calibration
from hippoloc.config import load_tank_config
from hippoloc.dataset import load_dataset
from hippoloc.em.model import RssModel
from hippoloc.em.simulate import EMSimSettings, synthesize_burst, true_range_model
from hippoloc.estimation.crlb import crlb_map, crlb_path, crlb_point
from hippoloc.iq import open_cu8
from hippoloc.localization.replay import replay, summarize

MANIFEST = """format_version = 1
tank = "tank.toml"
calibration = "cal.toml"

[iq]
path = "capture.cu8"
sample_rate_hz = 2.048e6
center_frequency_hz = 433.75e6

[ground_truth]
path = "truth.csv"

[estimation]
dimensions = 2
plane_depth_m = 0.4
"""


def test_raw_cu8_dataset_replays(tmp_path, example_tank, tank_text):
    tank = load_tank_config(example_tank)
    rng = np.random.default_rng(11)
    cal = true_range_model(tank, EMSimSettings(), rng)
    model = RssModel.from_config(tank.em, tank.water, cal, dims=2, plane_z_m=0.4)
    truth = np.array([2.2, 1.0])
    fs, fc = 2.048e6, 433.75e6
    offsets = np.array([b.frequency_hz for b in tank.em.beacons]) - fc + 5e3
    n_block = 102400                                  # one reading at the configured 20 Hz
    with open(tmp_path / "capture.cu8", "wb") as f:   # 2 s continuous, as rtl_sdr writes it
        for _ in range(40):
            f.write(synthesize_burst(model.sample(truth, rng), offsets, fs, n_block, rng, -50.0, 0j).tobytes())
    (tmp_path / "tank.toml").write_text(tank_text)
    write_calibration(tmp_path / "cal.toml", cal)
    (tmp_path / "truth.csv").write_text(f"t_s,x_m,y_m,z_m\n0,{truth[0]},{truth[1]},0.4\n2,{truth[0]},{truth[1]},0.4\n")
    (tmp_path / "dataset.toml").write_text(MANIFEST)
    ds = load_dataset(tmp_path)
    s = summarize(replay(ds, "ekf", q_m2_per_s=1e-4), ds.truth())
    assert s["readings"] == 40
    assert abs(s["update_rate_hz"] - 20.0) < 0.01
    assert s["rmse_m"] < 0.05, s


def test_reading_a_large_recording_uses_bounded_memory(tmp_path):
    path = tmp_path / "big.cu8"
    with open(path, "wb") as f:
        f.truncate(128 * 2**20)                      # 64 Mi samples (sparse file)
    rec = open_cu8(path, 2.048e6, 433.75e6)
    tracemalloc.start()
    n = sum(b.n_samples for b in rec.iter_blocks(102400))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert n == 64 * 2**20
    assert peak < 2 * 2 * 102400 + 2**20, peak      # about one block, never the file


def test_crlb_point_path_and_map(example_tank):
    tank = load_tank_config(example_tank)
    model = RssModel.from_config(tank.em, tank.water, dims=2, plane_z_m=0.4)
    inside, outside = np.array([2.0, 1.2]), np.array([0.2, 0.2])
    np.testing.assert_allclose(crlb_point(model, inside), np.linalg.inv(model.fisher(inside)))
    path = crlb_path(model, np.array([inside, outside]))
    assert np.trace(path[1]) > 4 * np.trace(path[0])
    xs, ys, m = crlb_map(model, (4.0, 2.4), 0.1)
    assert m.shape == (xs.size, ys.size)
    assert m[np.argmin(abs(xs - 2.0)), np.argmin(abs(ys - 1.2))] < m[0, 0]
