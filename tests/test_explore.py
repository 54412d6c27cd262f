"""Field exploration: the GMRF belief against dense Gaussian conditioning, forgetting against
its closed form, the observation matrix."""

from pathlib import Path

import numpy as np
import pytest

from hippoloc.explore.gmrf import GMRFBelief, Lattice


def test_gmrf_posterior_equals_dense_gaussian_conditioning():
    lat = Lattice((9.0, 9.0), (10, 10), border=1)
    rng = np.random.default_rng(4)
    pts = rng.uniform(0, 9, (40, 2))
    z = rng.normal(0.5, 1.0, 40)
    b = GMRFBelief(lat, noise_var=0.3, prior_mean=0.2)
    b.update(pts[:25], z[:25])
    b.update(pts[25:], z[25:])
    # dense: prior N(mu0, Q^-1), z = A w + N(0, s2 I)
    Q = lat.precision().toarray()
    A = lat.observation(pts).toarray()
    S0 = np.linalg.inv(Q)
    mu0 = np.full(lat.n, 0.2)
    G = S0 @ A.T @ np.linalg.inv(A @ S0 @ A.T + 0.3 * np.eye(40))
    mu = mu0 + G @ (z - A @ mu0)
    S = S0 - G @ A @ S0
    np.testing.assert_allclose(b.mean, mu, atol=1e-8)
    np.testing.assert_allclose(b.cov, S, atol=1e-8)
    # eq. 4.38 along a path: A_tau Sigma A_tau^T
    path = rng.uniform(0, 9, (15, 2))
    At = lat.observation(path).toarray()
    np.testing.assert_allclose(b.variance_at(path), np.diag(At @ S @ At.T), atol=1e-8)
    np.testing.assert_allclose(b.mean_at(path), At @ mu, atol=1e-8)
    # the precision form of eq. 4.37 gives the same
    np.testing.assert_allclose(np.linalg.inv(Q + A.T @ A / 0.3), S, atol=1e-8)


def test_car_precision_and_shape_functions():
    lat = Lattice((4.0, 3.0), (5, 4), border=1)
    Q = lat.precision(kappa=2.0, alpha=0.01).toarray()
    inner = lat.inner()
    assert np.allclose(np.diag(Q)[inner[lat.shape[0] + 1]], 2.0 * 4.01)     # 4 neighbours inside
    assert np.allclose(np.diag(Q)[0], 2.0 * 2.01)                           # a corner: 2
    assert np.allclose(Q, Q.T) and np.all(np.linalg.eigvalsh(Q) > 0)
    A = lat.observation([[1.0, 1.0], [1.5, 2.25]]).toarray()
    assert np.allclose(A.sum(1), 1.0) and (A > 0).sum(1).max() <= 4
    v = lat.vertices()
    np.testing.assert_allclose(A[0] @ v, [1.0, 1.0]) and np.testing.assert_allclose(A[1] @ v, [1.5, 2.25])
    # eq. 4.41: at a vertex only its own shape function is 1
    assert np.isclose(A[0].max(), 1.0)


def test_forgetting_matches_its_closed_form():
    lat = Lattice((5.0, 5.0), (6, 6))
    b = GMRFBelief(lat, noise_var=0.1, prior_mean=1.0)
    b.update([[2.0, 2.0], [3.0, 1.0]], [3.0, -1.0])
    mean1, cov1 = b.mean.copy(), b.cov.copy()
    for _ in range(3):
        b.forget(0.9)
    phi3 = 0.9 ** 3
    np.testing.assert_allclose(b.mean, 1.0 + phi3 * (mean1 - 1.0), atol=1e-12)
    np.testing.assert_allclose(b.cov, phi3 ** 2 * cov1 + (1 - phi3 ** 2) * b.prior_cov, atol=1e-12)
    b.forget(0.0)
    np.testing.assert_allclose(b.cov, b.prior_cov) and np.testing.assert_allclose(b.mean, 1.0)
    with pytest.raises(ValueError):
        b.forget(1.5)


