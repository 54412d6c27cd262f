"""Issue 32: figures accepted without a word although nothing they are for can work with them
(a gantry scale of 1e-300 m per count, a settle timeout of 1e12 s, a concentration variance of
1e-300, a sweep dwell of 1e-12 s, one grid point four times). Each bound is tried on both
sides: refused with one line naming the file and the field, and the value beside it taken."""

import re

import pytest

from hippoloc.calibration.sweep import load_sweep_plan
from hippoloc.config import load_tank_config
from hippoloc.errors import HippolocError
from hippoloc.explore.scenario import load_scenario

from conftest import REPO

TANK = (REPO / "hippoloc" / "examples" / "tank.toml").read_text()
SCENARIO = REPO / "hippoloc" / "examples" / "scenarios" / "thesis-table-4.1.toml"


def _tank(tmp_path, key, value):
    text = re.sub(rf"(?m)^{key} = .*$", f"{key} = {value}", TANK)
    assert text != TANK or f"{key} = {value}" in TANK
    (tmp_path / "tank.toml").write_text(text)
    return tmp_path / "tank.toml"


@pytest.mark.parametrize("key, bad, good, said", [
    ("position_scale_m", "1e-300", "1e-6", "32-bit count"),       # 1e-6 m: 2147 m reach
    ("position_scale_m", "0.01", "0.002", "coarser than settle_tolerance_m"),   # tolerance 2 mm
    ("settle_timeout_s", "1e12", "3600.0", "at most 3600 s"),
    ("response_timeout_s", "1e9", "60.0", "at most 60 s"),
])
def test_gantry_figures_are_bounded_by_what_they_are_for(tmp_path, key, bad, good, said):
    with pytest.raises(HippolocError, match=re.escape(said)) as exc:
        load_tank_config(_tank(tmp_path, key, bad))
    assert "tank.toml" in str(exc.value) and key in str(exc.value)
    assert load_tank_config(_tank(tmp_path, key, good)).gantry is not None


def _plan(tmp_path, dwell, grid):
    (tmp_path / "tank.toml").write_text(TANK)
    (tmp_path / "grid.toml").write_text(f'format_version = 1\ntank = "tank.toml"\ndwell_s = {dwell}\n'
                                        f'settle_s = 0.0\n\n[grid]\n{grid}\n')
    return tmp_path / "grid.toml"


def test_a_dwell_shorter_than_one_reading_is_refused(tmp_path):
    from hippoloc.em.rss import RssExtractor

    em = load_tank_config(REPO / "hippoloc" / "examples" / "tank.toml").em
    reading_s = RssExtractor(em).block_samples(em.receiver.sample_rate_hz) / em.receiver.sample_rate_hz
    grid = "points_m = [[1.0, 1.0], [2.0, 1.0]]"
    with pytest.raises(HippolocError, match="shorter than one RSS reading") as exc:
        load_sweep_plan(_plan(tmp_path, 1e-12, grid))
    assert "grid.toml" in str(exc.value)
    with pytest.raises(HippolocError, match="dwell_s"):
        load_sweep_plan(_plan(tmp_path, reading_s * 0.99, grid))
    assert load_sweep_plan(_plan(tmp_path, reading_s, grid)).dwell_s == reading_s


def test_one_grid_point_given_twice_is_refused(tmp_path):
    with pytest.raises(HippolocError, match=r"grid point 0 at \[1.0, 1.0\] is given 4 times") as exc:
        load_sweep_plan(_plan(tmp_path, 0.5, "points_m = [[1.0, 1.0], [1.0, 1.0], [2.0, 1.0], [1.0, 1.0], [1.0, 1.0]]"))
    assert "grid.toml" in str(exc.value)
    # points a millimetre apart are two points
    assert len(load_sweep_plan(_plan(tmp_path, 0.5, "points_m = [[1.0, 1.0], [1.001, 1.0]]")).points_xy) == 2


@pytest.mark.parametrize("key", ["concentration_var", "flow_var"])
@pytest.mark.parametrize("value, ok", [(1e-300, False), (1e-10, False), (1e-9, True)])
def test_a_measurement_variance_below_float64s_reach_is_refused(tmp_path, key, value, ok):
    text = SCENARIO.read_text()
    text2 = re.sub(rf"(?m)^{key} = .*$", f"{key} = {value!r}", text)
    assert text2 != text
    path = tmp_path / "s.toml"
    path.write_text(text2)
    if ok:
        load_scenario(path)
        return
    with pytest.raises(HippolocError, match=f"{key}.*must be >= 1e-09") as exc:
        load_scenario(path)
    assert "s.toml" in str(exc.value)


@pytest.mark.parametrize("border, ok", [(1000, False), (30, False), (29, True)])
def test_a_border_that_makes_the_lattice_too_large_is_refused(tmp_path, border, ok):
    """The dense belief's 5000 vertices count the border's rings too: 12 x 12 inside with 29
    rings is 70 x 70 = 4900, with 30 it is 72 x 72 = 5184 (issue 32: border = 1000 passed)."""
    text = SCENARIO.read_text()
    text2 = re.sub(r"(?m)^border = .*$", f"border = {border}", text)
    path = tmp_path / "s.toml"
    path.write_text(text2)
    if ok:
        assert load_scenario(path).lattice.border == border
        return
    with pytest.raises(HippolocError, match="grid.border.*vertices with its border") as exc:
        load_scenario(path)
    assert "s.toml" in str(exc.value)


@pytest.mark.parametrize("parts, refused", [(100_000, True), (33, True), (32, False)])
def test_a_toml_key_of_too_many_dotted_parts_is_refused_before_parsing(tmp_path, parts, refused):
    """The TOML reader is quadratic in a key's dotted parts (100,000 took over 90 s, issue
    32): more than 32 are refused before it runs; 32 are parsed (and then, being no key of a
    tank, refused by the strict reader for what they are)."""
    path = tmp_path / "tank.toml"
    path.write_text(TANK + "\n[extra]\n" + ".".join(["k"] * parts) + " = 1\n")
    with pytest.raises(HippolocError) as exc:
        load_tank_config(path)
    msg = str(exc.value)
    assert "tank.toml" in msg
    assert ("dotted parts (at most 32)" in msg) == refused, msg


def test_a_multiline_string_is_not_read_as_keys(tmp_path):
    """The scan skips what a multi-line string holds: dots there are text, not a key."""
    from hippoloc.tomlcheck import load_toml

    path = tmp_path / "m.toml"
    path.write_text('note = """\n' + "." * 100 + " = x\n" + '"""\nvalue = 1\n')
    assert load_toml(path)["value"] == 1


def test_a_toml_file_too_large_is_refused_before_parsing(tmp_path, monkeypatch):
    import hippoloc.tomlcheck as tomlcheck

    monkeypatch.setattr(tomlcheck, "TOML_MAX_BYTES", 1000)
    path = tmp_path / "big.toml"
    path.write_text("a = 1\n" + "# padding\n" * 99)          # 996 bytes: read
    assert tomlcheck.load_toml(path) == {"a": 1}
    path.write_text("a = 1\n" + "# padding\n" * 100)         # 1006: refused
    with pytest.raises(HippolocError, match="larger than"):
        tomlcheck.load_toml(path)
