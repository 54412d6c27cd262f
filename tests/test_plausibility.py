"""The plausibility table (hippoloc/plausible.py, issue 21): each range tested on both sides of
its edges and in one line naming the file and field; the inputs that hung or crashed before."""

from pathlib import Path

import pytest

from hippoloc.cli import main
from hippoloc.plausible import TABLE, check
from hippoloc.tomlcheck import ConfigValueError

from conftest import REPO

EXAMPLES = REPO / "hippoloc" / "examples"


@pytest.mark.parametrize("kind", sorted(TABLE))
def test_each_range_holds_at_its_edges(kind):
    r = TABLE[kind]
    assert check(r.hi, kind, "f") == r.hi
    if not r.lo_open:
        assert check(r.lo, kind, "f") == r.lo
    for bad in (r.hi * 1.001 + 1e-9, r.lo - abs(r.lo) * 0.001 - 1e-9, float("nan"), float("inf")):
        with pytest.raises(ConfigValueError, match=f"f: .*outside .*{r.why[:20]}"):
            check(bad, kind, "f")


def _one_line(capsys, *said):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and all(s in err[0] for s in said), err


@pytest.mark.parametrize("speed, ok", [("1e-9", False), ("0.0099", False), ("0.01", True), ("2.0", True),
                                       ("2.01", False)])
def test_a_path_speed_outside_a_vehicles_range_is_refused(tmp_path, capsys, speed, ok):
    """speed_m_s = 1e-9 ran follow for 1e9 s (a hang)."""
    from hippoloc.control.paths import load_path

    text = (EXAMPLES / "paths" / "tank-loop.toml").read_text().replace("speed_m_s = 0.3", f"speed_m_s = {speed}")
    path = tmp_path / "p.toml"
    path.write_text(text.replace('"../tank.toml"', f'"{EXAMPLES / "tank.toml"}"'))
    if ok:
        assert load_path(path).speed_m_s == float(speed)
        return
    assert main(["follow", str(path)]) == 2
    _one_line(capsys, "p.toml", "speed_m_s", "outside 0.01-2 m/s")


@pytest.mark.parametrize("line, field", [("plumes = []", "truth.plumes: empty"),
                                         ("diffusion_m2_s = 1e6", "truth.diffusion_m2_s"),
                                         ("diffusion_m2_s = 1.01", "truth.diffusion_m2_s"),
                                         ("flow_peak_m_s = 1e6", "truth.flow_peak_m_s"),
                                         ("flow_peak_m_s = 3.01", "truth.flow_peak_m_s")])
def test_a_scenario_that_hung_or_crashed_is_one_line(tmp_path, capsys, line, field):
    """plumes = [] was a traceback (max of an empty array); diffusion 1e6 m^2/s a hang (5e7
    substeps a second); a 1e6 m/s flow was taken."""
    key = line.split(" =")[0]
    lines = (EXAMPLES / "scenarios" / "advection-diffusion.toml").read_text().splitlines()
    at = next((i for i, ln in enumerate(lines) if ln.startswith(key)), None)
    if at is None:
        at = next(i for i, ln in enumerate(lines) if ln.startswith("evolve")) + 1
        lines.insert(at, line)
    else:
        lines[at] = line
    path = tmp_path / "s.toml"
    path.write_text("\n".join(lines) + "\n")
    assert main(["explore", "run", str(path)]) == 2
    _one_line(capsys, "s.toml", field)


def test_a_scenario_at_the_diffusion_edge_loads(tmp_path):
    from hippoloc.explore.scenario import load_scenario

    text = (EXAMPLES / "scenarios" / "advection-diffusion.toml").read_text()
    path = tmp_path / "s.toml"
    path.write_text(text.replace("diffusion_m2_s = 0.01", "diffusion_m2_s = 1.0"))
    assert load_scenario(path).diffusion_m2_s == 1.0


@pytest.mark.parametrize("runs", ["0", "100001", str(2 ** 70)])
def test_a_campaign_of_absurdly_many_runs_is_refused(tmp_path, capsys, runs):
    """--runs 2^70 was a hang (the campaign started)."""
    assert main(["explore", "campaign", str(EXAMPLES / "scenarios" / "thesis-table-4.1.toml"), "--runs", runs,
                 "--out", str(tmp_path / "c")]) == 2
    _one_line(capsys, f"--runs {runs}", "1-100000")
    assert not (tmp_path / "c").exists()