def test_compiled_rollouts_match_the_numpy_reference():
    from hippoloc.explore.pi_control import unicycle_rollout
    from hippoloc.explore.rollouts import unicycle_variance_rollouts

    lat = Lattice()
    rng = np.random.default_rng(1)
    b = GMRFBelief(lat, 0.3)
    b.update(rng.uniform(0, 10, (30, 2)), rng.normal(size=30))
    fx, fy = GMRFBelief(lat, 0.05), GMRFBelief(lat, 0.05)
    pts = rng.uniform(0, 10, (20, 2))
    fx.update(pts, rng.normal(0, 0.2, 20))
    fy.update(pts, rng.normal(0.2, 0.2, 20))
    U = rng.normal(0, 0.3, (7, 15))
    pos, var = np.empty((7, 15, 2)), np.empty((7, 15))
    unicycle_variance_rollouts(np.array([4.0, 6.0, 0.0, -1.0]), U, np.zeros_like(U), 0.5, 1.0,
                               *lat.kernel_geometry(), 0.0, fx.mean, fy.mean, b.cov, pos, var)
    ref, _ = unicycle_rollout((4.0, 6.0, -1.0), U, 0.5, 1.0,
                              lambda p: np.column_stack([fx.mean_at(p), fy.mean_at(p)]))
    np.testing.assert_allclose(pos, ref, atol=1e-10)
    np.testing.assert_allclose(var, b.variance_at(pos), atol=1e-10)


def test_static_belief_case_of_eq_4_45_reaches_the_cost_minimum():
    """One vehicle at (8, 2), the known cost -20 exp(-((x-3)^2 + (y-7)^2)/5): path integral
    control brings it to the minimum, where it circles (constant speed, Fig. 4.4). The thesis
    gives no start heading; facing north it works, facing east (away) it does not: at (8, 2)
    the cost is 1e-3 of its depth and no rollout of the 15 s horizon turns far enough to see
    the minimum."""
    from hippoloc.explore.pi_control import PIController, PISettings

    ctrl = PIController(PISettings(), np.random.default_rng(0))

    def cost(pos):
        return -20 * np.exp(-((pos[..., 0] - 3) ** 2 + (pos[..., 1] - 7) ** 2) / 5)

    state = np.array([8.0, 2.0, np.pi / 2])
    dist = []
    for _ in range(60):
        u, _ = ctrl.plan(state, cost)
        state[2] += u
        state[:2] += 0.5 * np.array([np.cos(state[2]), np.sin(state[2])])
        dist.append(np.hypot(state[0] - 3, state[1] - 7))
    assert dist[0] > 5 and max(dist[-20:]) < 1.5


def test_pi_gmrf_explores_faster_than_a_random_walk_small_seeded():
    """The thesis case (Table 4.1), seeds 0-3: the seeded miniature of the 100-run study (the
    gap is wide: 31.9 against 54.2 on the medians of 100 runs, so four seeds tell).
    Total predictive variance averaged over the second half of the mission."""
    from hippoloc.explore.fleet import explore

    pi = [explore(controller="pi", seed=s).total_variance[60:].mean() for s in range(4)]
    rw = [explore(controller="random", seed=s).total_variance[60:].mean() for s in range(4)]
    assert np.percentile(pi, 75) < np.percentile(rw, 50), (pi, rw)


SCENARIO = __import__("conftest").REPO / "hippoloc" / "examples" / "scenarios" / "thesis-table-4.1.toml"


def _short_scenario(tmp_path):
    """The thesis case cut to 30 s: what the campaign tests check (resumption, Dask against
    serial, the summary's keys) does not depend on the mission's length, and the whole case
    made these two tests a fifth of the suite's time."""
    return _scenario_file(tmp_path, "duration_s = 120.0", "duration_s = 30.0")


def _scenario_file(tmp_path, old, new, source=SCENARIO):
    """``source`` (the thesis case) with ``old`` replaced by ``new``, as tmp_path/s.toml."""
    text = source.read_text()
    assert old in text
    f = tmp_path / "s.toml"
    f.write_text(text.replace(old, new, 1))
    return f


