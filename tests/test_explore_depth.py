"""Exploration in depth layers (issue 22): the three-axis lattice and its beliefs against dense
Gaussian conditioning, the compiled rollouts in depth against a numpy reference, the stratified
scenario's checks, a small seeded fleet, the figure."""

from pathlib import Path

import numpy as np
import pytest

from hippoloc.explore.gmrf import GMRFBelief, Lattice

STRATIFIED = __import__("conftest").REPO / "hippoloc" / "examples" / "scenarios" / "stratified-basin.toml"


def test_a_lattice_in_depth_layers_has_six_neighbours_trilinear_cells_and_no_border_in_z():
    lat = Lattice((4.0, 3.0, 2.0), (5, 4, 3), border=1)
    assert lat.dims == (7, 6, 3) and lat.n == 126 and len(lat.inner()) == 60
    Q = lat.precision(kappa=2.0, alpha=0.01).toarray()
    inner_middle = lat.index(3, 3, 1)                       # inside, in the middle layer: 6 neighbours
    assert np.isclose(Q[inner_middle, inner_middle], 2.0 * 6.01)
    assert np.isclose(Q[lat.index(3, 3, 0), lat.index(3, 3, 0)], 2.0 * 5.01)   # the surface: 5
    assert np.allclose(Q, Q.T) and np.all(np.linalg.eigvalsh(Q) > 0)
    rng = np.random.default_rng(3)
    pts = rng.uniform([0, 0, 0], [4, 3, 2], (20, 3))
    A = lat.observation(pts).toarray()
    assert np.allclose(A.sum(1), 1.0) and (A > 0).sum(1).max() <= 8
    np.testing.assert_allclose(A @ lat.vertices(), pts, atol=1e-12)   # trilinear: reproduces x, y, z
    assert set(lat.vertices()[lat.inner()][:, 2]) == {0.0, 1.0, 2.0}   # the surface and bottom are vertices
    # a cell's corners are its own 8 vertices, numbered as Lattice.cells names them
    corners = lat.cell_corners()
    assert corners.shape == ((6 * 5 * 2), 8)
    idx, _ = lat.cells(pts)
    np.testing.assert_array_equal(corners[lat.cell_number(idx[:, 0])], idx)


def test_gmrf_in_depth_equals_dense_gaussian_conditioning_and_the_sparse_belief():
    from hippoloc.explore.gmrf import SparseGMRFBelief

    lat = Lattice((3.0, 3.0, 2.0), (4, 4, 3), border=1)
    rng = np.random.default_rng(5)
    pts = rng.uniform([0, 0, 0], [3, 3, 2], (12, 3))
    z = rng.normal(0.3, 1.0, 12)
    dense, sparse = GMRFBelief(lat, 0.2, prior_mean=0.1), SparseGMRFBelief(lat, 0.2, prior_mean=0.1, batch=11)
    for k in range(0, 12, 3):
        dense.update(pts[k:k + 3], z[k:k + 3])
        sparse.update(pts[k:k + 3], z[k:k + 3])
    S0 = np.linalg.inv(lat.precision().toarray())
    A = lat.observation(pts).toarray()
    G = S0 @ A.T @ np.linalg.inv(A @ S0 @ A.T + 0.2 * np.eye(12))
    mu = 0.1 + G @ (z - A @ np.full(lat.n, 0.1))
    np.testing.assert_allclose(dense.mean, mu, atol=1e-8)
    np.testing.assert_allclose(dense.cov, S0 - G @ A @ S0, atol=1e-8)
    probe = rng.uniform([-0.5, -0.5, 0], [3.5, 3.5, 2], (30, 3))
    np.testing.assert_allclose(sparse.mean, dense.mean, atol=1e-9)
    np.testing.assert_allclose(sparse.variance_at(probe), dense.variance_at(probe), atol=1e-9)


def _reference_rollout(start, U, W, speed, dt, zmax, flow):
    """Eq. 4.44 with a vertical speed, step by step in numpy (the kernels' reference)."""
    K, N = U.shape
    pos = np.empty((K, N, 3))
    for k in range(K):
        x, y, z, a = start
        for m in range(N):
            a += U[k, m] * dt
            d = flow(np.array([x, y, z]))
            x += (speed * np.cos(a) + d[0]) * dt
            y += (speed * np.sin(a) + d[1]) * dt
            z = min(max(z + W[k, m] * dt, 0.0), zmax)
            pos[k, m] = x, y, z
    return pos


