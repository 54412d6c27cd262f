"""The EM range-model calibration file (docs/calibration-format.md), format version 1.

One table per beacon with the URSM parameters (eq. 3.18) and the range-dependent noise model
sigma(R) = noise_sigma0_db + noise_slope_db_per_m * R.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import tomli_w

from ..atomic import write_text_atomic
from ..config import tuner_gain_problem
from ..errors import HippolocError
from ..tomlcheck import TableReader, load_toml

FORMAT_VERSION = 1


@dataclass(frozen=True)
class BeaconRangeModel:
    id: str
    alpha_np_per_m: float
    gamma_db: float
    noise_sigma0_db: float
    noise_slope_db_per_m: float = 0.0

    def __post_init__(self):
        # what a tank and a dongle can give: attenuation up to 100 Np/m (sea water at 433 MHz is
        # tens), Gamma within the dBFS an 8-bit receiver reports, noise up to 50 dB
        if not 0 <= self.alpha_np_per_m <= 100:
            raise ValueError(f"alpha_np_per_m must be from 0 to 100, got {self.alpha_np_per_m:g}")
        from ..plausible import check

        check(self.gamma_db, "rss_gamma", "gamma_db")
        check(self.noise_sigma0_db, "rss_noise_sigma", "noise_sigma0_db")
        check(self.noise_slope_db_per_m, "rss_noise_slope", "noise_slope_db_per_m")


@dataclass(frozen=True)
class RangeCalibration:
    """A tank's calibration: the EM range model per beacon and, optionally, the measured speed
    of sound for the acoustic chain."""

    beacons: tuple[BeaconRangeModel, ...]
    provenance: dict = field(default_factory=dict, compare=False)
    sound_speed_m_per_s: float | None = None
    sound_speed_se_m_per_s: float | None = None
    receiver_gain_db: float | None = None      # the tuner gain the EM data was recorded at

    def at_gain(self, gain_db: float, path: Path | None = None) -> "RangeCalibration":
        """The calibration for readings made at another receiver gain: Gamma (dB full scale)
        moves by the difference of the tuner steps actually set (em.tuner); without a recorded
        gain the calibration is taken as it is."""
        from dataclasses import replace

        from hippoloc.em.tuner import tuner_gain_db

        if self.receiver_gain_db is None or not self.beacons:
            return self
        try:
            delta = (tuner_gain_db(gain_db, what="the recording's gain")
                     - tuner_gain_db(self.receiver_gain_db, what="the calibration's receiver_gain_db"))
        except HippolocError as exc:
            raise HippolocError(str(exc), path) from None
        if delta == 0:
            return self
        return replace(self, beacons=tuple(replace(b, gamma_db=b.gamma_db + delta) for b in self.beacons),
                       receiver_gain_db=gain_db)

    def for_ids(self, ids, path: Path | None = None) -> tuple[BeaconRangeModel, ...]:
        """The beacon models in the order of ``ids``; a missing beacon is an error."""
        if not self.beacons:
            raise HippolocError("the calibration has no EM range model ([[beacons]])", path)
        by_id = {b.id: b for b in self.beacons}
        unknown = [b for b in by_id if b not in ids]
        if unknown:
            raise HippolocError(f"unknown beacon id(s) {', '.join(unknown)} (the tank has "
                                f"{', '.join(ids)})", path)
        missing = [i for i in ids if i not in by_id]
        if missing:
            raise HippolocError(f"no calibration for beacon(s) {', '.join(missing)}", path)
        return tuple(by_id[i] for i in ids)


def load_calibration(path: str | Path) -> RangeCalibration:
    path = Path(path)
    top = TableReader(load_toml(path, "calibration file"), path)
    top.check_version(FORMAT_VERSION)
    prov = top.table("provenance", required=False)
    provenance = dict(prov.data) if prov is not None else {}
    speed = speed_se = None
    ac = top.table("acoustic", required=False)
    if ac is not None:
        speed = ac.get("sound_speed_m_per_s", "float")
        speed_se = ac.get("sound_speed_se_m_per_s", "float", None)
        ac.get("formula_sound_speed_m_per_s", "float", None)
        if not 100 < speed < 2500:
            raise ac.error("sound_speed_m_per_s", f"{speed} m/s is not a speed of sound in air or water")
        ac.finish()
    gain = top.get("receiver_gain_db", "float", None)
    if gain is not None and tuner_gain_problem(gain):
        raise top.error("receiver_gain_db", tuner_gain_problem(gain))
    beacons = []
    seen = set()
    for b in top.tables("beacons", required=speed is None):
        bid = b.get("id", "str")
        if bid in seen:
            raise b.error("id", f"duplicate beacon id {bid!r}")
        seen.add(bid)
        try:
            beacons.append(BeaconRangeModel(
                id=bid,
                alpha_np_per_m=b.get("alpha_np_per_m", "float"),
                gamma_db=b.get("gamma_db", "float"),
                noise_sigma0_db=b.get("noise_sigma0_db", "float"),
                noise_slope_db_per_m=b.get("noise_slope_db_per_m", "float", 0.0),
            ))
        except ValueError as exc:
            raise HippolocError(f"{b.where}: {exc}", path) from None
        # Fit statistics (standard errors etc.) may be recorded beside the parameters.
        for k in list(b.data):
            if k.startswith("fit_"):
                b._used.add(k)
        b.finish()
    top.finish()
    if not beacons and speed is None:
        raise HippolocError("no [[beacons]] in calibration file", path)
    return RangeCalibration(tuple(beacons), provenance, speed, speed_se, gain)


def calibration_to_toml(cal: RangeCalibration, extra: dict[str, dict] | None = None) -> str:
    """TOML text for ``cal``; ``extra[id]`` adds ``fit_*`` statistics to a beacon's table."""
    doc: dict = {"format_version": FORMAT_VERSION}
    if cal.receiver_gain_db is not None:
        doc["receiver_gain_db"] = cal.receiver_gain_db
    if cal.provenance:
        doc["provenance"] = dict(cal.provenance)
    if cal.sound_speed_m_per_s is not None:
        doc["acoustic"] = {"sound_speed_m_per_s": cal.sound_speed_m_per_s}
        if cal.sound_speed_se_m_per_s is not None:
            doc["acoustic"]["sound_speed_se_m_per_s"] = cal.sound_speed_se_m_per_s
        doc["acoustic"].update((extra or {}).get("acoustic", {}))
    doc["beacons"] = []
    for b in cal.beacons:
        table = {"id": b.id, "alpha_np_per_m": b.alpha_np_per_m, "gamma_db": b.gamma_db,
                 "noise_sigma0_db": b.noise_sigma0_db,
                 "noise_slope_db_per_m": b.noise_slope_db_per_m}
        table.update({f"fit_{k}": v for k, v in (extra or {}).get(b.id, {}).items()})
        doc["beacons"].append(table)
    return tomli_w.dumps(doc)


def write_calibration(path: str | Path, cal: RangeCalibration, extra=None) -> None:
    write_text_atomic(path, calibration_to_toml(cal, extra))