@pytest.mark.parametrize("old, new, message", [
    ("vertices = [12, 12]", "vertices = [1, 12]", "grid.vertices: [1.0, 12.0]: expected whole numbers >= 2"),
    ("R = 5.0", "R = 5.0\nfield_cost = \"entropy\"", "pi.field_cost: 'entropy': expected one of variance, "),
    ("R = 5.0", "R = 5.0\ndiscount = 0.0", "pi.discount: 0.0: expected a factor in (0, 1]"),
    ("R = 5.0", "R = 5.0\nseeded_rates = -1", "pi.seeded_rates: -1 must be from 0 to 1000"),
    ("vertices = [12, 12]", "vertices = [100, 100]", "at most 5000 vertices"),
    ("concentration_var = 0.3", "concentration_var = 0.0", "measurement.concentration_var: 0 must be > 0"),
    ("flow_var = 0.05", "flow_var = -1", "measurement.flow_var: -1 must be > 0"),
    ("start_y_m = 9.5", "start_y_m = 12.0", "vehicles.start_y_m: vehicles would start outside the domain"),
    ("count = 3", "count = 3\ncolour = 1", "vehicles.colour: unknown key"),
    ("size_m = [10.0, 10.0]", "size_m = [10.0, 0.0]", "domain.size_m: [10.0, 0.0]: every side must be > 0"),
    ("[2.0, 3.0, 3.0, 4.0]", "[nan, 3.0, 3.0, 4.0]", "truth.plumes: every value must be finite"),
    ("[2.0, 3.0, 3.0, 4.0]", "[2.0, 3.0, 3.0, -4.0]", "truth.plumes: every spread must be > 0"),
    ("b_coop = 4.0", "b_coop = -1.0", "pi.b_coop: -1.0 must be >= 0"),
    ("R = 5.0", "R = inf", "pi.R: expected a finite number"),
    ("horizon = 15", "horizon = 0", "pi.horizon: 0 must be from 1 to 1000"),
    ("rollouts = 15", "rollouts = 99999999", "pi.rollouts: 99999999 must be from 1 to 100000"),
    ("duration_s = 120.0", "duration_s = 1e300", "mission.duration_s: 1e+300 must be > 0 and <= 100000"),
    ("duration_s = 120.0", "duration_s = 0.0", "mission.duration_s: 0 must be > 0"),
])
def test_bad_scenario_files_are_one_line(tmp_path, old, new, message):
    from hippoloc.errors import HippolocError
    from hippoloc.explore.scenario import load_scenario

    f = _scenario_file(tmp_path, old, new)
    with pytest.raises(HippolocError) as exc:
        load_scenario(f)
    assert message in str(exc.value) and str(exc.value).startswith(str(f)) and "\n" not in str(exc.value)


def test_campaign_on_dask_equals_serial_and_resumes_after_a_kill(tmp_path, capsys):
    import json

    from hippoloc.cli import main
    from hippoloc.explore.campaigns import explore_campaign

    scenario = _short_scenario(tmp_path)
    serial = explore_campaign(scenario, ["pi", "greedy"], 3, tmp_path / "serial", serial=True)
    dask = explore_campaign(scenario, ["pi", "greedy"], 3, tmp_path / "dask", workers=2)
    assert serial == dask and len(serial) == 6
    # a campaign killed after 4 runs, the 5th line cut short: the re-run keeps the 4, does 2
    runs = tmp_path / "killed" / "runs.jsonl"
    runs.parent.mkdir()
    lines = (tmp_path / "serial" / "runs.jsonl").read_text().splitlines()
    runs.write_text("\n".join(lines[:4]) + "\n" + lines[4][:50])
    done = {(json.loads(x)["controller"], json.loads(x)["seed"]) for x in lines[:4]}
    calls = []
    import hippoloc.explore.campaigns as camp
    orig = camp.explore_run
    camp.explore_run = lambda t: calls.append(t[1:]) or orig(t)
    try:
        again = explore_campaign(scenario, ["pi", "greedy"], 3, tmp_path / "killed", serial=True)
    finally:
        camp.explore_run = orig
    assert again == serial and len(calls) == 2 and not done & set(calls)
    assert len(runs.read_text().splitlines()) == 6
    # the command: summary keys per controller
    out = tmp_path / "s.json"
    assert main(["explore", "campaign", str(scenario), "--runs", "3", "--controllers", "pi,greedy",
                 "--out", str(tmp_path / "serial"), "--serial", "--summary-json", str(out)]) == 0
    s = json.loads(out.read_text())
    for c in ("pi", "greedy"):
        assert {"runs", "total_variance_p25", "total_variance_p50", "total_variance_p75",
                "crossing_time_p50_s", "rmse_p50"} <= set(s[c]) and s[c]["runs"] == 3
    capsys.readouterr()
    assert main(["explore", "campaign", str(scenario), "--controllers", "pi,boat", "--out", str(tmp_path / "x")]) == 2
    assert "--controllers 'pi,boat': expected" in capsys.readouterr().err


