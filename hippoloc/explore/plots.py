"""Figures of exploration: belief means with the paths (thesis Fig. 4.6) and the median and
interquartile range of the total predictive variance over time per controller (Fig. 4.7); in
depth layers, horizontal slices and a depth profile."""

from __future__ import annotations

import numpy as np

from ..plots import _pyplot, _save


def plot_run(res, scenario, path) -> None:
    if scenario.lattice.ndim == 3:
        return plot_depth_run(res, scenario, path)
    plt = _pyplot()
    lat = scenario.lattice
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    xs = np.linspace(0, lat.size_m[0], 60)
    ys = np.linspace(0, lat.size_m[1], 60)
    X, Y = np.meshgrid(xs, ys)
    truth = scenario.truth.concentration(np.stack([X, Y], -1))
    axes[0].contourf(X, Y, truth, 20, cmap="viridis")
    axes[0].set_title("true concentration and paths")
    for i in range(res.paths.shape[1]):
        axes[0].plot(res.paths[:, i, 0], res.paths[:, i, 1], "-", lw=1)
        axes[0].plot(*res.paths[-1, i], "o")
    axes[1].semilogy(res.t_s, res.total_variance)
    axes[1].set_xlabel("t (s)"), axes[1].set_ylabel("total predictive variance")
    axes[1].axhline(scenario.crossing_variance, ls="--", c="k", lw=0.8)
    axes[1].set_title("total predictive variance (Fig. 4.7)")
    for a in axes[:1]:
        a.set_aspect("equal"), a.set_xlabel("x (m)"), a.set_ylabel("y (m)")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def _at(values, lattice, points) -> np.ndarray:
    """Vertex values interpolated at points (..., 3) with the belief's own shape functions."""
    idx, w = lattice.cells(points)
    return np.sum(values[idx] * w, axis=-1)


def plot_depth_run(res, scenario, path, depths=None) -> None:
    """A run in depth layers: the truth (top row) and the belief's final mean (middle row) in
    horizontal slices at three depths, with the stretch of each path within half a layer of
    the slice; the final predictive standard deviation in the same slices (bottom row); and on
    the right the depth profile (the horizontal mean of truth and belief against depth, the
    samples' depths as ticks) and the total predictive variance over time."""
    plt = _pyplot()
    lat = scenario.lattice
    L = np.asarray(lat.size_m, float)
    depths = np.linspace(0.15, 0.85, 3) * L[2] if depths is None else np.asarray(depths, float)
    xs, ys = np.linspace(0, L[0], 50), np.linspace(0, L[1], 50)
    X, Y = np.meshgrid(xs, ys)
    fig, axes = plt.subplots(3, len(depths) + 1, figsize=(4 * (len(depths) + 1), 11))
    truth_slices = [scenario.truth.concentration(np.stack([X, Y, np.full_like(X, z)], -1)) for z in depths]
    lo, hi = min(t.min() for t in truth_slices), max(t.max() for t in truth_slices)
    sd = np.sqrt(np.maximum(res.final_variance, 0.0))
    half_layer = lat.spacing[2] / 2
    for c, z in enumerate(depths):
        pts = np.stack([X, Y, np.full_like(X, z)], -1)
        panels = [(truth_slices[c], f"truth at z = {z:.2f} m", (lo, hi), "viridis"),
                  (_at(res.final_mean, lat, pts), f"belief mean at z = {z:.2f} m", (lo, hi), "viridis"),
                  (_at(sd, lat, pts), f"belief std at z = {z:.2f} m", (0, sd.max()), "magma")]
        for r, (field, title, (vmin, vmax), cmap) in enumerate(panels):
            ax = axes[r, c]
            im = ax.contourf(X, Y, field, np.linspace(vmin, vmax + 1e-9, 21), cmap=cmap, extend="both")
            for i in range(res.paths.shape[1]):
                near = np.abs(res.paths[:, i, 2] - z) <= half_layer
                ax.plot(np.where(near, res.paths[:, i, 0], np.nan), np.where(near, res.paths[:, i, 1], np.nan),
                        "w-", lw=1)
            ax.set_title(title, fontsize=9), ax.set_aspect("equal")
            ax.set_xlabel("x (m)"), ax.set_ylabel("y (m)")
            if c == len(depths) - 1:
                fig.colorbar(im, ax=ax, shrink=0.8)
    zs = np.linspace(0, L[2], 40)
    grid = np.stack(np.meshgrid(np.linspace(0, L[0], 25), np.linspace(0, L[1], 25)), -1).reshape(-1, 2)
    prof_t, prof_b = [], []
    for z in zs:
        p = np.column_stack([grid, np.full(len(grid), z)])
        prof_t.append(scenario.truth.concentration(p).mean())
        prof_b.append(_at(res.final_mean, lat, p).mean())
    ax = axes[0, -1]
    ax.plot(prof_t, zs, "k-", label="truth")
    ax.plot(prof_b, zs, "C1--", label="belief")
    samples_z = res.paths[:-1, :, 2].ravel()
    ax.plot(np.full(samples_z.size, min(min(prof_t), min(prof_b))), samples_z, "|", c="C0", alpha=0.3,
            label="sample depths")
    ax.invert_yaxis(), ax.set_xlabel("horizontal mean"), ax.set_ylabel("depth z (m)")
    ax.set_title("depth profile", fontsize=9), ax.legend(fontsize=8)
    ax = axes[1, -1]
    for i in range(res.paths.shape[1]):
        ax.plot(res.t_s, res.paths[:, i, 2], lw=1)
    ax.invert_yaxis(), ax.set_xlabel("t (s)"), ax.set_ylabel("depth z (m)"), ax.set_title("vehicle depths", fontsize=9)
    ax = axes[2, -1]
    ax.semilogy(res.t_s, res.total_variance)
    ax.axhline(scenario.crossing_variance, ls="--", c="k", lw=0.8)
    ax.set_xlabel("t (s)"), ax.set_ylabel("total predictive variance"), ax.set_title("total variance", fontsize=9)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def plot_campaign(records, dt_s: float, crossing: float, path) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 5))
    for c in dict.fromkeys(r["controller"] for r in records):
        tv = np.array([r["total_variance"] for r in records if r["controller"] == c])
        t = np.arange(tv.shape[1]) * dt_s
        q25, q50, q75 = np.percentile(tv, [25, 50, 75], axis=0)
        ax.plot(t, q50, label=f"{c} (median, {len(tv)} runs)")
        ax.fill_between(t, q25, q75, alpha=0.25)
    ax.axhline(crossing, ls="--", c="k", lw=0.8)
    ax.set_yscale("log"), ax.set_xlabel("t (s)"), ax.set_ylabel("total predictive variance")
    ax.set_title("median and IQR over runs (thesis Fig. 4.7)"), ax.legend()
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
