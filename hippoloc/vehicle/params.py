"""Vehicle parameters (a TOML file, validated on load like the tank config).

Every figure is in SI units in the body frame (x forward, y starboard, z down). Defaults are
the HippoCampus figures of FACTS.md; ``hippoloc/examples/vehicle.toml`` documents each key and
docs/vehicle.md the model.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import HippolocError
from ..tomlcheck import ConfigValueError, TableReader, load_toml

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
GRAVITY_M_S2 = 9.81


def _positive(key: str, values, allow_zero: bool = False) -> None:
    for i, v in enumerate(np.atleast_1d(values)):
        if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
            raise ConfigValueError(key, f"element {i} is {v}: expected a finite number "
                                        f"{'>= 0' if allow_zero else '> 0'}")


@dataclass(frozen=True)
class VehicleParams:
    """Rigid body, hydrodynamics and thrusters of one vehicle (thesis eqs. 2.1-2.10).

    Damping is ``D(nu) = diag(linear) + diag(quadratic * |nu|)`` per axis: the thesis'
    linearised form (eq. 2.10) is ``quadratic = 0``, the published HippoCampus coefficients
    are quadratic. ``added_mass_coriolis = False`` drops C_A (the realistic RHSC scenario's
    controller model)."""

    name: str = "hippocampus"
    mass_kg: float = 1.47
    inertia_kg_m2: tuple = (2.408e-3, 10.717e-3, 10.717e-3)
    buoyancy_offset: float = 0.0           # (B - W) / W: > 0 floats up
    added_mass_translation_kg: tuple = (1.11, 2.8, 2.8)
    added_mass_rotation_kg_m2: tuple = (4.51e-3, 16.3e-3, 16.3e-3)
    damping_linear_translation: tuple = (0.0, 0.0, 0.0)        # N s / m
    damping_linear_rotation: tuple = (0.0, 0.0, 0.0)           # N m s / rad
    damping_quadratic_translation: tuple = (5.39, 17.36, 17.36)  # N s^2 / m^2
    damping_quadratic_rotation: tuple = (1.14e-3, 7e-3, 7e-3)    # N m s^2 / rad^2
    added_mass_coriolis: bool = True
    thruster_radius_m: float = 0.097
    thruster_angles_deg: tuple = (45.0, 135.0, 225.0, 315.0)   # around x, from +y towards +z
    thruster_spin: tuple = (1.0, -1.0, 1.0, -1.0)              # counter-rotating pairs
    thruster_torque_per_thrust_m: float = 0.01                 # kappa_m / kappa_t (eq. 2.1)
    thrust_curve: tuple = (0.003313, 0.1086, -0.8576)          # F(n) = a n^2 + b n + c, N
    thruster_max_rev_s: float = 50.0
    thruster_time_constant_s: float = 0.05

    def __post_init__(self):
        if not self.name:
            raise ConfigValueError("name", "must not be empty")
        from ..plausible import check

        # plausibility: the commonest mistake is a figure in other units (g, mm, g cm^2)
        check(self.mass_kg, "vehicle_mass", "rigid_body.mass_kg")
        if max(self.inertia_kg_m2) > 50:
            raise ConfigValueError("rigid_body.inertia_kg_m2", f"{max(self.inertia_kg_m2)} kg m^2 is "
                                   "implausible for a micro AUV (g cm^2? the unit is kg m^2)")
        if min(self.inertia_kg_m2) < 1e-6:
            raise ConfigValueError("rigid_body.inertia_kg_m2", f"{min(self.inertia_kg_m2)} kg m^2 is "
                                   "implausibly small for a vehicle of decimetres (the unit is kg m^2)")
        if self.thruster_max_rev_s > 1000 or self.thruster_time_constant_s > 5:
            raise ConfigValueError("thrusters.max_rev_s", f"{self.thruster_max_rev_s} rev/s with a "
                                   f"{self.thruster_time_constant_s} s time constant: expected at most "
                                   "1000 rev/s and 5 s")
        if self.thruster_radius_m > 2:
            raise ConfigValueError("thrusters.radius_m", f"{self.thruster_radius_m} m is implausible "
                                                         "(millimetres? the unit is m)")
        for key, vals, zero_ok in (
                ("rigid_body.inertia_kg_m2", self.inertia_kg_m2, False),
                ("added_mass.translation_kg", self.added_mass_translation_kg, True),
                ("added_mass.rotation_kg_m2", self.added_mass_rotation_kg_m2, True),
                ("damping.linear_translation", self.damping_linear_translation, True),
                ("damping.linear_rotation", self.damping_linear_rotation, True),
                ("damping.quadratic_translation", self.damping_quadratic_translation, True),
                ("damping.quadratic_rotation", self.damping_quadratic_rotation, True)):
            if len(vals) != 3:
                raise ConfigValueError(key, "expected 3 numbers (x, y, z axes)")
            _positive(key, vals, zero_ok)
            if key.startswith("damping."):
                for v in vals:
                    check(v, "damping_rotation" if key.endswith("rotation") else "damping_translation", key)
        if not -0.2 <= self.buoyancy_offset <= 0.2:
            raise ConfigValueError("rigid_body.buoyancy_offset",
                                   f"{self.buoyancy_offset} is not a small offset: expected (B - W)/W in [-0.2, 0.2]")
        _positive("thrusters.radius_m", self.thruster_radius_m)
        _positive("thrusters.max_rev_s", self.thruster_max_rev_s)
        _positive("thrusters.time_constant_s", self.thruster_time_constant_s, allow_zero=True)
        check(self.thruster_torque_per_thrust_m, "torque_per_thrust", "thrusters.torque_per_thrust_m")
        # a rigid body's principal moments: each at most the sum of the other two
        ix, iy, iz = self.inertia_kg_m2
        if ix > iy + iz or iy > ix + iz or iz > ix + iy:
            raise ConfigValueError("rigid_body.inertia_kg_m2", f"{list(self.inertia_kg_m2)}: no rigid body has these "
                                   "principal moments (each must be at most the sum of the other two)")
        # added mass is the water the body carries along: of the order of the body's own mass
        if max(self.added_mass_translation_kg) > 10 * self.mass_kg:
            raise ConfigValueError("added_mass.translation_kg", f"{max(self.added_mass_translation_kg):g} kg against a "
                                   f"{self.mass_kg:g} kg body: added mass is of the order of the body's mass "
                                   "(at most 10 times it)")
        if max(self.added_mass_rotation_kg_m2) > 10 * max(self.inertia_kg_m2):
            raise ConfigValueError("added_mass.rotation_kg_m2", f"{max(self.added_mass_rotation_kg_m2):g} kg m^2 against "
                                   f"inertia {max(self.inertia_kg_m2):g} kg m^2: at most 10 times the body's")
        if len(self.thruster_angles_deg) != 4 or len(self.thruster_spin) != 4:
            raise ConfigValueError("thrusters.angles_deg", "expected 4 thrusters (angles_deg and spin)")
        if any(s not in (-1.0, 1.0) for s in self.thruster_spin):
            raise ConfigValueError("thrusters.spin", "each spin must be 1 or -1")
        if abs(np.linalg.det(self.allocation_matrix)) < 1e-9:
            raise ConfigValueError("thrusters.angles_deg",
                                   "these thrusters cannot produce thrust, roll, pitch and yaw independently")
        if len(self.thrust_curve) != 3:
            # (the message below computes F(max_rev_s) from three coefficients: with two it
            # was a traceback; the fuzzer found it)
            raise ConfigValueError("thrusters.thrust_curve", f"{len(self.thrust_curve)} coefficients: expected 3, "
                                   "F(n) = a n^2 + b n + c")
        if not 0 < self.max_thrust_n <= 1000:
            raise ConfigValueError("thrusters.thrust_curve",
                                   f"F(max_rev_s) = {self.max_thrust_n:.3g} N: expected a positive thrust at full speed, "
                                   "at most 1000 N")

    # -- derived quantities ---------------------------------------------------------------
    @property
    def mass_matrix(self) -> np.ndarray:
        """M = M_RB + M_A (6x6, diagonal: CG at the body origin, three planes of symmetry)."""
        return np.diag(np.r_[np.full(3, self.mass_kg), self.inertia_kg_m2]
                       + np.r_[self.added_mass_translation_kg, self.added_mass_rotation_kg_m2])

    @property
    def max_thrust_n(self) -> float:
        a, b, c = self.thrust_curve
        n = self.thruster_max_rev_s
        return float(a * n * n + b * n + c)

    @property
    def allocation_matrix(self) -> np.ndarray:
        """A (4x4): [u1 thrust, u2 roll, u3 pitch, u4 yaw] = A @ thruster forces (eq. 2.1).
        Thruster i sits at d_i = (0, r cos a_i, r sin a_i) and pushes along +x; its moment
        d_i x F_i e_x = (0, d_z F, -d_y F), its propeller's reaction torque s_i k F about x."""
        a = np.radians(self.thruster_angles_deg)
        r = self.thruster_radius_m
        # rounded so that symmetric thrusters cancel exactly (sin 45 deg != sin 135 deg in
        # floating point, and the Munk moment amplifies any residual torque)
        return np.round(np.vstack([np.ones(4), np.asarray(self.thruster_spin) * self.thruster_torque_per_thrust_m,
                                   r * np.sin(a), -r * np.cos(a)]), 12)

    def thrust_n(self, rev_s) -> np.ndarray:
        """The published thrust curve, odd-symmetric for reverse rotation, 0 below its root."""
        a, b, c = self.thrust_curve
        n = np.abs(np.asarray(rev_s, float))
        return np.sign(rev_s) * np.maximum(a * n * n + b * n + c, 0.0)

    def rev_s(self, thrust_n) -> np.ndarray:
        """The propeller speed that gives ``thrust_n`` (the curve's inverse)."""
        a, b, c = self.thrust_curve
        f = np.abs(np.asarray(thrust_n, float))
        n = (-b + np.sqrt(b * b - 4 * a * (c - f))) / (2 * a)
        return np.sign(thrust_n) * np.where(f > 0, n, 0.0)

    def replace(self, **changes) -> "VehicleParams":
        return dataclasses.replace(self, **changes)

    def mismatched(self, damping_error: float = 0.5, added_mass_coriolis: bool = False) -> "VehicleParams":
        """The controller's model of the realistic scenario (thesis 2.4.3): C_A dropped and
        every damping coefficient off by ``damping_error`` (0.5: 50 % too high)."""
        s = 1.0 + damping_error
        return self.replace(
            added_mass_coriolis=added_mass_coriolis,
            damping_linear_translation=tuple(s * np.asarray(self.damping_linear_translation)),
            damping_linear_rotation=tuple(s * np.asarray(self.damping_linear_rotation)),
            damping_quadratic_translation=tuple(s * np.asarray(self.damping_quadratic_translation)),
            damping_quadratic_rotation=tuple(s * np.asarray(self.damping_quadratic_rotation)))