def test_advection_diffusion_truth_against_closed_forms():
    """Pure diffusion of a Gaussian plume a exp(-r^2/s): amplitude a s / (s + 4 D t), mass
    kept by the zero-flux walls; a uniform flow carries the plume's peak by v t."""
    from hippoloc.explore.fleet import AdvectionDiffusionTruth, TruthField

    still = AdvectionDiffusionTruth(TruthField(plumes=((1.0, 5.0, 5.0, 1.0),), flow_peak_m_s=0.0), (10, 10), 0.02, 0.05)
    m0 = still.c.sum()
    for _ in range(10):
        still.step(1.0)
    assert abs(still.c.sum() / m0 - 1) < 1e-9
    assert still.concentration(np.array([5.0, 5.0])) == pytest.approx(1.0 / (1 + 4 * 0.02 * 10), rel=0.01)
    moving = AdvectionDiffusionTruth(TruthField(plumes=((1.0, 5.0, 3.0, 1.0),), flow_peak_m_s=0.2, flow_width_m=1e6),
                                     (10, 10), 0.0, 0.05)
    for _ in range(10):
        moving.step(1.0)
    i, j = np.unravel_index(np.argmax(moving.c), moving.c.shape)
    assert moving.grid[i, j, 0] == pytest.approx(5.0) and moving.grid[i, j, 1] == pytest.approx(5.0, abs=0.1)


def test_limited_communication_gives_each_vehicle_its_own_belief():
    from hippoloc.explore.fleet import explore

    shared = explore(controller="greedy", seed=3, duration_s=20.0)
    alone = explore(controller="greedy", seed=3, duration_s=20.0, packet_loss=1.0)   # nothing gets through
    near = explore(controller="greedy", seed=3, duration_s=20.0, comm_radius_m=2.0)
    # on its own each vehicle learns from a third of the samples: more variance left
    assert alone.total_variance[-1] > near.total_variance[-1] > shared.total_variance[-1] * 0.99
    assert alone.total_variance[-1] > 1.2 * shared.total_variance[-1]


def test_sparse_belief_equals_the_dense_one():
    from hippoloc.explore.gmrf import SparseGMRFBelief

    lat = Lattice((9.0, 9.0), (10, 10))
    rng = np.random.default_rng(7)
    dense, sparse = GMRFBelief(lat, 0.3, prior_mean=0.1), SparseGMRFBelief(lat, 0.3, prior_mean=0.1, batch=17)
    for _ in range(4):                              # batches of 3, as a fleet's steps
        pts, z = rng.uniform(0, 9, (3, 2)), rng.normal(size=3)
        dense.update(pts, z)
        sparse.update(pts, z)
    probe = rng.uniform(-0.5, 9.5, (50, 2))
    np.testing.assert_allclose(sparse.mean, dense.mean, atol=1e-9)
    np.testing.assert_allclose(sparse.variance_at(probe), dense.variance_at(probe), atol=1e-9)
    np.testing.assert_allclose(sparse.vertex_variance(), np.diag(dense.cov), atol=1e-9)
    assert sparse.total_variance() == pytest.approx(dense.total_variance(), abs=1e-8)


def test_block_rollouts_match_the_sparse_belief():
    from hippoloc.explore.gmrf import SparseGMRFBelief
    from hippoloc.explore.rollouts import unicycle_block_rollouts

    lat = Lattice((10.0, 10.0), (15, 12))
    rng = np.random.default_rng(2)
    b = SparseGMRFBelief(lat, 0.3)
    b.update(rng.uniform(0, 10, (6, 2)), rng.normal(size=6))
    U = rng.normal(0, 0.3, (9, 15))
    pos, var = np.empty((9, 15, 2)), np.empty((9, 15))
    zero = np.zeros(lat.n)
    unicycle_block_rollouts(np.array([2.0, 8.0, 0.0, -1.0]), U, np.zeros_like(U), 0.5, 1.0,
                            *lat.kernel_geometry(), 0.0, zero, zero, b.blocks, pos, var)
    np.testing.assert_allclose(var, b.variance_at(pos), atol=1e-12)


def test_a_fleet_on_a_large_sparse_lattice(tmp_path, capsys):
    from hippoloc.cli import main
    from hippoloc.explore.fleet import explore

    r = explore(controller="pi", seed=0, belief="sparse", duration_s=10.0, lattice=Lattice((10.0, 10.0), (50, 50)))
    assert r.total_variance[-1] < 0.9 * r.total_variance[0]
    f = _scenario_file(tmp_path, "vertices = [12, 12]", 'vertices = [80, 80]\nbelief = "sparse"')
    assert main(["explore", "run", str(f), "--controller", "greedy"]) == 2
    assert "greedy needs the dense belief" in capsys.readouterr().err
    f = _scenario_file(tmp_path, "vertices = [12, 12]", "vertices = [80, 80]")
    assert main(["explore", "run", str(f)]) == 2
    assert "at most 5000 vertices with the dense belief" in capsys.readouterr().err


