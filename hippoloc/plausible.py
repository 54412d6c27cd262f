"""One table of physical plausibility (issue 21): for each kind of number a reader takes, the
range a legitimate input lies in, and why. A value outside is refused in one line naming the
field, the value and the reason (``check``), before any work: a typo (1e-9 m/s, 1e6 m^2/s,
2^70 runs) otherwise turned into a loop that never ends or a figure that means nothing.
docs/plausibility.md lists the table; readers call ``check`` with their own field name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Range:
    lo: float
    hi: float
    unit: str
    why: str
    lo_open: bool = False          # lo itself excluded
    # where a file carries it: (the fuzzer's input kind, the TOML key; a number in the key is
    # an array's index), for tests/fuzzing.py's edge cases, which are made from this table
    fields: tuple = ()


TABLE = {
    # a HippoCampus-class vehicle cruises at 0.3-1 m/s; below 1 cm/s a tank path takes hours
    # (follow's time limit is twice the path's length over its speed)
    "vehicle_speed": Range(0.01, 2.0, "m/s", "a micro underwater vehicle moves at 0.01-2 m/s",
                           fields=(("path", "speed_m_s"),)),
    # horizontal eddy diffusivity at 1-100 m scales (Okubo's diagram): ~1e-3 to 0.1 m^2/s; the
    # explicit advection-diffusion step needs D dt / h^2 <= 0.2 on its 0.1 m grid, so 1e6 m^2/s
    # meant 5e7 substeps a second (a hang); at 10 m^2/s the thesis scenario ran > 120 s, at 1
    # about a tenth of that
    "diffusion": Range(0.0, 1.0, "m^2/s", "horizontal diffusivity at a tank's or basin's scale is below 1 m^2/s",
                       fields=(("scenario", "truth.diffusion_m2_s", {"truth.evolve": True}),)),
    # tidal currents in ports reach 1-3 m/s; a micro AUV cannot work in faster water
    "flow_speed": Range(0.0, 3.0, "m/s", "currents where a micro AUV works are below 3 m/s",
                        fields=(("scenario", "truth.flow_peak_m_s"),)),
    # an RSS reading's noise at 0 m: fading and receiver noise in a tank are tenths of a dB to
    # tens; calibration's fit floors it at 0.1 dB. 1e-12 dB made the filter's innovation
    # covariance singular (LinAlgError in replay), 1e-300 a NEES of 552
    "rss_noise_sigma": Range(0.01, 50.0, "dB", "an RSS reading's noise is 0.01-50 dB",
                             fields=(("tank", "em.prior.noise_sigma0_db"), ("calibration", "beacons.0.noise_sigma0_db"))),
    # ... and its growth with range (calibration fits 0-2 dB/m in a tank); 1e6 made every
    # reading beyond a metre worthless without a word
    "rss_noise_slope": Range(0.0, 50.0, "dB/m", "an RSS reading's noise grows by at most 50 dB per metre",
                             fields=(("tank", "em.prior.noise_slope_db_per_m"),
                                     ("calibration", "beacons.0.noise_slope_db_per_m"))),
    # the range model's Gamma, in dB full scale of an 8-bit receiver (the calibration's range)
    "rss_gamma": Range(-200.0, 50.0, "dBFS", "a range model's Gamma lies within -200 to 50 dBFS",
                       fields=(("tank", "em.prior.gamma_db"), ("calibration", "beacons.0.gamma_db"))),
    # a micro underwater vehicle: the HippoCampus 1.47 kg, a BlueROV2 11 kg; grams or tonnes
    # typed as kilograms fall outside
    "vehicle_mass": Range(0.1, 500.0, "kg", "a micro underwater vehicle weighs 0.1-500 kg (grams? the unit is kg)",
                          fields=(("vehicle", "rigid_body.mass_kg"),)),
    # a propeller's drag torque over its thrust: ~0.01-0.05 m for small thrusters (the
    # HippoCampus 0.0133); 1e6 m was taken
    "torque_per_thrust": Range(0.0, 1.0, "m", "a propeller's torque per thrust is below 1 m", lo_open=True,
                               fields=(("vehicle", "thrusters.torque_per_thrust_m"),)),
    # a vehicle's damping coefficients (linear N s/m, quadratic N s^2/m^2, per axis): the
    # HippoCampus 5-17, a BlueROV2 Heavy 140-220 (Wu 2018); 1e300 overflowed the dynamics
    "damping_translation": Range(0.0, 1000.0, "(SI)", "a micro AUV's translational damping coefficients are 0-1000 N s/m or N s^2/m^2",
                                 fields=(("vehicle", "damping.quadratic_translation.0"),
                                         ("vehicle", "damping.linear_translation.1"))),
    # rotational: the HippoCampus 1e-3-7e-3, a BlueROV2 ~1.5 N m s^2/rad^2
    "damping_rotation": Range(0.0, 100.0, "(SI)", "a micro AUV's rotational damping coefficients are 0-100 N m s/rad or N m s^2/rad^2",
                              fields=(("vehicle", "damping.quadratic_rotation.2"),)),
    # a tank or basin: a 10 cm bucket to a 10 km harbour (a side of 1e300 m let beacons stand
    # at 1e300 m and overflowed every range)
    "tank_size": Range(0.1, 10000.0, "m", "a tank or basin measures 0.1 m to 10 km a side",
                       fields=(("tank", "tank.size_m.0"), ("tank", "tank.size_m.2"))),
    # the water the speed of sound is computed from (acoustic/sound_speed.py: Coppens' formula
    # holds over 0-35 degC, 0-45 PSU): fresh water freezes at 0, sea water at -1.9 degC
    "water_temperature": Range(-2.0, 40.0, "degC", "a tank's water is -2 to 40 degC",
                               fields=(("tank", "water.temperature_c"),)),
    "salinity": Range(0.0, 42.0, "PSU", "fresh water is 0 PSU, the open sea 35, the Red Sea 41",
                      fields=(("tank", "water.salinity_psu"),)),
    # the speed of sound: fresh to sea water 1400-1560 m/s over 0-40 C (UNESCO, Del Grosso);
    # air 330-355 m/s over -10-40 C. A calibrated 343 m/s for water gave a 1.9 m RMSE
    "sound_speed_water": Range(1400.0, 1600.0, "m/s", "sound in water travels at 1400-1600 m/s"),
    "sound_speed_air": Range(300.0, 370.0, "m/s", "sound in air travels at 300-370 m/s"),
    # fresh water 0.005-0.1 S/m, sea water ~5 S/m; 1e6 S/m is a metal, where no EM beacon is heard
    "water_conductivity": Range(0.0, 10.0, "S/m", "water conducts 0-10 S/m (sea water ~5)",
                                fields=(("tank", "water.conductivity_s_per_m"),)),
    # an RTL-SDR's crystal: within +-100 ppm (a TCXO dongle +-1); 1e6 ppm is no crystal
    "crystal_ppm": Range(-500.0, 500.0, "ppm", "an RTL-SDR's crystal is off by at most a few hundred ppm",
                         fields=(("tank", "em.receiver.ppm_correction"),)),
    # a tank or basin lies between the Dead Sea's shore (-430 m) and the highest towns (~5,100 m)
    "site_altitude": Range(-500.0, 6000.0, "m", "a tank or basin lies at -500 to 6000 m",
                           fields=(("tank", "geodetic.altitude_m"),)),
    # an EM reading every 10 s at the slowest (below, a moving vehicle is not localized, and
    # the block, the sample rate over this, grows to terabytes: 1e-9 Hz was taken)
    "reading_rate": Range(0.1, 1000.0, "Hz", "EM readings come at 0.1-1000 Hz",
                          fields=(("tank", "em.processing.measurement_rate_hz"),)),
    # an acoustic beacon's slot: milliseconds to seconds (an 11-day slot was taken)
    "acoustic_slot": Range(1e-3, 60.0, "s", "a beacon's slot lasts 1 ms to 60 s",
                           fields=(("tank", "acoustic.schedule.slot_s"),)),
    # its burst: at least half a millisecond (a 1 ns burst was taken: no sample of it at any
    # sound card's rate)
    "acoustic_burst": Range(5e-4, 60.0, "s", "a beacon's burst lasts at least 0.5 ms"),
    # a Monte Carlo campaign's seeds per controller (each run is seconds of CPU)
    "campaign_runs": Range(1, 100_000, "runs", "at most 1e5 seeds per controller (each run takes seconds)"),
}


def check(value: float, kind: str, field: str) -> float:
    """``value`` if it lies in TABLE[kind]; else a ConfigValueError for ``field`` (a reader
    turns it into one line naming its file)."""
    from .tomlcheck import ConfigValueError

    r = TABLE[kind]
    ok = math.isfinite(value) and (value > r.lo if r.lo_open else value >= r.lo) and value <= r.hi
    if not ok:
        raise ConfigValueError(field, f"{value:g} {r.unit} is outside {r.lo:g}-{r.hi:g} {r.unit}: {r.why}")
    return value