@pytest.mark.parametrize("value, ok", [("1e-12", False), ("0.0099", False), ("0.01", True), ("50.0", True),
                                       ("50.5", False)])
def test_an_rss_noise_below_a_receivers_resolution_is_refused(tmp_path, capsys, value, ok):
    """The tank's prior noise_sigma0_db = 1e-12 with slope 0 was a LinAlgError in replay
    (check passed it); a calibration's 1e-300 a NEES of 552."""
    text = (EXAMPLES / "tank.toml").read_text()
    assert "noise_sigma0_db = 1.0" in text
    tank = tmp_path / "tank.toml"
    tank.write_text(text.replace("noise_sigma0_db = 1.0", f"noise_sigma0_db = {value}"))
    rc = main(["check", str(tank)])
    if ok:
        assert rc == 0
        return
    assert rc == 2
    _one_line(capsys, "tank.toml", "em.prior.noise_sigma0_db", "outside 0.01-50 dB")
    cal = tmp_path / "cal.toml"
    cal.write_text((REPO / "datasets" / "em-rectangle-inside" / "true-model.toml").read_text()
                   .replace("noise_sigma0_db = 1.0", f"noise_sigma0_db = {value}"))
    assert main(["replay", str(REPO / "datasets" / "em-rectangle-inside"), "--calibration", str(cal)]) == 2
    _one_line(capsys, "cal.toml", "noise_sigma0_db", "outside 0.01-50 dB")


@pytest.mark.parametrize("old, new, field", [
    ("mass_kg = 1.47", "mass_kg = 1e-9", "rigid_body.mass_kg: 1e-09 kg is outside 0.1-500 kg"),
    ("mass_kg = 1.47", "mass_kg = 0.099", "rigid_body.mass_kg"),
    ("mass_kg = 1.47", "mass_kg = 0.28", None),                     # added mass 2.8 kg: 10 times it
    ("translation_kg = [1.11, 2.8, 2.8]", "translation_kg = [1e6, 2.8, 2.8]", "added_mass.translation_kg"),
    ("translation_kg = [1.11, 2.8, 2.8]", "translation_kg = [14.7, 2.8, 2.8]", None),        # 10 x 1.47
    ("translation_kg = [1.11, 2.8, 2.8]", "translation_kg = [14.8, 2.8, 2.8]", "added_mass.translation_kg"),
    ("inertia_kg_m2 = [2.408e-3, 10.717e-3, 10.717e-3]", "inertia_kg_m2 = [30e-3, 10.717e-3, 10.717e-3]",
     "no rigid body has these principal moments"),
    ("inertia_kg_m2 = [2.408e-3, 10.717e-3, 10.717e-3]", "inertia_kg_m2 = [21.434e-3, 10.717e-3, 10.717e-3]", None),
    ("torque_per_thrust_m = 0.01", "torque_per_thrust_m = 1e6", "thrusters.torque_per_thrust_m"),
    ("torque_per_thrust_m = 0.01", "torque_per_thrust_m = 1.0", None),
])
def test_a_vehicle_no_micro_auv_could_be_is_refused(tmp_path, capsys, old, new, field):
    """A mass of 1e-9 kg, an added mass of 1e6 kg, an inertia no rigid body has and a torque
    per thrust of 1e6 m were all taken (issue 21); the edges themselves load."""
    from hippoloc.vehicle import load_vehicle

    text = (EXAMPLES / "vehicle.toml").read_text()
    assert old in text
    path = tmp_path / "v.toml"
    path.write_text(text.replace(old, new))
    if field is None:
        load_vehicle(path)
        return
    assert main(["track", "circle", "--vehicle", str(path), "--revolutions", "0.1"]) == 2
    _one_line(capsys, "v.toml", field)


DATASETS = REPO / "datasets"


def _dataset_with(tmp_path, name, old, new):
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(DATASETS / name, ds)
    text = (ds / "dataset.toml").read_text()
    assert old in text, old
    (ds / "dataset.toml").write_text(text.replace(old, new))
    return ds