def test_compiled_rollouts_in_depth_match_the_numpy_reference():
    from hippoloc.explore.gmrf import SparseGMRFBelief
    from hippoloc.explore.rollouts import unicycle_block_rollouts, unicycle_variance_rollouts

    lat = Lattice((6.0, 6.0, 2.0), (7, 7, 3))
    rng = np.random.default_rng(8)
    b = GMRFBelief(lat, 0.3)
    b.update(rng.uniform([0, 0, 0], [6, 6, 2], (25, 3)), rng.normal(size=25))
    fx, fy = GMRFBelief(lat, 0.05), GMRFBelief(lat, 0.05)
    pts = rng.uniform([0, 0, 0], [6, 6, 2], (20, 3))
    fx.update(pts, rng.normal(0, 0.2, 20))
    fy.update(pts, rng.normal(0.2, 0.2, 20))
    U = rng.normal(0, 0.3, (6, 12))
    W = rng.normal(0, 0.3, (6, 12))                       # fast enough to reach the surface and bottom
    start = np.array([3.0, 3.0, 1.0, 0.4])
    pos, var = np.empty((6, 12, 3)), np.empty((6, 12))
    unicycle_variance_rollouts(start, U, W, 0.5, 1.0, *lat.kernel_geometry(), 2.0, fx.mean, fy.mean, b.cov, pos, var)
    ref = _reference_rollout(start, U, W, 0.5, 1.0, 2.0, lambda p: [fx.mean_at(p), fy.mean_at(p)])
    np.testing.assert_allclose(pos, ref, atol=1e-10)
    assert pos[..., 2].min() == 0.0 and pos[..., 2].max() == 2.0      # the clamp was exercised
    np.testing.assert_allclose(var, b.variance_at(pos), atol=1e-10)
    # the variance reduction over the inner vertices, against its numpy form
    gain = np.empty((6, 12))
    unicycle_variance_rollouts(start, U, W, 0.5, 1.0, *lat.kernel_geometry(), 2.0, fx.mean, fy.mean, b.cov, pos, gain,
                               b.noise_var, lat.inner())
    idx, w = lat.cells(pos)
    sa = np.einsum("...c,t...c->...t", w, b.cov[:, idx])[..., lat.inner()]
    np.testing.assert_allclose(gain, (sa ** 2).sum(-1) / (b.noise_var + var), rtol=1e-10)
    # the sparse belief's blocks (8 x 8 in depth)
    sb = SparseGMRFBelief(lat, 0.3)
    sb.update(pts[:6], rng.normal(size=6))
    zero = np.zeros(lat.n)
    unicycle_block_rollouts(start, U, W, 0.5, 1.0, *lat.kernel_geometry(), 2.0, zero, zero, sb.blocks, pos, var)
    np.testing.assert_allclose(var, sb.variance_at(pos), atol=1e-12)


def test_a_fleet_in_depth_dives_and_the_planner_beats_a_random_walk_small_seeded():
    """The stratified basin cut to 40 s, seed 0: the vehicles use the depth (the planner's
    vertical speed is a real control), and pi-lookahead and greedy reduce the total variance
    below a random walk's. (The 100-run table is in docs/explore.md.)"""
    import dataclasses

    from hippoloc.explore.scenario import load_scenario

    sc = dataclasses.replace(load_scenario(STRATIFIED), duration_s=40.0)
    runs = {c: sc.run(c, 0) for c in ("pi-lookahead", "greedy", "lawnmower", "random")}
    for c, r in runs.items():
        assert r.paths.shape == (41, 3, 3)
        assert r.paths[..., 2].min() >= 0.0 and r.paths[..., 2].max() <= 3.0
    assert np.ptp(runs["pi-lookahead"].paths[..., 2]) > 1.5          # it dives, not only cruises
    assert np.ptp(runs["lawnmower"].paths[..., 2]) > 2.0              # the yo-yo
    tv = {c: r.total_variance[20:].mean() for c, r in runs.items()}
    assert tv["pi-lookahead"] < tv["random"] and tv["greedy"] < tv["random"]
    # the vehicles' samples are where they were: the belief's mean moved towards the truth
    assert runs["pi-lookahead"].rmse[-1] < runs["pi-lookahead"].rmse[0]


