"""Figures: replay trajectories (like thesis Figs. 3.13/3.14) and CRLB maps (Fig. 3.8).

matplotlib is imported here, on first use, with the non-interactive Agg backend so that plots
work on a headless Raspberry Pi; files are written atomically.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_path


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".") or "png", dpi=120, bbox_inches="tight")


def plot_replay(path, tank_size_m, beacons_m, t_est, x_est, truth=None, title: str = "") -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 8 * tank_size_m[1] / tank_size_m[0] + 0.8))
    ax.add_patch(plt.Rectangle((0, 0), tank_size_m[0], tank_size_m[1], fill=False, color="0.5"))
    ax.plot(beacons_m[:, 0], beacons_m[:, 1], "k^", ms=9, label="beacons")
    if truth is not None:
        ax.plot(truth["x_m"], truth["y_m"], "r-", lw=1.5, label="ground truth")
    ax.plot(x_est[:, 0], x_est[:, 1], "b.", ms=3, label="estimates")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.set_xlim(-0.1, tank_size_m[0] + 0.1)
    ax.set_ylim(-0.1, tank_size_m[1] + 0.1)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title)
    _save(fig, path)
    plt.close(fig)


def plot_crlb_map(path, tank_size_m, beacons_m, xs, ys, root_trace_m, title: str = "") -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 8 * tank_size_m[1] / tank_size_m[0] + 0.8))
    mesh = ax.pcolormesh(xs, ys, root_trace_m.T, shading="auto", cmap="viridis",
                         vmax=np.percentile(root_trace_m, 95))
    fig.colorbar(mesh, ax=ax, label="sqrt(trace CRLB) [m]")
    ax.contour(xs, ys, root_trace_m.T, colors="w", linewidths=0.6,
               levels=np.percentile(root_trace_m, [10, 30, 50, 70]))
    ax.plot(beacons_m[:, 0], beacons_m[:, 1], "k^", ms=9)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.set_title(title)
    _save(fig, path)
    plt.close(fig)


def plot_calibration(path, result, tank) -> None:
    """Per beacon: RSS against range with the fitted URSM (thesis Fig. 3.11), residuals against
    range, and the map of the mean residual per position (wall reflections show as a bias)."""
    from .em import ursm

    plt = _pyplot()
    n = len(result.fits)
    fig, axes = plt.subplots(3, n, figsize=(3.6 * n, 9.5), squeeze=False)
    pos = result.positions_m
    for j, f in enumerate(result.fits):
        ax = axes[0, j]
        ax.plot(f.ranges_m, f.rss_db, ".", ms=2, color="0.4", label="readings")
        r = np.linspace(max(f.range_min_m, 0.05), f.range_max_m, 200)
        ax.plot(r, ursm.rss_db(r, f.alpha_np_per_m, f.gamma_db), "r-",
                label=f"alpha {f.alpha_np_per_m:.2f} Np/m\nGamma {f.gamma_db:.1f} dB")
        ax.set_title(f"beacon {f.id}")
        ax.set_xlabel("range [m]")
        ax.set_ylabel("RSS [dBFS]")
        ax.legend(fontsize=7)
        ax = axes[1, j]
        ax.plot(f.ranges_m, f.residual_db, ".", ms=2, color="0.4")
        ax.plot(r, 2 * (f.noise_sigma0_db + f.noise_slope_db_per_m * r), "b--", lw=1, label="+-2 sigma(R)")
        ax.plot(r, -2 * (f.noise_sigma0_db + f.noise_slope_db_per_m * r), "b--", lw=1)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xlabel("range [m]")
        ax.set_ylabel("residual [dB]")
        ax.legend(fontsize=7)
        ax = axes[2, j]
        if f.position_bias_db is not None:
            still = f.position_counts >= 2          # stationary positions (a moving reading is alone)
            if still.any():
                bias = f.position_bias_db[still]
                p = pos[f.position_ids[still]]
                lim = max(1.0, float(np.max(np.abs(bias))))
                sc = ax.scatter(p[:, 0], p[:, 1], c=bias, cmap="coolwarm", vmin=-lim, vmax=lim, s=16)
                fig.colorbar(sc, ax=ax, label="mean residual [dB]")
            ax.set_title("bias per position", fontsize=9)
        ax.plot(tank.em.positions[j, 0], tank.em.positions[j, 1], "k^")
        ax.set_xlim(0, tank.tank.size_m[0])
        ax.set_ylim(0, tank.tank.size_m[1])
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def plot_spectrum(path, t_s, f_hz, power_db, bands, title: str) -> None:
    """Waterfall (time down, frequency across) over the mean spectrum, with each beacon's
    search window (shaded) and channel (lines) marked."""
    plt = _pyplot()
    fig, (ax_w, ax_m) = plt.subplots(2, 1, figsize=(10, 8), sharex=True,
                                     gridspec_kw={"height_ratios": [3, 1]})
    f_mhz = f_hz / 1e6
    lo, hi = np.percentile(power_db, [5, 99.9])
    im = ax_w.imshow(power_db, aspect="auto", origin="upper", cmap="viridis", vmin=lo, vmax=hi,
                     extent=(f_mhz[0], f_mhz[-1], t_s[-1], t_s[0]), interpolation="nearest")
    # what a colour means: the scale, on both panels' right so that they keep one x axis
    fig.colorbar(im, ax=[ax_w, ax_m], label="power (dBFS per bin)", shrink=0.75, pad=0.02)
    ax_w.set_ylabel("time (s)")
    ax_w.set_title(title)
    mean = 10 * np.log10(np.mean(10 ** (power_db / 10), axis=0))
    ax_m.plot(f_mhz, mean, lw=0.7, color="k")
    ax_m.set_xlabel("frequency (MHz)")
    ax_m.set_ylabel("mean power (dBFS/bin)")
    for bid, f0, chan, window in bands:
        for ax in (ax_w, ax_m):
            ax.axvspan((f0 - window) / 1e6, (f0 + window) / 1e6, color="tab:orange", alpha=0.12)
            ax.axvline((f0 - chan) / 1e6, color="tab:red", lw=0.6)
            ax.axvline((f0 + chan) / 1e6, color="tab:red", lw=0.6)
        ax_m.annotate(bid, (f0 / 1e6, mean.max()), ha="center", va="bottom", fontsize=8)
    _save(fig, Path(path))
    plt.close(fig)