def test_a_campaign_killed_for_real_resumes_with_only_the_missing_runs(tmp_path):
    import json
    import os
    import signal
    import subprocess
    import sys
    import time

    from hippoloc.explore.campaigns import explore_campaign

    scenario = _short_scenario(tmp_path)
    out = tmp_path / "c"
    runs = out / "runs.jsonl"
    proc = subprocess.Popen([sys.executable, "-m", "hippoloc", "explore", "campaign", str(scenario), "--runs", "6",
                             "--controllers", "pi", "--out", str(out), "--serial"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not runs.exists() or len(runs.read_text().splitlines()) < 2):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    before = []
    for line in runs.read_text().splitlines():
        try:
            before.append(json.loads(line))
        except json.JSONDecodeError:              # the kill may cut the last line short
            pass
    assert 2 <= len(before) < 6
    again = explore_campaign(scenario, ["pi"], 6, out, serial=True)
    assert [r["seed"] for r in again] == list(range(6))
    for r in before:                                  # what the killed run wrote is kept as it was
        assert r in again
    fresh = explore_campaign(scenario, ["pi"], 6, tmp_path / "fresh", serial=True)
    assert again == fresh


def test_a_second_campaign_into_the_same_folder_is_refused_while_the_first_runs(tmp_path):
    """Two real processes on one runs.jsonl would compute and record each run twice (issue
    32): the second is refused at once naming the first's pid, and the first's file holds
    every run once."""
    import json
    import subprocess
    import sys
    import time

    scenario = _short_scenario(tmp_path)
    out = tmp_path / "c"
    runs = out / "runs.jsonl"
    cmd = [sys.executable, "-m", "hippoloc", "explore", "campaign", str(scenario), "--runs", "10",
           "--controllers", "pi", "--out", str(out), "--serial"]
    first = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not runs.exists() and first.poll() is None:
        time.sleep(0.02)
    second = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    still_running = first.poll() is None
    assert first.wait(timeout=300) == 0, first.stderr.read().decode()
    assert still_running
    assert second.returncode == 2, second.stderr
    err = second.stderr.strip().splitlines()
    assert len(err) == 1 and f"a campaign is being written here by pid {first.pid}" in err[0], err
    seeds = [json.loads(line)["seed"] for line in runs.read_text().splitlines()]
    assert seeds == list(range(10))


def test_sequential_rollout_gains_sum_to_the_paths_exact_reduction():
    """unicycle_sequential_rollouts scores each step given the rollout's earlier samples: the
    gains of a rollout sum to the drop in total inner variance after all of its samples
    (GMRFBelief.covariance_after), and its first step's gain is the single-point gain; a
    rollout that stays on one spot gains less on each later sample (a cell counted once)."""
    from hippoloc.explore.rollouts import unicycle_sequential_rollouts, unicycle_variance_rollouts

    lat = Lattice()
    b = GMRFBelief(lat, 0.3)
    rng = np.random.default_rng(1)
    b.update(rng.uniform(0, 10, (20, 2)), rng.normal(0, 1, 20))
    K, N = 4, 6
    U = rng.normal(0, 0.3, (K, N))
    geometry = (0.5, 1.0, *lat.kernel_geometry(), 0.0)
    start, W = np.array([5.0, 5.0, 0.0, 0.3]), np.zeros_like(U)
    zero, inner = np.zeros(lat.n), lat.inner()
    pos, gain, work = np.empty((K, N, 2)), np.empty((K, N)), np.empty((N, lat.n))
    unicycle_sequential_rollouts(start, U, W, *geometry, zero, zero, b.cov, pos, gain, b.noise_var, inner, work)
    pos1, point = np.empty((K, N, 2)), np.empty((K, N))
    unicycle_variance_rollouts(start, U, W, *geometry, zero, zero, b.cov, pos1, point, b.noise_var, inner)
    total = np.trace(b.cov[np.ix_(inner, inner)])
    for k in range(K):
        after = b.covariance_after(pos[k])
        assert gain[k].sum() == pytest.approx(total - np.trace(after[np.ix_(inner, inner)]), rel=1e-9)
    np.testing.assert_allclose(gain[:, 0], point[:, 0], rtol=1e-12)
    assert np.all(gain[:, 1:].sum(axis=1) < point[:, 1:].sum(axis=1))
    # the belief itself is not touched by covariance_after
    assert b.measurements == 20


def test_pi_lookahead_beats_greedy_small_seeded():
    """Issue 22's planner against the strongest baseline, the thesis case, seeds 0-3 (the
    miniature of studies/explore_baselines.py's 100 runs): lower second-half total variance
    on the median and on at least 3 of the 4 paired seeds."""
    from hippoloc.explore.fleet import explore

    look = np.array([explore(controller="pi-lookahead", seed=s).metrics()["total_variance_second_half"] for s in range(4)])
    greedy = np.array([explore(controller="greedy", seed=s).metrics()["total_variance_second_half"] for s in range(4)])
    assert np.median(look) < np.median(greedy), (look, greedy)
    assert np.sum(look < greedy) >= 3, (look, greedy)


def test_pi_lookahead_with_forgetting_splits_the_field_and_beats_greedy_small_seeded():
    """On the evolving field with forgetting (advection-diffusion.toml), seed 0: pi-lookahead
    (each vehicle's gain over its own territory, horizon 3) below greedy's second-half total
    variance, the plane's pi-lookahead (no territories, horizon 5) above it (measured: 57.3
    and 61.2 against greedy's 59.4; seeds 0-23 and 0-99 in docs/explore.md)."""
    from hippoloc.explore.scenario import load_scenario

    sc = load_scenario(SCENARIO.parent / "advection-diffusion.toml")

    def second_half(controller):
        return sc.run(controller, 0).metrics()["total_variance_second_half"]

    look, greedy = second_half("pi-lookahead"), second_half("greedy")
    assert look < greedy, (look, greedy)
    import hippoloc.explore.fleet as fleet

    saved = fleet.LOOKAHEAD_FORGETTING
    fleet.LOOKAHEAD_FORGETTING = {}                 # the plane's pi-lookahead
    try:
        whole = second_half("pi-lookahead")
    finally:
        fleet.LOOKAHEAD_FORGETTING = saved
    assert whole > greedy, (whole, greedy)


@pytest.mark.parametrize("field_cost", ["sequential", "joint"])
def test_the_sequential_and_joint_field_costs_run_from_a_scenario_file(tmp_path, field_cost):
    from hippoloc.explore.scenario import load_scenario

    f = _scenario_file(tmp_path, "R = 5.0", f'R = 5.0\nfield_cost = "{field_cost}"\nhorizon_note = 0')
    f.write_text(f.read_text().replace("horizon_note = 0\n", "").replace("duration_s = 120.0", "duration_s = 12.0"))
    sc = load_scenario(f)
    assert sc.field_cost == field_cost
    m = sc.run("pi", 0).metrics()
    assert np.isfinite(m["total_variance_second_half"]) and m["total_variance_final"] < 825


def test_a_campaign_on_a_dask_scheduler_started_as_a_user_would(tmp_path, capsys):
    """Issue 22: `dask scheduler` and two `dask worker` processes, started from the command line
    as a user does on a cluster; `explore campaign --dask ADDRESS` runs on them and its records
    equal the serial run's."""
    import json
    import socket
    import subprocess
    import sys
    import time

    from hippoloc.cli import main

    dask = str(Path(sys.executable).with_name("dask"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    env = {**__import__("os").environ, "OMP_NUM_THREADS": "1"}
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--dashboard-address", "127.0.0.1:0"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, env=env)]
    try:
        for _ in range(2):
            procs.append(subprocess.Popen([dask, "worker", address, "--nthreads", "1", "--no-dashboard"],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env))
        from dask.distributed import Client

        deadline = time.monotonic() + 60
        while True:                          # until both workers have joined (seconds, not a pace)
            try:
                with Client(address, timeout=5) as c:
                    if len(c.scheduler_info()["workers"]) == 2:
                        break
            except OSError:
                pass
            assert time.monotonic() < deadline, "the workers never joined the scheduler"
            time.sleep(0.5)
        scenario = _short_scenario(tmp_path)
        assert main(["explore", "campaign", str(scenario), "--runs", "2", "--controllers", "pi-lookahead,greedy",
                     "--out", str(tmp_path / "cluster"), "--dask", address]) == 0
        assert main(["explore", "campaign", str(scenario), "--runs", "2", "--controllers", "pi-lookahead,greedy",
                     "--out", str(tmp_path / "serial"), "--serial"]) == 0

        def records(d):
            return sorted((json.loads(x) for x in (tmp_path / d / "runs.jsonl").read_text().splitlines()),
                          key=lambda r: (r["controller"], r["seed"]))
        assert records("cluster") == records("serial") and len(records("serial")) == 4
        with Client(address, timeout=5) as c:        # and the runs were the scheduler's
            prefixes = c.run_on_scheduler(lambda dask_scheduler: list(dask_scheduler.task_prefixes))
        assert "explore_run" in prefixes, prefixes
    finally:
        for p in procs[::-1]:
            p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
    capsys.readouterr()


def test_the_free_design_bound_lies_below_every_controller_small():
    """studies/explore_bound.py's floor, small: 3 x 12 samples of a greedy A-optimal design on
    a 0.5 m grid, free of motion limits, leave less total variance than any controller's
    fleet after 12 s of the thesis case (seed 0)."""
    import importlib.util

    from hippoloc.explore.fleet import explore

    spec = importlib.util.spec_from_file_location("explore_bound", Path(__file__).resolve().parents[1] / "studies" / "explore_bound.py")
    bound = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bound)
    g = np.arange(0.0, 10.0 + 1e-9, 0.5)
    cands = np.array([(x, y) for x in g for y in g])
    series = bound.greedy_design(GMRFBelief(Lattice(), 0.3), cands, 36, 3)
    assert len(series) == 13 and np.all(np.diff(series) < 0)
    for c in ("pi-lookahead", "greedy", "lawnmower"):
        tv = explore(controller=c, seed=0, duration_s=12.0).total_variance
        assert series[-1] < tv[-1], (c, series[-1], tv[-1])


def test_the_vehicles_limits_come_from_its_6dof_model_and_the_plans_fly_on_it():
    """Issue 22: the unicycle's limits and time constants derived from the vehicle file's 6-DOF
    model under the velocity loop; the thesis case's fleet (pi-lookahead, seed 0, 40 s) flown
    on that model reaches at least 90 % of the variance reduction, from the first step's
    belief, of the same plans on the planner's own unicycle."""
    from hippoloc.explore.fleet import explore
    from hippoloc.explore.vehicle_model import derive_limits
    from hippoloc.vehicle import default_vehicle

    lim = derive_limits(default_vehicle(), 0.5)
    assert lim.max_speed_m_s > 0.5 and lim.max_rate_rad_s > 1.0        # the HippoCampus out-turns the plan
    assert 0.05 < lim.speed_tau_s < 2.0 and 0.05 < lim.heading_tau_s < 2.0
    kin = explore(controller="pi-lookahead", seed=0, duration_s=40.0).total_variance
    six = explore(controller="pi-lookahead", seed=0, duration_s=40.0, vehicle=default_vehicle()).total_variance
    h = len(kin) // 2
    assert (kin[1] - six[h:].mean()) / (kin[1] - kin[h:].mean()) >= 0.9, (kin[h:].mean(), six[h:].mean())


def test_rollouts_with_the_vehicles_first_order_response_predict_its_6dof_flight_better():
    """The rollouts' first-order heading and speed response (issue 22): its closed form on one
    step, and against the 6-DOF model flown under the velocity loop (SixDofPlant), the same
    heading-rate sequences (six, from rest and from cruise) each predicted closer, and on
    average 1.25x closer (mean position error), than by the unicycle that turns and reaches its
    speed at once."""
    from hippoloc.explore.rollouts import unicycle_variance_rollouts
    from hippoloc.explore.vehicle_model import SixDofPlant, derive_limits
    from hippoloc.vehicle import default_vehicle

    lat = Lattice((20.0, 20.0), (5, 5))
    cov, zero = np.eye(lat.n), np.zeros(lat.n)

    def predict(start, U):
        pos, var = np.empty((1, U.shape[1], 2)), np.empty((1, U.shape[1]))
        unicycle_variance_rollouts(start, U, np.zeros_like(U), 0.5, 1.0, *lat.kernel_geometry(), 0.0, zero, zero,
                                   cov, pos, var)
        return pos[0]

    # one step, straight on from rest with tau_v = 1 s: the mean speed is 0.5 (1 - (1 - e^-1))
    p = predict(np.array([10.0, 10.0, 0.0, 0.0, 0.0, 0.5, 1.0]), np.zeros((1, 1)))
    assert p[0, 0] - 10.0 == pytest.approx(0.5 * (1 - (1 - np.exp(-1.0))), rel=1e-12)
    # over several steps the speed state carries on: from rest, straight, the closed form of a
    # first-order response, x(t) = v (t - tau (1 - e^(-t/tau))), at every step; and each
    # rollout starts from the vehicle's own speed, not from what the one before left (dense
    # and block kernels alike)
    p = predict(np.array([10.0, 10.0, 0.0, 0.0, 0.0, 0.5, 1.0]), np.zeros((1, 4)))
    t = np.arange(1, 5)
    np.testing.assert_allclose(p[:, 0] - 10.0, 0.5 * (t - (1 - np.exp(-t))), rtol=1e-12)
    from hippoloc.explore.gmrf import SparseGMRFBelief
    from hippoloc.explore.rollouts import unicycle_block_rollouts

    start, U2 = np.array([10.0, 10.0, 0.0, 0.2, 0.1, 0.5, 1.0]), np.full((2, 4), 0.3)
    for kernel, field in ((unicycle_variance_rollouts, cov), (unicycle_block_rollouts, SparseGMRFBelief(lat, 0.3).blocks)):
        pos2, var2 = np.empty((2, 4, 2)), np.empty((2, 4))
        kernel(start, U2, np.zeros_like(U2), 0.5, 1.0, *lat.kernel_geometry(), 0.0, zero, zero, field, pos2, var2)
        np.testing.assert_array_equal(pos2[0], pos2[1])
    # time constants of 0 are the unicycle, bit for bit
    U = np.full((1, 3), 0.7)
    np.testing.assert_array_equal(predict(np.array([10.0, 10.0, 0.0, 0.3, 0.5, 0.0, 0.0]), U),
                                  predict(np.array([10.0, 10.0, 0.0, 0.3]), U))
    vehicle = default_vehicle()
    lim = derive_limits(vehicle, 0.5)
    rng = np.random.default_rng(0)
    errors = []
    for trial in range(6):                       # from rest and from cruise, alternately
        U = rng.uniform(-1, 1, (1, 10))
        plant = SixDofPlant(vehicle, np.array([[10.0, 10.0, 0.0]]), 0.5, (20.0, 20.0))
        st = plant.states()[0]
        for _ in range(3 if trial % 2 else 0):
            st = plant.step([st[2]], 0.5, 1.0)[0]
        v0, s, flown = plant.speeds()[0], st.copy(), []
        for m in range(U.shape[1]):
            s = plant.step([s[2] + U[0, m]], 0.5, 1.0)[0]
            flown.append(s[:2].copy())
        errors.append([np.linalg.norm(predict(start, U) - flown, axis=1).mean() for start in
                       (np.array([*st[:2], 0.0, st[2]]),
                        np.array([*st[:2], 0.0, st[2], v0, lim.heading_tau_s, lim.speed_tau_s]))])
    unicycle, lagged = np.array(errors).T
    assert np.all(lagged < unicycle), errors
    assert unicycle.mean() > 1.25 * lagged.mean(), errors       # measured: 1.61x (12 sequences: 1.54x)


def test_a_campaign_that_fails_before_its_first_run_leaves_nothing(tmp_path, monkeypatch):
    """A scenario that failed in every run left camp/ with an empty runs.jsonl (issue 32):
    what the failed campaign made goes; a folder with earlier runs keeps them."""
    import hippoloc.explore.campaigns as campaigns
    from hippoloc.errors import HippolocError

    def failing(task):
        raise HippolocError("the run failed")

    scenario = _short_scenario(tmp_path)
    monkeypatch.setattr(campaigns, "explore_run", failing)
    out = tmp_path / "camp"
    with pytest.raises(HippolocError):
        campaigns.explore_campaign(scenario, ["random"], 2, out, serial=True)
    assert not out.exists()
    monkeypatch.undo()
    campaigns.explore_campaign(scenario, ["random"], 1, out, serial=True)
    before = (out / "runs.jsonl").read_text()
    monkeypatch.setattr(campaigns, "explore_run", failing)
    with pytest.raises(HippolocError):
        campaigns.explore_campaign(scenario, ["random"], 2, out, serial=True)
    assert (out / "runs.jsonl").read_text() == before
