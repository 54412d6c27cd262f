import shutil
from pathlib import Path

import pytest

from hippoloc.config import example_tank_path
from hippoloc.em.simulate import EMSimSettings, simulate_em

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def example_tank() -> Path:
    return example_tank_path()


@pytest.fixture(scope="session")
def sim_inside(tmp_path_factory) -> Path:
    return simulate_em(tmp_path_factory.mktemp("sim") / "inside", EMSimSettings("rectangle-inside", seed=3))


@pytest.fixture(scope="session")
def sim_outside(tmp_path_factory) -> Path:
    return simulate_em(tmp_path_factory.mktemp("sim") / "outside", EMSimSettings("rectangle-outside", seed=3))


@pytest.fixture
def dataset_copy(sim_inside, tmp_path) -> Path:
    """A private copy of the simulated dataset that a test may damage."""
    dst = tmp_path / "ds"
    shutil.copytree(sim_inside, dst)
    return dst


@pytest.fixture
def tank_text(example_tank) -> str:
    return example_tank.read_text()


def feed_true_positions(sim, link, origin, stop, seed: int = 0, sigma_m: float = 0.01) -> None:
    """Another client's positions (a localization that follows the vehicle): the simulated
    vehicle's truth plus ``sigma_m`` of noise at 10 Hz over ``link``, from the tank's EKF
    origin, until the event ``stop`` is set. Run it in a thread."""
    import time

    import numpy as np

    rng = np.random.default_rng(seed)
    link.wait_autopilot(5.0)
    link.ekf_origin = (origin.latitude_deg, origin.longitude_deg, origin.altitude_m)
    link.send_ekf_origin(*link.ekf_origin)
    while not stop.is_set():
        link.send_position(int(time.time() * 1e6), sim.p + sigma_m * rng.standard_normal(3),
                           np.eye(3) * sigma_m ** 2, force=True)
        time.sleep(0.1)


@pytest.fixture
def consistent_monitor():
    """An IntegrityMonitor that has seen 4 s of consistent acoustic innovations (chi-square(1)
    at 10 Hz): ok, with the level k sigma, until something else is reported to it."""
    import numpy as np

    from hippoloc.estimation.integrity import IntegrityMonitor

    mon = IntegrityMonitor()
    rng = np.random.default_rng(0)
    for k in range(40):
        mon.observe(0.1 * k, "acoustic", rng.chisquare(1, 1), [True])
    return mon
