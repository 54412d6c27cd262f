"""Exploration scenarios (TOML, docs/explore.md): the domain and its GMRF lattice, the fleet,
the measurements, the controller's settings, the simulated truth and the metrics. Every key is
checked on load; problems are one line naming the key."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


import numpy as np

from ..errors import HippolocError
from .. import plausible
from ..tomlcheck import ConfigValueError, TableReader, load_toml
from .fleet import TruthField
from .gmrf import Lattice
from .pi_control import PISettings


@dataclass(frozen=True)
class ExploreScenario:
    name: str
    lattice: Lattice
    vehicles: int = 3
    duration_s: float = 120.0
    start_y_m: float = 9.5
    start_x_range_m: tuple = (2.0, 8.0)
    concentration_var: float = 0.3
    flow_var: float = 0.05
    use_flow: bool = True
    pi: PISettings = PISettings()
    truth: TruthField = TruthField()
    crossing_variance: float = 40.0
    diffusion_m2_s: float | None = None      # an evolving (advection-diffusion) truth
    forgetting: float = 1.0                  # AR(1) phi per step of the belief (eq. 4.33)
    belief: str = "dense"                    # or "sparse" (large lattices)
    comm_radius_m: float = float("inf")      # samples and intended paths reach this far
    packet_loss: float = 0.0                 # and each packet is lost with this probability
    source: str = field(default="", compare=False)
    field_cost: str = "variance_reduction"   # the "pi" controller's field term (fleet.FIELD_COSTS)
    start_z_m: float = 0.5                   # in depth layers: the depth the vehicles start at

    def run(self, controller: str, seed: int):
        from .fleet import explore

        return explore(self.vehicles, self.duration_s, controller, seed, self.pi, self.lattice, self.truth,
                       self.concentration_var, self.flow_var, self.use_flow, field_cost=self.field_cost,
                       start_y_m=self.start_y_m,
                       start_x_range_m=self.start_x_range_m, diffusion_m2_s=self.diffusion_m2_s,
                       forgetting=self.forgetting, comm_radius_m=self.comm_radius_m, packet_loss=self.packet_loss,
                       belief=self.belief, start_z_m=self.start_z_m)


MEASUREMENT_VAR_MIN = 1e-9


def _positive(t: TableReader, key: str, default=None, hi: float = 1e6, lo: float = 0.0) -> float:
    """A number > 0 (at least ``lo`` where given) and <= ``hi`` (every figure of a scenario has
    a physical ceiling far below what a typo gives: 1e300 conductivities, 2^62 m domains)."""
    v = t.get(key, "float", default) if default is not None else t.get(key, "float")
    if v <= 0 or v > hi:
        raise t.error(key, f"{v:g} must be > 0 and <= {hi:g}")
    if v < lo:
        raise t.error(key, f"{v:g} must be >= {lo:g}")
    return v


def _count(t: TableReader, key: str, default: int, hi: int, zero_ok: bool = False) -> int:
    v = t.get(key, "int", default)
    lo = 0 if zero_ok else 1
    if not lo <= v <= hi:
        raise t.error(key, f"{v} must be from {lo} to {hi}")
    return v


def load_scenario(path: str | Path) -> ExploreScenario:
    path = Path(path)
    top = TableReader(load_toml(path, "scenario file"), path)
    d = PISettings()
    try:
        top.check_version(1)
        name = top.get("name", "str", path.stem)
        dom = top.table("domain")
        size = dom.get("size_m", "floatlist")
        if len(size) not in (2, 3):
            raise dom.error("size_m", f"{list(size)}: expected [x, y] (a plane) or [x, y, depth] in m (depth layers)")
        if min(size) <= 0 or max(size) > 1e4:
            raise dom.error("size_m", f"{list(size)}: every side must be > 0 and <= 10 km")
        depth = len(size) == 3
        dom.finish()
        g = top.table("grid")
        verts = g.get("vertices", "floatlist")
        if len(verts) != len(size):
            raise g.error("vertices", f"{list(verts)}: one count per axis of domain.size_m ({len(size)})")
        belief = g.get("belief", "str", "dense")
        if belief not in ("dense", "sparse"):
            raise g.error("belief", f"{belief!r}: expected dense or sparse")
        limit = 5000 if belief == "dense" else 250_000
        if any(v < 2 or v != int(v) for v in verts) or np.prod(verts) > limit:
            raise g.error("vertices", f"{list(verts)}: expected whole numbers >= 2 each, at most {limit} "
                                      f"vertices with the {belief} belief (docs/explore.md)")
        border = g.get("border", "int", 1)
        if border < 0:
            raise g.error("border", "must be >= 0")
        # the belief's cost is in all its vertices, the border's rings (x and y) included:
        # border = 1000 passed the check on the inside alone and failed in every worker,
        # leaving a campaign's folder with an empty runs.jsonl (issue 32)
        total = int(np.prod([v + 2 * border if k < 2 else v for k, v in enumerate(verts)]))
        if total > limit:
            raise g.error("border", f"{border}: the lattice would have {total} vertices with its border, at most "
                                    f"{limit} with the {belief} belief (docs/explore.md)")
        forgetting = g.get("forgetting", "float", 1.0)
        if not 0 < forgetting <= 1:
            raise g.error("forgetting", f"{forgetting}: expected the AR(1) factor phi in (0, 1]")
        if belief == "sparse" and forgetting < 1:
            raise g.error("forgetting", "the sparse belief does not forget: use belief = \"dense\"")
        g.finish()
        m = top.table("mission")
        duration = _positive(m, "duration_s", 120.0, hi=1e5)
        dt = _positive(m, "dt_s", 1.0, hi=duration)
        if duration / dt > 1e5:
            raise m.error("dt_s", f"{duration:g} s in steps of {dt:g} s: at most 100,000 steps")
        m.finish()
        v = top.table("vehicles")
        n = v.get("count", "int", 3)
        if not 1 <= n <= 16:
            raise v.error("count", f"{n}: expected 1 to 16 vehicles")
        speed = _positive(v, "speed_m_s", 0.5, hi=20.0)
        radius = v.get("comm_radius_m", "float", float("inf"))
        if radius <= 0:
            raise v.error("comm_radius_m", "must be > 0 (leave it out for all-to-all)")
        loss = v.get("packet_loss", "float", 0.0)
        if not 0 <= loss <= 1:
            raise v.error("packet_loss", f"{loss}: expected a probability in [0, 1]")
        start_y = v.get("start_y_m", "float", 9.5)
        xr = v.get("start_x_range_m", "vec2", (2.0, 8.0))
        if not (0 <= start_y <= size[1]) or not (0 <= xr[0] < xr[1] <= size[0]):
            raise v.error("start_y_m", f"vehicles would start outside the domain [0, {size[0]}] x [0, {size[1]}] m "
                                       f"(start_y_m {start_y}, start_x_range_m {list(xr)})")
        start_z, vertical = 0.5, 0.0
        if depth:
            start_z = v.get("start_z_m", "float", min(0.5, size[2]))
            if not 0 <= start_z <= size[2]:
                raise v.error("start_z_m", f"{start_z}: expected a depth from 0 to {size[2]:g} m (domain.size_m)")
            vertical = _positive(v, "vertical_speed_m_s", 0.2, hi=5.0)
        v.finish()
        me = top.table("measurement")
        # a variance so small that its information (1/var) swamps any prior's in float64 makes
        # the belief's update singular (1e-300 was taken without a word, issue 32)
        cvar = _positive(me, "concentration_var", 0.3, lo=MEASUREMENT_VAR_MIN)
        fvar = _positive(me, "flow_var", 0.05, lo=MEASUREMENT_VAR_MIN)
        me.finish()
        pt = top.table("pi", required=False) or TableReader({}, path, "pi")
        # a control step costs horizon x rollouts x updates: beyond these it would take hours
        pi = PISettings(horizon=_count(pt, "horizon", d.horizon, 1000), dt_s=dt,
                        rollouts=_count(pt, "rollouts", d.rollouts, 100_000),
                        updates=_count(pt, "updates", d.updates, 100),
                        noise_sigma=_positive(pt, "noise_sigma", d.noise_sigma), R=_positive(pt, "R", d.R),
                        b_coop=pt.get("b_coop", "float", d.b_coop), speed_m_s=speed,
                        max_rate_rad_s=_positive(pt, "max_rate_rad_s", d.max_rate_rad_s),
                        min_distance_m=pt.get("min_distance_m", "float", d.min_distance_m),
                        seeded_rates=_count(pt, "seeded_rates", d.seeded_rates, 1000, zero_ok=True),
                        best_rollout=pt.get("best_rollout", "bool", d.best_rollout),
                        discount=pt.get("discount", "float", d.discount),
                        drift=pt.get("drift", "bool", d.drift), max_vertical_m_s=vertical,
                        territories=pt.get("territories", "bool", d.territories),
                        vertical_noise_m_s=_positive(pt, "vertical_noise_m_s", d.vertical_noise_m_s, hi=5.0))
        for key in ("b_coop", "min_distance_m"):
            if getattr(pi, key) < 0:
                raise pt.error(key, f"{getattr(pi, key)} must be >= 0")
        if not 0 < pi.discount <= 1:
            raise pt.error("discount", f"{pi.discount}: expected a factor in (0, 1]")
        from .fleet import FIELD_COSTS

        field_cost = pt.get("field_cost", "str", "variance_reduction")
        if field_cost not in FIELD_COSTS:
            raise pt.error("field_cost", f"{field_cost!r}: expected one of {', '.join(FIELD_COSTS)}")
        pt.finish()
        tr = top.table("truth", required=False) or TableReader({}, path, "truth")
        kind = tr.get("kind", "str", "stratified" if depth else "plumes")
        if kind not in ("plumes", "stratified"):
            raise tr.error("kind", f"{kind!r}: expected plumes (a plane) or stratified (depth layers)")
        if (kind == "stratified") != depth:
            raise tr.error("kind", f"{kind!r} needs a domain of {'three' if kind == 'stratified' else 'two'} axes "
                                   f"(domain.size_m has {len(size)})")
        if depth:
            truth, diffusion = _stratified_truth(tr, size), None
        else:
            truth, diffusion = _plume_truth(tr)
        use_flow = tr.get("flow", "bool", True)
        tr.finish()
        mt = top.table("metrics", required=False) or TableReader({}, path, "metrics")
        crossing = _positive(mt, "crossing_variance", 40.0)
        mt.finish()
        top.finish()
    except ConfigValueError as exc:
        raise HippolocError(str(exc), path) from None
    lattice = Lattice(tuple(size), tuple(int(x) for x in verts), border)
    return ExploreScenario(name, lattice, n, duration, start_y, tuple(xr), cvar, fvar, use_flow, pi, truth,
                           crossing, diffusion, forgetting, belief, radius, loss, str(path), field_cost, start_z)


def _stratified_truth(tr: TableReader, size):
    """[truth] kind = "stratified" (depth.StratifiedTruth): its keys, each checked."""
    from .depth import StratifiedTruth

    d = StratifiedTruth()
    plumes = _plumes(tr, ("amplitude", "x_m", "y_m", "z_m", "spread_m2"), empty_ok=True)
    plumes = d.plumes if plumes is None else plumes

    def number(key, default, lo=-1e6, hi=1e6):
        v = tr.get(key, "float", default)
        if not lo <= v <= hi:
            raise tr.error(key, f"{v:g}: expected {lo:g} to {hi:g}")
        return v

    return StratifiedTruth(number("top", d.top), number("bottom", d.bottom),
                           number("thermocline_m", min(d.thermocline_m, size[2] / 2), 0.0, size[2]),
                           _positive(tr, "thermocline_width_m", d.thermocline_width_m, hi=1e4),
                           number("tilt", d.tilt, -10.0, 10.0), plumes, float(size[0]),
                           plausible.check(tr.get("flow_peak_m_s", "float", d.flow_peak_m_s), "flow_speed",
                                           "truth.flow_peak_m_s"),
                           tr.get("flow_centre_y_m", "float", d.flow_centre_y_m),
                           _positive(tr, "flow_width_m", d.flow_width_m),
                           _positive(tr, "flow_decay_m", d.flow_decay_m, hi=1e4))


def _plume_truth(tr: TableReader):
    """[truth] of a plane (fleet.TruthField's plumes and jet; with evolve, an evolving field):
    the truth and the diffusion (None: the field stays)."""
    dt_ = TruthField()
    plumes = _plumes(tr, ("amplitude", "x_m", "y_m", "spread_m2"), empty_ok=False)
    flow_peak = plausible.check(tr.get("flow_peak_m_s", "float", dt_.flow_peak_m_s), "flow_speed",
                                "truth.flow_peak_m_s")
    truth = TruthField(plumes or dt_.plumes, flow_peak,
                       tr.get("flow_centre_y_m", "float", dt_.flow_centre_y_m),
                       _positive(tr, "flow_width_m", dt_.flow_width_m))
    diffusion = None
    if tr.get("evolve", "bool", False):
        diffusion = plausible.check(tr.get("diffusion_m2_s", "float", 0.01), "diffusion", "truth.diffusion_m2_s")
    return truth, diffusion


def _plumes(tr: TableReader, fields: tuple, empty_ok: bool):
    """[truth] plumes: an array of arrays of ``fields`` (the last a spread > 0), each value
    finite and within +-1e6; None when the key is left out."""
    if not tr.has("plumes"):
        return None
    raw = tr.data["plumes"]
    tr._used.add("plumes")
    shape = "[" + ", ".join(fields) + "]"
    if isinstance(raw, list) and not raw and not empty_ok:
        raise tr.error("plumes", f"empty: give at least one {shape} (or leave plumes out for the thesis's field)")
    if not isinstance(raw, list) or not all(isinstance(p, list) and len(p) == len(fields) for p in raw):
        raise tr.error("plumes", f"expected an array of {shape} arrays" + (" (or [])" if empty_ok else ""))
    try:
        plumes = tuple(tuple(float(x) for x in p) for p in raw)
    except (TypeError, ValueError):
        raise tr.error("plumes", f"expected numbers in every {shape}") from None
    if plumes and (not np.all(np.isfinite(plumes)) or np.max(np.abs(plumes)) > 1e6):
        raise tr.error("plumes", "every value must be finite and within +-1e6")
    if any(p[-1] <= 0 for p in plumes):
        raise tr.error("plumes", "every spread must be > 0")
    return plumes
