from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_tank_config_doc_shows_the_real_example(example_tank):
    assert example_tank.read_text() in (REPO / "docs" / "tank-config.md").read_text()


def test_readme_quickstart_commands_match_ci():
    readme = (REPO / "README.md").read_text()
    ci = (REPO / ".ci" / "run").read_text()
    test_cmd = "python3 -m venv .venv && .venv/bin/pip install -e '.[test]' && .venv/bin/python -m pytest -q -n 4"
    assert test_cmd in readme and test_cmd in ci
    assert "hippoloc replay datasets/em-rectangle-inside" in readme
    assert (REPO / "datasets" / "em-rectangle-inside" / "dataset.toml").is_file()


def test_the_all_extra_is_every_other_runtime_extra():
    import tomllib

    root = Path(__file__).resolve().parents[1]
    extras = tomllib.loads((root / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    union = {r for name, reqs in extras.items() if name not in ("all", "test") for r in reqs}
    assert set(extras["all"]) == union
