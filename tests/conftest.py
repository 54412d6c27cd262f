import shutil
from pathlib import Path

import pytest

from hippoloc.em.simulate import EMSimSettings, example_tank_path, simulate_em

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
