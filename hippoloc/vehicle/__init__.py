"""The vehicle: 6-DOF dynamics (thesis eqs. 2.1-2.10), thrusters and their allocation,
parameters from a TOML file, and a batched RK4 integrator shared by the simulators, the
controllers' internal models and the rollouts (DESIGN.md: one dynamics model, many users)."""

from .params import VehicleParams, default_vehicle, load_vehicle  # noqa: F401
