"""A fleet exploring a field in process (thesis 4.4): each vehicle measures the concentration
and the flow where it is, the measurements update the beliefs (one concentration GMRF, one
GMRF per flow component), each vehicle plans with its controller (PI-GMRF or a baseline) and
moves by eq. 4.44 in the true flow. Within the communication radius (default: all to all, as
in the thesis) vehicles share measurements and intended paths, so they share one belief.

Truth (this module's own, not the controller's): a concentration of Gaussian plumes and the
thesis' flow, y-directed, 0.4 m/s at y = 5 m decaying towards y = 0 and y = 10 m.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .depth import yoyo_vertical_speed
from .gmrf import GMRFBelief, Lattice
from .pi_control import PIController, PISettings


@dataclass(frozen=True)
class TruthField:
    """c(x, y) = sum_i a_i exp(-|p - c_i|^2 / s_i) and the flow chi = (0, chi_y(y))."""

    plumes: tuple = ((2.0, 3.0, 3.0, 4.0), (1.5, 7.0, 6.5, 3.0), (1.0, 6.0, 2.0, 2.0))   # (a, x, y, s)
    flow_peak_m_s: float = 0.4
    flow_centre_y_m: float = 5.0
    flow_width_m: float = 1.5

    def concentration(self, p) -> np.ndarray:
        p = np.asarray(p, float)
        c = np.zeros(p.shape[:-1])
        for a, x, y, s in self.plumes:
            c = c + a * np.exp(-((p[..., 0] - x) ** 2 + (p[..., 1] - y) ** 2) / s)
        return c

    def flow(self, p) -> np.ndarray:
        p = np.asarray(p, float)
        out = np.zeros(p.shape)
        out[..., 1] = self.flow_peak_m_s * np.exp(-((p[..., 1] - self.flow_centre_y_m) / self.flow_width_m) ** 2)
        return out


@dataclass
class FleetResult:
    t_s: np.ndarray
    paths: np.ndarray                 # (steps + 1, vehicles, 2)
    total_variance: np.ndarray        # (steps + 1,)
    rmse: np.ndarray                  # (steps + 1,) of the concentration belief at the inner vertices
    # (with one belief per vehicle, total_variance and rmse are their means over the vehicles)
    weighted_rmse: float = float("nan")   # final, weighted by the true concentration
    step_ms: list = field(default_factory=list)
    min_distance_m: float = float("inf")  # the closest two vehicles came (at the steps, after 5 s)
    # the (first) concentration belief's mean and vertex variance at the end, for figures
    final_mean: np.ndarray | None = None
    final_variance: np.ndarray | None = None

    def crossing_time_s(self, threshold: float = 40.0) -> float:
        """When the total predictive variance first falls below ``threshold`` (the thesis'
        crossing time, Fig. 4.8; inf if it never does)."""
        below = np.nonzero(self.total_variance < threshold)[0]
        return float(self.t_s[below[0]]) if below.size else float("inf")

    def path_length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.paths, axis=0), axis=-1).sum())

    def metrics(self, crossing_variance: float = 40.0) -> dict:
        h = len(self.total_variance) // 2
        return {"total_variance_second_half": float(self.total_variance[h:].mean()),
                "total_variance_final": float(self.total_variance[-1]),
                "crossing_time_s": self.crossing_time_s(crossing_variance),
                "rmse": float(self.rmse[-1]), "rmse_second_half": float(self.rmse[h:].mean()),
                "weighted_rmse": self.weighted_rmse,
                "path_length_m": self.path_length_m(), "min_distance_m": self.min_distance_m,
                "step_ms_p50": float(np.median(self.step_ms)) if self.step_ms else 0.0}


WALL_COST_PER_M = 20.0


def wall_distance(pos, size) -> np.ndarray:
    """How far (..., ) points (..., 2) lie outside the domain [0, size]: rollouts pay
    WALL_COST_PER_M for it (the border vertices are never measured down, so without it the
    variance there would draw rollouts out of the domain)."""
    return np.linalg.norm(pos - np.clip(pos, 0.0, size), axis=-1)


CONTROLLERS = ("pi-lookahead", "pi", "random", "lawnmower", "greedy")
# pi-lookahead: hippoloc's planner, the path-integral controller of the thesis with what the
# ablation of docs/explore.md (issue 22) found helps, on the scenario's [pi] settings otherwise:
# a short horizon whose far steps count less (discount), greedy's turns among the rollouts
# (seeded_rates), the cheapest rollout kept rather than the average, rollouts through still
# water, and a light control cost and cooperation term. "pi" is the thesis' form as configured.
LOOKAHEAD = {"horizon": 5, "discount": 0.3, "seeded_rates": 9, "best_rollout": True, "drift": False,
             "R": 0.2, "b_coop": 1.0}
# ... and in depth layers (docs/explore.md, the stratified case, seeds 0-7): no discount, since
# a vehicle needs about four steps to reach the next layer (0.75 m at 0.2 m/s), so the far
# steps are where a dive pays; and a control cost a tenth as heavy, since a sample's variance
# reduction is spread over five times the vertices and is that much smaller per step
LOOKAHEAD_DEPTH = {"discount": 1.0, "R": 0.02}
# ... and with forgetting (an evolving field; docs/explore.md, seeds 0-23): each vehicle's
# gain counts only its own territory (the inner vertices nearer to it than to the others), and
# a horizon of 3. With forgetting every cell's variance grows back, and what keeps the whole
# field low is each part revisited in turn (the lawnmower's strength); the partition gives
# each vehicle its part. On a field that stays it measured worse (26.94 against 26.48): there
# the fleet does best chasing the largest unexplored region together.
LOOKAHEAD_FORGETTING = {"territories": True, "horizon": 3}
# the PI controller's field term (docs/explore.md has the ablation): the thesis' variance at
# the rollout point ("variance", negated); the reduction of the total variance one measurement
# there brings ("variance_reduction"); that reduction given the rollout's own earlier
# measurements ("sequential"); and given also the other vehicles' intended paths ("joint")
FIELD_COSTS = ("variance", "variance_reduction", "sequential", "joint")
HEADING_GAIN = 1.0            # 1/s: baselines steer towards their heading with this gain


def random_walk_rate(rng, sigma=np.pi / 8):
    """The thesis' random walk: a heading rate drawn afresh every step."""
    return float(rng.normal(0.0, sigma))