def test_a_plane_in_depth_mode_is_refused_and_depth_has_no_6dof_or_evolving_truth():
    from hippoloc.explore.fleet import explore
    from hippoloc.explore.depth import StratifiedTruth
    from hippoloc.explore.pi_control import PISettings

    lat = Lattice((10.0, 10.0, 3.0), (6, 6, 3))
    with pytest.raises(ValueError, match="max_vertical_m_s > 0"):
        explore(lattice=lat, truth=StratifiedTruth(), duration_s=2.0)
    with pytest.raises(ValueError, match="no evolving truth"):
        explore(lattice=lat, truth=StratifiedTruth(), duration_s=2.0, diffusion_m2_s=0.01,
                settings=PISettings(max_vertical_m_s=0.2))


def _stratified_file(tmp_path, old, new):
    from test_explore import _scenario_file

    return _scenario_file(tmp_path, old, new, STRATIFIED)


@pytest.mark.parametrize("old, new, message", [
    ("size_m = [10.0, 10.0, 3.0]", "size_m = [10.0, 10.0, 3.0, 1.0]", "domain.size_m: [10.0, 10.0, 3.0, 1.0]: expected [x, y]"),
    ("vertices = [12, 12, 5]", "vertices = [12, 12]", "grid.vertices: [12.0, 12.0]: one count per axis of domain.size_m (3)"),
    ("vertices = [12, 12, 5]", "vertices = [12, 12, 1]", "grid.vertices: [12.0, 12.0, 1.0]: expected whole numbers >= 2"),
    ("vertices = [12, 12, 5]", "vertices = [30, 30, 6]", "at most 5000 vertices with the dense belief"),
    ('kind = "stratified"', 'kind = "plumes"', "truth.kind: 'plumes' needs a domain of two axes"),
    ('kind = "stratified"', 'kind = "layered"', "truth.kind: 'layered': expected plumes"),
    ("start_z_m = 0.5", "start_z_m = 3.5", "vehicles.start_z_m: 3.5: expected a depth from 0 to 3 m"),
    ("start_z_m = 0.5", "start_z_m = -0.1", "vehicles.start_z_m: -0.1: expected a depth from 0 to 3 m"),
    ("vertical_speed_m_s = 0.2", "vertical_speed_m_s = 0.0", "vehicles.vertical_speed_m_s: 0 must be > 0"),
    ("[1.5, 3.0, 6.0, 2.8, 2.0]", "[1.5, 3.0, 6.0, 2.0]", "truth.plumes: expected an array of [amplitude, x_m, y_m, z_m"),
    ("[1.5, 3.0, 6.0, 2.8, 2.0]", "[1.5, 3.0, 6.0, 2.8, -2.0]", "truth.plumes: every spread must be > 0"),
    ("thermocline_m = 1.5", "thermocline_m = 3.5", "truth.thermocline_m: 3.5: expected 0 to 3"),
    ("flow_decay_m = 1.5", "flow_decay_m = 0.0", "truth.flow_decay_m: 0 must be > 0"),
    ("tilt = 0.08", "tilt = 0.08\nevolve = true", "truth.evolve: unknown key"),
])
def test_bad_depth_scenarios_are_one_line(tmp_path, old, new, message):
    from hippoloc.errors import HippolocError
    from hippoloc.explore.scenario import load_scenario

    f = _stratified_file(tmp_path, old, new)
    with pytest.raises(HippolocError) as exc:
        load_scenario(f)
    assert message in str(exc.value) and str(exc.value).startswith(str(f)) and "\n" not in str(exc.value)


def test_a_plane_scenario_refuses_the_stratified_truth(tmp_path):
    from hippoloc.errors import HippolocError
    from hippoloc.explore.scenario import load_scenario

    text = (STRATIFIED.parent / "thesis-table-4.1.toml").read_text()
    f = tmp_path / "p.toml"
    f.write_text(text.replace("[truth]", '[truth]\nkind = "stratified"', 1))
    with pytest.raises(HippolocError, match="truth.kind: 'stratified' needs a domain of three axes"):
        load_scenario(f)


def test_explore_run_in_depth_writes_its_figure(tmp_path, capsys):
    import json

    from hippoloc.cli import main

    f = _stratified_file(tmp_path, "duration_s = 120.0", "duration_s = 6.0")
    out, summary = tmp_path / "d.png", tmp_path / "d.json"
    assert main(["explore", "run", str(f), "--controller", "greedy", "--plot", str(out),
                 "--summary-json", str(summary)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 50_000
    s = json.loads(summary.read_text())
    assert s["controller"] == "greedy" and s["total_variance_final"] < 953
    assert "explore stratified-basin with greedy" in capsys.readouterr().out
