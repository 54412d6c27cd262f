"""The rehearsal's synthesized sensors (em/synthesizer.py, acoustic/synthesizer.py) read back by
hippoloc's own chains: what they make is what the tank's beacons would give at the true position
(offline, from their blocks; no real-time pacing)."""

import numpy as np
import soundfile

from hippoloc.acoustic.synthesizer import SynthesizedInputStream
from hippoloc.config import example_tank_path, load_tank_config
from hippoloc.dataset import load_dataset
from hippoloc.em.model import RssModel
from hippoloc.em.rss import RssExtractor
from hippoloc.em.simulate import synthesize_burst
from hippoloc.em.synthesizer import SynthesizedRtlSdr
from hippoloc.iq.blocks import IQBlock
from hippoloc.localization.replay import replay, summarize
from hippoloc.recording.manifest import write_live_manifest


def test_the_synthesized_dongle_reads_back_as_simulate_em_makes_it():
    """The fast synthesizer (precomputed phasors, a noise bank) and simulate's synthesize_burst
    give the same RSS through the extractor, at levels 20 dB apart."""
    tank = load_tank_config(example_tank_path())
    dongle = SynthesizedRtlSdr(tank, lambda: None, np.random.default_rng(0))
    ex = RssExtractor(tank.em)
    m = ex.block_samples(dongle.fs)
    fc = tank.em.receiver.center_frequency_hz
    rss = np.array([-20.0, -27.0, -33.0, -41.0])
    fast = [ex.process(IQBlock(0.05 * k, dongle.fs, fc, dongle._block(rss, m))).rss_db for k in range(6)]
    slow = [ex.process(IQBlock(0.05 * k, dongle.fs, fc, synthesize_burst(rss, dongle.offsets_hz, dongle.fs, m,
                                                                         np.random.default_rng(k), -50.0,
                                                                         0.01 + 0.005j))).rss_db for k in range(6)]
    assert np.allclose(np.mean(fast, 0), rss, atol=0.05) and np.allclose(np.mean(fast, 0), np.mean(slow, 0), atol=0.05)


def test_the_synthesized_dongle_follows_the_position_and_unplugs():
    tank = load_tank_config(example_tank_path())
    p = {"x": np.array([1.0, 1.0, 0.5])}
    t = {"now": 0.0}
    dongle = SynthesizedRtlSdr(tank, lambda: p["x"], np.random.default_rng(1), unplug_after_s=1.0,
                               clock=lambda: t["now"])
    model = RssModel.from_config(tank.em, tank.water, dims=3)
    ex = RssExtractor(tank.em)
    n = 2 * ex.block_samples(dongle.fs)
    fc = tank.em.receiver.center_frequency_hz
    def read():
        t["now"] += n / 2 / dongle.fs                 # a virtual clock as fast as the reads: no sleep
        return dongle.read_bytes(n)

    for where in ([1.0, 1.0, 0.5], [3.0, 1.5, 0.5]):
        p["x"] = np.array(where)
        got = np.mean([ex.process(IQBlock(0.0, dongle.fs, fc, read())).rss_db for _ in range(8)], 0)
        heard = np.isfinite(got)                      # a beacon far below the noise is not
        assert heard.sum() >= 3, got
        assert np.allclose(got[heard], model.h(p["x"])[heard],
                           atol=3 * model.sigma(p["x"]).max() / np.sqrt(8)), (where, got)
    t["now"] = 1.0
    try:
        dongle.read_bytes(n)
        raise AssertionError("an unplugged dongle read")
    except OSError:
        pass
    try:
        dongle.open()
        raise AssertionError("an unplugged dongle opened")
    except OSError:
        pass


def test_the_synthesized_microphone_replays_to_its_position_and_drift(tmp_path):
    """4 s of the synthesized schedule at a fixed point, written as a recording and replayed
    blind (schedule, first beacon, drift found): the position to 1 cm, the drift to 2 ppm."""
    tank_path = example_tank_path()
    tank = load_tank_config(tank_path)
    truth = np.array([1.2, 0.9, 0.5])
    mic = SynthesizedInputStream(tank, lambda: truth, np.random.default_rng(2), None, 2048, drift_ppm=10.0)
    x = np.concatenate([mic._block(k * 2048) for k in range(int(4.0 * mic.fs / 2048))])[:, 0]
    assert 0.05 < np.abs(x).max() < 1.0                # a sound card's range, not clipped
    soundfile.write(str(tmp_path / "audio.wav"), x, int(mic.fs), subtype="FLOAT")
    write_live_manifest(tmp_path, tank_path, tank, False, mic.fs, float(truth[2]))
    ds = load_dataset(tmp_path)
    r = replay(ds, start_near=tuple(truth[:2]), process="constant_velocity")
    s = summarize(r, None)
    assert s["tdoas"] > 40 and s["tdoas_poor"] == 0, s
    assert np.linalg.norm(r.estimates[-1].x - truth[:2]) < 0.01, r.estimates[-1].x
    assert abs(s["clock_drift_ppm"] - 10.0) < 2.0, s["clock_drift_ppm"]


def test_the_synthesized_microphone_needs_the_beacons_burst():
    """A schedule whose burst is to be learned gives the synthesizer nothing to send: one line."""
    import dataclasses

    import pytest

    from hippoloc.errors import HippolocError

    tank = load_tank_config(example_tank_path())
    sched = dataclasses.replace(tank.acoustic.schedule, burst="learned")
    tank = dataclasses.replace(tank, acoustic=dataclasses.replace(tank.acoustic, schedule=sched))
    with pytest.raises(HippolocError, match="burst is to be learned"):
        SynthesizedInputStream(tank, lambda: None, np.random.default_rng(0), None, 2048)