def lawnmower_waypoints(i: int, n: int, size, lane_m: float = 1.0, margin_m: float = 0.5) -> np.ndarray:
    """Boustrophedon lanes along x over vehicle i's band of y (the domain split in n bands),
    from the top down (the fleet starts near y = 9.5 m)."""
    lo = size[1] * (n - 1 - i) / n
    hi = size[1] * (n - i) / n
    ys = np.arange(hi - lane_m / 2, lo, -lane_m)
    pts = []
    for k, y in enumerate(ys):
        xs = (margin_m, size[0] - margin_m) if k % 2 == 0 else (size[0] - margin_m, margin_m)
        pts += [(xs[0], y), (xs[1], y)]
    return np.array(pts)


def steer_to(state, target, max_rate) -> float:
    """A heading rate turning towards ``target``."""
    want = np.arctan2(target[1] - state[1], target[0] - state[0])
    err = (want - state[2] + np.pi) % (2 * np.pi) - np.pi
    return float(np.clip(HEADING_GAIN * err, -max_rate, max_rate))


def greedy_control(state, belief, settings, n_candidates: int = 9) -> tuple[float, float]:
    """The heading rate (and in depth layers the vertical speed: down, level or up) whose
    next measurement point reduces the total predictive variance most: ||Sigma a||^2 /
    (sigma^2 + a^T Sigma a) over the inner vertices, for candidate rates across the allowed
    range (one step ahead, the flow ignored). ``state`` is (x, y, heading[, z])."""
    rates = np.linspace(-settings.max_rate_rad_s, settings.max_rate_rad_s, n_candidates)
    depth = belief.lattice.ndim == 3
    vz = np.array([-1.0, 0.0, 1.0]) * settings.max_vertical_m_s if depth else np.zeros(1)
    rates, vz = np.repeat(rates, vz.size), np.tile(vz, rates.size)
    a = state[2] + rates * settings.dt_s
    pts = state[None, :2] + settings.speed_m_s * settings.dt_s * np.column_stack([np.cos(a), np.sin(a)])
    size = np.asarray(belief.lattice.size_m)
    if depth:
        pts = np.column_stack([pts, np.clip(state[3] + vz * settings.dt_s, 0.0, size[2])])
    idx, w = belief.lattice.cells(pts)
    inner = belief.lattice.inner()
    gain = np.empty(len(rates))
    for c in range(len(rates)):
        sa = (belief.cov[:, idx[c]] * w[c]).sum(axis=1)
        gain[c] = np.sum(sa[inner] ** 2) / (belief.noise_var + float((w[c] * sa[idx[c]]).sum()))
    inside = np.all((pts >= 0) & (pts <= size), axis=1)
    gain = np.where(inside, gain, -np.inf)
    best = int(np.argmax(gain))
    return float(rates[best]), float(vz[best])