def _vec3(t: TableReader, key: str, default) -> tuple:
    return t.get(key, "vec3", default)


def load_vehicle(path: str | Path) -> VehicleParams:
    """Load and validate a vehicle file; any problem is one HippolocError line naming the key."""
    path = Path(path)
    top = TableReader(load_toml(path, "vehicle file"), path)
    d = VehicleParams()
    try:
        top.check_version(1)
        name = top.get("name", "str", d.name)
        rb = top.table("rigid_body")
        am = top.table("added_mass", required=False) or TableReader({}, path, "added_mass")
        dm = top.table("damping", required=False) or TableReader({}, path, "damping")
        th = top.table("thrusters", required=False) or TableReader({}, path, "thrusters")
        angles = th.get("angles_deg", "floatlist", d.thruster_angles_deg)
        spin = th.get("spin", "floatlist", d.thruster_spin)
        curve = th.get("thrust_curve", "floatlist", d.thrust_curve)
        params = VehicleParams(
            name=name,
            mass_kg=rb.get("mass_kg", "float"),
            inertia_kg_m2=rb.get("inertia_kg_m2", "vec3"),
            buoyancy_offset=rb.get("buoyancy_offset", "float", 0.0),
            added_mass_translation_kg=_vec3(am, "translation_kg", d.added_mass_translation_kg),
            added_mass_rotation_kg_m2=_vec3(am, "rotation_kg_m2", d.added_mass_rotation_kg_m2),
            damping_linear_translation=_vec3(dm, "linear_translation", (0.0, 0.0, 0.0)),
            damping_linear_rotation=_vec3(dm, "linear_rotation", (0.0, 0.0, 0.0)),
            damping_quadratic_translation=_vec3(dm, "quadratic_translation", (0.0, 0.0, 0.0)),
            damping_quadratic_rotation=_vec3(dm, "quadratic_rotation", (0.0, 0.0, 0.0)),
            thruster_radius_m=th.get("radius_m", "float", d.thruster_radius_m),
            thruster_angles_deg=angles, thruster_spin=spin,
            thruster_torque_per_thrust_m=th.get("torque_per_thrust_m", "float", d.thruster_torque_per_thrust_m),
            thrust_curve=curve,
            thruster_max_rev_s=th.get("max_rev_s", "float", d.thruster_max_rev_s),
            thruster_time_constant_s=th.get("time_constant_s", "float", d.thruster_time_constant_s),
        )
        for t in (rb, am, dm, th, top):
            t.finish()
    except ConfigValueError as exc:
        raise HippolocError(str(exc), path) from None
    total = (np.sum(params.damping_linear_translation) + np.sum(params.damping_quadratic_translation))
    if total <= 0:
        raise HippolocError("damping: no translational damping at all (give linear_* or quadratic_*)", path)
    return params


def default_vehicle() -> VehicleParams:
    """The bundled HippoCampus (hippoloc/examples/vehicle.toml)."""
    return load_vehicle(EXAMPLES / "vehicle.toml")
