"""Figures of exploration: belief means with the paths (thesis Fig. 4.6) and the median and
interquartile range of the total predictive variance over time per controller (Fig. 4.7)."""

from __future__ import annotations

import numpy as np

from ..plots import _pyplot, _save


def plot_run(res, scenario, path) -> None:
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