def compiled_rollout(st, conc, flow, settings: PISettings, field_cost: str = "variance_reduction",
                     use_flow: bool = True, others=(), speed_now=None, response=None, scored=None, work=None):
    """The PI controller's ``rollout(U)`` for one vehicle in state st (x, y, heading[, z]): the
    compiled rollouts (rollouts.py) through the beliefs conc and flow (two components), giving
    positions and the cost: minus the field term of ``field_cost`` (FIELD_COSTS) and a wall cost
    outside the domain (the border vertices' variance is never measured down, so without it
    rollouts would be drawn out of the domain). With "joint" the rollouts start from the
    covariance the belief will have once the other vehicles have measured along their intended
    paths (``others``). ``response``: the vehicle's heading and speed time constants (with
    ``speed_now``, its speed), for a first-order response; ``scored``: the vertices the gain
    counts (default: all inside the domain)."""
    from .rollouts import unicycle_block_rollouts, unicycle_sequential_rollouts, unicycle_variance_rollouts

    lattice = conc.lattice
    depth = lattice.ndim == 3
    sparse = not hasattr(conc, "cov")
    size = np.asarray(lattice.size_m, float)
    origin, spacing, dims = lattice.kernel_geometry()
    zmax = float(size[2]) if depth else 0.0
    if scored is None:
        scored = lattice.inner()
    cov = None if sparse else conc.cov
    if field_cost == "joint" and len(others):
        cov = conc.covariance_after(np.concatenate([np.asarray(o)[:settings.horizon] for o in others]))
    if field_cost in ("sequential", "joint") and work is None:
        work = np.empty((settings.horizon, lattice.n))
    start = np.array([st[0], st[1], st[3] if depth else 0.0, st[2]])
    if response is not None:                # the vehicle's speed now and its time constants
        start = np.r_[start, speed_now, response]
    if use_flow and settings.drift:
        fx, fy = flow[0].mean, flow[1].mean
    else:
        fx = fy = np.zeros(lattice.n)
    geometry = (settings.speed_m_s, settings.dt_s, origin, spacing, dims, zmax, fx, fy)

    def run(U):
        K, N, _ = U.shape
        rates = np.ascontiguousarray(U[..., 0])
        vertical = np.ascontiguousarray(U[..., 1]) if depth else np.zeros((K, N))
        pos, var = np.empty((K, N, lattice.ndim)), np.empty((K, N))
        if field_cost in ("sequential", "joint"):
            unicycle_sequential_rollouts(start, rates, vertical, *geometry, cov, pos, var, conc.noise_var, scored,
                                         work)
        elif sparse:
            unicycle_block_rollouts(start, rates, vertical, *geometry, conc.blocks, pos, var)
        else:
            unicycle_variance_rollouts(start, rates, vertical, *geometry, conc.cov, pos, var, conc.noise_var,
                                       scored if field_cost == "variance_reduction" else None)
        outside = wall_distance(pos, size)
        cost = np.where(outside > 0, 0.0, -var) + WALL_COST_PER_M * outside
        return pos, cost
    return run