@pytest.mark.parametrize("old, new, field", [
    ("plane_depth_m = 0.5", "plane_depth_m = 100.0", "plane_depth_m: 100 m: expected within the tank's depth"),
    ("plane_depth_m = 0.5", "plane_depth_m = -0.01", "plane_depth_m"),
    ("plane_depth_m = 0.5", "plane_depth_m = 1.2", None),
])
def test_an_acoustic_plane_outside_the_tank_is_refused(tmp_path, capsys, old, new, field):
    """A plane 100 m deep in a 1.2 m tank was taken (issue 21)."""
    ds = _dataset_with(tmp_path, "acoustic-reverb-water", old, new)
    rc = main(["check", str(ds)])
    if field is None:
        assert rc == 0
        return
    assert rc == 2
    _one_line(capsys, "dataset.toml", field)


def test_a_recordings_start_a_long_way_off_is_refused(tmp_path, capsys):
    """A start_s of 1e300 put every estimate at t = 1e300 (issue 21); within 1e6 s is taken."""
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(DATASETS / "acoustic-reverb-water", ds)
    text = (ds / "dataset.toml").read_text()
    at = text.index("[audio]") + len("[audio]\n")
    (ds / "dataset.toml").write_text(text[:at] + "start_s = 1e300\n" + text[at:])
    assert main(["check", str(ds)]) == 2
    _one_line(capsys, "audio.start_s", "within 1e6 s")
    (ds / "dataset.toml").write_text(text[:at] + "start_s = 1e6\n" + text[at:])
    assert main(["check", str(ds)]) == 0


def test_a_float_wav_with_nan_samples_is_refused(tmp_path, capsys):
    """NaN samples gave burst_match nan and exit 0 (issue 21)."""
    import shutil

    import numpy as np
    import soundfile

    ds = tmp_path / "ds"
    shutil.copytree(DATASETS / "acoustic-reverb-water", ds)
    x, fs = soundfile.read(str(ds / "audio.wav"), dtype="float32")
    x[12345] = np.nan
    soundfile.write(str(ds / "audio.wav"), x, fs, subtype="FLOAT")
    assert main(["replay", str(ds), "--no-progress"]) == 2
    _one_line(capsys, "audio.wav", "frame 12345 is nan")


@pytest.mark.parametrize("speed, ok", [("343.0", False), ("1399.0", False), ("1400.0", True), ("1600.0", True),
                                       ("1601.0", False)])
def test_a_calibrated_speed_of_sound_for_the_wrong_medium_is_refused(tmp_path, capsys, speed, ok):
    """A calibrated 343 m/s (air) for a water dataset gave a 1.9 m RMSE with a generic warning."""
    cal = tmp_path / "cal.toml"
    cal.write_text(f"format_version = 1\n[acoustic]\nsound_speed_m_per_s = {speed}\n")
    rc = main(["replay", str(DATASETS / "acoustic-reverb-water"), "--calibration", str(cal), "--no-progress",
               "--summary-json", str(tmp_path / "s.json")])
    if ok:
        assert rc == 0
        return
    assert rc == 2
    _one_line(capsys, "sound_speed_m_per_s", "outside 1400-1600 m/s", "medium is water")


@pytest.mark.parametrize("argv, said", [
    (["replay", str(DATASETS / "em-rectangle-inside"), "--start-near", "nan", "1"], "--start-near nan 1"),
    (["replay", str(DATASETS / "em-rectangle-inside"), "--start-near", "5", "1"], "floor plan"),
    (["track", "circle", "--localization", "noise:1e6"], "<= 10"),
])
def test_options_no_tank_has_are_refused(capsys, argv, said):
    assert main(argv) == 2
    _one_line(capsys, said)


def test_a_number_with_underscores_in_a_csv_is_refused(tmp_path, capsys):
    """Python's float() reads 1_000 as 1000; no CSV writer means that (issue 21)."""
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(DATASETS / "em-rectangle-inside", ds)
    lines = (ds / "truth.csv").read_text().splitlines()
    lines[2] = "1_0" + lines[2][lines[2].index(","):]
    (ds / "truth.csv").write_text("\n".join(lines) + "\n")
    assert main(["check", str(ds)]) == 2
    _one_line(capsys, "truth.csv", "line 3", "'1_0', not a number")