def explore(n_vehicles: int = 3, duration_s: float = 120.0, controller: str = "pi", seed: int = 0,
            settings: PISettings = PISettings(), lattice: Lattice = Lattice(), truth: TruthField = TruthField(),
            conc_var: float = 0.3, flow_var: float = 0.05, use_flow: bool = True,
          field_cost: str = "variance_reduction", start_y_m: float = 9.5,
          start_x_range_m=(2.0, 8.0), diffusion_m2_s: float | None = None,
          forgetting: float = 1.0, comm_radius_m: float = np.inf, packet_loss: float = 0.0,
          belief: str = "dense", vehicle=None, start_z_m: float = 0.5) -> FleetResult:
    """The thesis case (Table 4.1) by default: 3 vehicles at 0.5 m/s, dt 1 s, 120 s, starting on
    y = 9.5 m at x ~ U(2, 8) at least 0.1 m apart, heading -pi/2. With ``vehicle`` (a
    VehicleParams) the vehicles are flown on its 6-DOF model under the velocity loop
    (vehicle_model.SixDofPlant) instead of moving by eq. 4.44 exactly, and the planner's speed
    and turn rate are kept within the limits its 6-DOF model's steady states give
    (vehicle_model.derive_limits).

    On a lattice of depth layers (three axes) the vehicles also move vertically (z down,
    settings.max_vertical_m_s), start at ``start_z_m``, and ``truth`` is a field of (x, y, z)
    (depth.StratifiedTruth); the flow stays horizontal."""
    import time

    depth = lattice.ndim == 3
    if controller == "pi-lookahead":
        import dataclasses

        settings = dataclasses.replace(settings, **{**LOOKAHEAD, **(LOOKAHEAD_DEPTH if depth else {}),
                                                    **(LOOKAHEAD_FORGETTING if forgetting < 1.0 else {})})
        controller, field_cost = "pi", "variance_reduction"
    rng = np.random.default_rng(seed)
    size = np.asarray(lattice.size_m, float)
    if depth and (vehicle is not None or diffusion_m2_s is not None or settings.max_vertical_m_s <= 0):
        raise ValueError("in depth layers: no 6-DOF flight, no evolving truth, and max_vertical_m_s > 0")
    if diffusion_m2_s is not None:           # a truth that evolves: advection-diffusion
        truth = AdvectionDiffusionTruth(truth, size, diffusion_m2_s)
    while True:
        xs = rng.uniform(*start_x_range_m, n_vehicles)
        if n_vehicles < 2 or np.min(np.diff(np.sort(xs))) >= 0.1:
            break
    # the state: x, y, heading, and in depth layers z (down)
    state = np.column_stack([xs, np.full(n_vehicles, start_y_m), np.full(n_vehicles, -np.pi / 2)]
                            + ([np.full(n_vehicles, start_z_m)] if depth else []))

    def position(st):
        return st[..., [0, 1, 3]] if depth else st[..., :2]
    plant, response = None, None
    if vehicle is not None:
        import dataclasses

        from .vehicle_model import SixDofPlant, derive_limits

        # the planner within what this vehicle can do (its 6-DOF model's steady states)
        lim = derive_limits(vehicle, settings.speed_m_s)
        settings = dataclasses.replace(settings, speed_m_s=min(settings.speed_m_s, lim.max_speed_m_s),
                                       max_rate_rad_s=min(settings.max_rate_rad_s, lim.max_rate_rad_s))
        plant = SixDofPlant(vehicle, state, 0.5, size)
        response = (lim.heading_tau_s, lim.speed_tau_s)    # the rollouts' first-order response
    # Beliefs: one shared by all when every packet arrives (the thesis: all-to-all, so the
    # vehicles share one belief), else one per vehicle, fed its own samples and those of the
    # vehicles in range whose packet got through (a packet: the sample and the intended path)
    shared = not np.isfinite(comm_radius_m) and packet_loss <= 0.0
    n_beliefs = 1 if shared else n_vehicles
    if belief == "sparse":
        # large lattices (gmrf.SparseGMRFBelief): the PI cost is minus the variance, read from
        # the per-cell blocks; greedy and forgetting need the dense belief
        from .gmrf import SparseGMRFBelief as Belief

        if controller == "greedy" or forgetting < 1.0:
            raise ValueError("the sparse belief has neither the greedy baseline nor forgetting")
        field_cost = "variance"
    else:
        Belief = GMRFBelief
    concs = [Belief(lattice, conc_var) for _ in range(n_beliefs)]
    flows = [[Belief(lattice, flow_var), Belief(lattice, flow_var)] for _ in range(n_beliefs)]
    mine = (lambda i: 0) if shared else (lambda i: i)
    ctrls = [PIController(settings, np.random.default_rng([seed, i])) for i in range(n_vehicles)]
    intended = [np.repeat(position(state)[i, None], settings.horizon, 0) for i in range(n_vehicles)]
    inner_idx = lattice.inner()
    inner = lattice.vertices()[inner_idx]
    truth_inner = truth.concentration(inner)
    steps = int(round(duration_s / settings.dt_s))
    known = [list(intended) for _ in range(n_vehicles)]   # the others' paths as each last heard them

    def fleet_variance():
        return float(np.mean([c.total_variance() for c in concs]))

    def fleet_rmse():
        return float(np.mean([np.sqrt(np.mean((c.mean_at(inner) - truth_inner) ** 2)) for c in concs]))

    paths, tv, rmse, step_ms = [position(state).copy()], [fleet_variance()], [fleet_rmse()], []
    min_distance = np.inf

    work = np.empty((settings.horizon, lattice.n))        # the sequential rollout's s_j

    def rollout_for(st, conc, flow, others=(), speed_now=None, mine_only=None):
        return compiled_rollout(st, conc, flow, settings, field_cost, use_flow, others, speed_now=speed_now,
                                response=response, scored=inner_idx if mine_only is None else mine_only,
                                work=work)

    lanes = [lawnmower_waypoints(i, n_vehicles, size) for i in range(n_vehicles)]
    lane_k = [0] * n_vehicles
    diving = [True] * n_vehicles              # the lawnmower's yo-yo in depth layers
    for k in range(steps):
        # measure where they are, share (all to all), update the beliefs (forgetting first,
        # AR(1) eq. 4.33, when the field changes)
        p = position(state)
        zc = truth.concentration(p) + np.sqrt(conc_var) * rng.standard_normal(n_vehicles)
        f = truth.flow(p) if use_flow else np.zeros((n_vehicles, 2))
        zf = f + np.sqrt(flow_var) * rng.standard_normal((n_vehicles, 2))
        dist = np.linalg.norm(p[:, None] - p[None], axis=-1)
        iu = np.triu_indices(n_vehicles, 1)
        if iu[0].size and k * settings.dt_s >= 5.0:   # once they have left their start line
            min_distance = min(min_distance, float(dist[iu].min()))
        heard = np.ones((n_vehicles, n_vehicles), bool)
        if not shared:
            heard = (dist <= comm_radius_m) & (rng.random((n_vehicles, n_vehicles)) >= packet_loss)
            np.fill_diagonal(heard, True)
        for b in range(n_beliefs):
            src = np.arange(n_vehicles) if shared else np.nonzero(heard[b])[0]
            if forgetting < 1.0:
                concs[b].forget(forgetting)
            concs[b].update(p[src], zc[src])
            for c in range(2):
                flows[b][c].update(p[src], zf[src, c])
        t0 = time.perf_counter()
        rates, vertical = np.zeros(n_vehicles), np.zeros(n_vehicles)
        speeds = plant.speeds() if plant is not None else None
        for i in range(n_vehicles):
            if controller == "pi":
                others = [known[i][j] for j in range(n_vehicles) if j != i]
                b = mine(i)
                territory = None
                if settings.territories and n_vehicles > 1:
                    # the inner vertices nearer this vehicle than any other it knows of (a
                    # Voronoi partition, as coverage control divides a domain among robots)
                    where = np.array([position(state)[i]] + [o[0] for o in others])
                    d = np.linalg.norm(inner[:, None, :] - where[None], axis=-1)
                    territory = inner_idx[np.argmin(d, axis=1) == 0]
                u, intended[i] = ctrls[i].plan(state[i], None, None, others,
                                               rollout=rollout_for(state[i], concs[b], flows[b], others,
                                                                   speeds[i] if plant is not None else None,
                                                                   territory))
                rates[i], vertical[i] = (u[0], u[1]) if depth else (u, 0.0)
            elif controller == "random":
                rates[i] = random_walk_rate(rng)
                if depth:         # the vertical speed drawn afresh too, within its limit
                    vertical[i] = np.clip(rng.normal(0.0, settings.max_vertical_m_s / 2), -settings.max_vertical_m_s,
                                          settings.max_vertical_m_s)
            elif controller == "lawnmower":
                wps = lanes[i]
                if np.linalg.norm(state[i, :2] - wps[lane_k[i]]) < settings.speed_m_s * settings.dt_s:
                    lane_k[i] = (lane_k[i] + 1) % len(wps)
                rates[i] = steer_to(state[i], wps[lane_k[i]], settings.max_rate_rad_s)
                if depth:
                    vertical[i], diving[i] = yoyo_vertical_speed(state[i, 3], diving[i], size[2],
                                                                 settings.max_vertical_m_s)
            elif controller == "greedy":
                rates[i], vertical[i] = greedy_control(state[i], concs[mine(i)], settings)
            else:
                raise ValueError(f"unknown controller {controller!r}")
        step_ms.append((time.perf_counter() - t0) * 1e3)
        for i in range(n_vehicles):               # the intended paths go out with the packets
            for j in range(n_vehicles):
                if heard[i, j]:
                    known[i][j] = intended[j]
        # move by eq. 4.44 in the true flow; the walls turn a vehicle back
        dt = settings.dt_s
        if plant is not None:                  # ... or fly the 6-DOF model at the planned heading
            headings = state[:, 2] + np.clip(rates, -settings.max_rate_rad_s, settings.max_rate_rad_s) * dt
            state[:] = plant.step(headings, settings.speed_m_s, dt, truth.flow if use_flow else None)
        else:
            state[:, 2] += np.clip(rates, -settings.max_rate_rad_s, settings.max_rate_rad_s) * dt
            v = settings.speed_m_s * np.column_stack([np.cos(state[:, 2]), np.sin(state[:, 2])])
            if use_flow:
                v = v + truth.flow(position(state))
            new = state[:, :2] + v * dt
            for a in range(2):
                out = (new[:, a] < 0) | (new[:, a] > size[a])
                new[:, a] = np.clip(new[:, a], 0.0, size[a])
                state[out, 2] = np.where(a == 0, np.pi - state[out, 2], -state[out, 2])
            state[:, :2] = new
            if depth:
                state[:, 3] = np.clip(state[:, 3] + vertical * dt, 0.0, size[2])
        if isinstance(truth, AdvectionDiffusionTruth):
            truth.step(dt)
            truth_inner = truth.concentration(inner)
        paths.append(position(state).copy())
        tv.append(fleet_variance())
        rmse.append(fleet_rmse())
    c = np.abs(truth_inner)
    weighted = float(np.mean([np.sqrt(np.sum(c * (b.mean_at(inner) - truth_inner) ** 2) / np.sum(c)) for b in concs]))
    return FleetResult(np.arange(steps + 1) * settings.dt_s, np.array(paths), np.array(tv), np.array(rmse),
                       weighted, step_ms, min_distance, concs[0].mean.copy(), concs[0].vertex_variance())