@pytest.mark.parametrize("old, new, field", [
    ("conductivity_s_per_m = 0.06", "conductivity_s_per_m = 1e6", "water.conductivity_s_per_m"),
    ("conductivity_s_per_m = 0.06", "conductivity_s_per_m = 10.0", None),
    ("ppm_correction = 0.0", "ppm_correction = 1e6", "em.receiver.ppm_correction"),
    ("ppm_correction = 0.0", "ppm_correction = -500.0", None),
    ("measurement_rate_hz = 20.0", "measurement_rate_hz = 1e-9", "em.processing.measurement_rate_hz"),
    ("measurement_rate_hz = 20.0", "measurement_rate_hz = 0.1", None),
    ("slot_s = 0.075", "slot_s = 950400.0", "acoustic.schedule.slot_s"),
    ("burst_s = 0.03", "burst_s = 1e-9", "acoustic.schedule.burst_s"),
    ("burst_s = 0.03", "burst_s = 0.0005", None),
    ('order = ["A1", "A2", "A3", "A4"]', "order = []", "acoustic.schedule.order: 0 beacon(s)"),
    ('order = ["A1", "A2", "A3", "A4"]', 'order = ["A1"]', "a TDOA needs at least two"),
    ("altitude_m = 0.0", "altitude_m = 1e7", "geodetic.altitude_m"),
    ("altitude_m = 0.0", "altitude_m = -430.0", None),
    ("latitude_deg = 53.4609\nlongitude_deg = 9.9695", "latitude_deg = 0.0\nlongitude_deg = 0.0", "0 N 0 E is open sea"),
])
def test_check_refuses_a_tank_no_tank_has(tmp_path, capsys, old, new, field):
    """`check` passed each of these (issue 21); localize refused 0 N 0 E only later."""
    text = (EXAMPLES / "tank.toml").read_text()
    assert old in text, old
    tank = tmp_path / "tank.toml"
    tank.write_text(text.replace(old, new))
    rc = main(["check", str(tank)])
    if field is None:
        assert rc == 0, capsys.readouterr().err
        return
    assert rc == 2
    _one_line(capsys, "tank.toml", field)


def test_a_thrust_curve_of_two_coefficients_is_one_line(tmp_path, capsys):
    """studies/fuzz.py (seed 224) found it: the error's own message computed the full-speed
    thrust from three coefficients and raised a traceback."""
    text = (EXAMPLES / "vehicle.toml").read_text()
    path = tmp_path / "v.toml"
    path.write_text(text.replace("thrust_curve = [0.003313, 0.1086, -0.8576]", "thrust_curve = [0.003313, 0.1086]"))
    assert main(["track", "circle", "--vehicle", str(path), "--revolutions", "0.05"]) == 2
    _one_line(capsys, "v.toml", "thrusters.thrust_curve: 2 coefficients: expected 3")


def test_a_trajectory_above_the_water_or_outside_the_named_tank_is_refused(tmp_path, capsys):
    """A trajectory outside the tank and above the water ran with exit 0 and 5 mm RMS (issue
    21): above the water (z < 0) is refused always, outside the box when --tank names one."""
    import numpy as np

    t = np.linspace(0.0, 5.0, 11)

    def write(z, x0=1.0, underscore=False):
        path = tmp_path / "traj.csv"
        rows = [f"{a:.3f},{x0 + 0.1 * a:.3f},1.0,{z:.3f}" for a in t]
        if underscore:
            rows[3] = "1_5" + rows[3][rows[3].index(","):]
        path.write_text("t,x,y,z\n" + "\n".join(rows) + "\n")
        return path

    assert main(["track", str(write(-0.2))]) == 2
    _one_line(capsys, "traj.csv", "line 2", "above the water")
    tank = str(EXAMPLES / "tank.toml")
    assert main(["track", str(write(0.5, x0=10.0)), "--tank", tank]) == 2
    _one_line(capsys, "traj.csv", "outside the tank box")
    assert main(["track", str(write(0.5, underscore=True))]) == 2
    _one_line(capsys, "traj.csv", "not a number")
    assert main(["track", str(write(0.5)), "--tank", tank]) == 0           # inside: runs
    assert main(["track", str(write(0.0))]) == 0                           # at the surface: taken


def test_every_kind_of_the_table_is_documented():
    doc = (Path(__file__).resolve().parents[1] / "docs" / "plausibility.md").read_text()
    rows = {line.split("|")[1].strip() for line in doc.splitlines() if line.startswith("| ")}
    named = {k.strip() for row in rows for k in row.split(",")}
    assert set(TABLE) <= named, f"kinds of hippoloc/plausible.py missing from docs/plausibility.md: {set(TABLE) - named}"