class AdvectionDiffusionTruth:
    """A concentration that evolves by dc/dt + chi . grad c = D lap c in the truth's flow
    (the thesis' scenario with its fields coupled), on a fine grid of its own (``cell_m``),
    first-order upwind advection and explicit diffusion with zero-flux walls, sub-stepped to
    keep both stable (Courant <= 0.5, D dt / h^2 <= 0.2). It starts from the plumes of
    ``base`` and shares its flow. The belief is not told any of this."""

    def __init__(self, base: TruthField, size_m, diffusion_m2_s: float = 0.01, cell_m: float = 0.1):
        self.base = base
        self.size = np.asarray(size_m, float)
        self.D = float(diffusion_m2_s)
        self.h = float(cell_m)
        nx, ny = (np.round(self.size / self.h).astype(int) + 1)
        xs, ys = np.arange(nx) * self.h, np.arange(ny) * self.h
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        self.grid = np.stack([X, Y], -1)
        self.c = base.concentration(self.grid)
        self.flow_grid = base.flow(self.grid)
        self.t = 0.0
        self._interp = None          # of the current field, built on first use after a step

    def flow(self, p) -> np.ndarray:
        return self.base.flow(p)

    def step(self, dt_s: float) -> None:
        vmax = np.abs(self.flow_grid).max() + 1e-12
        n = int(np.ceil(max(dt_s * vmax / (0.5 * self.h), dt_s * self.D / (0.2 * self.h ** 2), 1.0)))
        dt = dt_s / n
        u, v = self.flow_grid[..., 0], self.flow_grid[..., 1]
        for _ in range(n):
            c = np.pad(self.c, 1, mode="edge")                 # zero-flux walls
            dxm = (c[1:-1, 1:-1] - c[:-2, 1:-1]) / self.h
            dxp = (c[2:, 1:-1] - c[1:-1, 1:-1]) / self.h
            dym = (c[1:-1, 1:-1] - c[1:-1, :-2]) / self.h
            dyp = (c[1:-1, 2:] - c[1:-1, 1:-1]) / self.h
            adv = (np.where(u > 0, u * dxm, u * dxp) + np.where(v > 0, v * dym, v * dyp))
            lap = (c[2:, 1:-1] + c[:-2, 1:-1] + c[1:-1, 2:] + c[1:-1, :-2] - 4 * c[1:-1, 1:-1]) / self.h ** 2
            self.c = self.c + dt * (self.D * lap - adv)
        self.t += dt_s
        self._interp = None

    def concentration(self, p) -> np.ndarray:
        """Bilinear interpolation of the current field at points (..., 2)."""
        if self._interp is None:
            from scipy.interpolate import RegularGridInterpolator

            self._interp = RegularGridInterpolator((self.grid[:, 0, 0], self.grid[0, :, 1]), self.c,
                                                   bounds_error=False, fill_value=None)
        p = np.asarray(p, float)
        return self._interp(np.clip(p.reshape(-1, 2), 0, self.size)).reshape(p.shape[:-1])
