"""``hippoloc crlb``, ``hippoloc rss`` and ``hippoloc spectrum``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import HippolocError
from ..commandline import EXAMPLES, check_outputs, in_range


def add_crlb_parser(sub, fmt) -> None:
    cr = sub.add_parser("crlb", help="map the Cramer-Rao bound of EM localization over the tank",
                        description="Cramer-Rao lower bound of one RSS reading (eq. 3.21) over "
                                    "the horizontal plane of the tank, like thesis Fig. 3.8.",
                        epilog=EXAMPLES["crlb"], formatter_class=fmt)
    cr.add_argument("tank", type=Path, help="tank config (TOML)")
    cr.add_argument("--calibration", type=Path, help="calibration file (default: the config prior)")
    cr.add_argument("--depth", type=float, help="plane depth in m (default: mean beacon depth)")
    cr.add_argument("--resolution", type=float, default=0.05, help="grid step in m (default 0.05)")
    cr.add_argument("--plot", type=Path, help="map figure to write")
    cr.add_argument("--sensor", choices=("em", "acoustic"), default="em",
                    help="em: one RSS reading; acoustic: one schedule cycle of TDOAs (default em)")
    cr.add_argument("--tdoa-sigma-us", type=float, default=2.0,
                    help="acoustic: TDOA noise in microseconds (default 2)")
    cr.set_defaults(func=_crlb)


def add_rss_parser(sub, fmt) -> None:
    rs = sub.add_parser("rss", help="RSS per reading and beacon, with why each is valid or not",
                        description="Read a dataset's I/Q as replay does and write one row per "
                                    "reading and beacon: t_s, beacon, rss_db, snr_db, offset_hz, "
                                    "valid, reason (ok, low snr, wide, two tones, unstable, "
                                    "clipped; docs/em-signal-chain.md).",
                        epilog=EXAMPLES["rss"], formatter_class=fmt)
    rs.add_argument("dataset", type=Path, help="dataset directory with [iq]")
    rs.add_argument("--out", type=Path, required=True, help="CSV to write")
    rs.set_defaults(func=_rss)


def add_spectrum_parser(sub, fmt) -> None:
    sp = sub.add_parser("spectrum", help="waterfall and mean spectrum of the band, beacons marked",
                        description="The band over time (one row per reading) and its mean, with "
                                    "each beacon's search window shaded and channel marked.",
                        epilog=EXAMPLES["spectrum"], formatter_class=fmt)
    sp.add_argument("dataset", type=Path, help="dataset directory with [iq]")
    sp.add_argument("--plot", type=Path, required=True, help="figure to write (.png, .pdf, .svg)")
    sp.add_argument("--fft-size", type=int, default=1024, help="bins across the band (default 1024)")
    sp.set_defaults(func=_spectrum)


COMMANDS = {"crlb": add_crlb_parser, "rss": add_rss_parser, "spectrum": add_spectrum_parser}


def _crlb(args) -> int:
    from ..calibration.file import load_calibration
    from ..config import load_tank_config
    from ..em.model import RssModel
    from ..estimation.crlb import crlb_map

    tank = load_tank_config(args.tank)
    in_range(args.resolution, "--resolution", 1e-3, 10.0, "m")
    in_range(args.tdoa_sigma_us, "--tdoa-sigma-us", 1e-3, 1e4, "us")    # 0 would bound at 0 cm
    in_range(args.depth, "--depth", 0.0, float(tank.tank.size_m[2]), "m (the tank's depth)")
    cells = np.prod(np.ceil(np.asarray(tank.tank.size_m[:2]) / args.resolution) + 1)
    if cells > 4e6:
        raise HippolocError(f"--resolution {args.resolution} m makes {cells:.3g} grid points over the "
                            "tank; give 1 mm or more per 2 m of tank")
    cal = load_calibration(args.calibration) if args.calibration else None
    if args.sensor == "acoustic":
        from ..acoustic.chain import calibrated_sound_speed
        from ..acoustic.model import TdoaModel
        from ..acoustic.simulate import sound_speed_for
        from ..estimation.crlb import root_trace

        if tank.acoustic is None:
            raise HippolocError("no [acoustic] section to map the TDOA bound for", args.tank)
        ids = [b.id for b in tank.acoustic.beacons]
        beacons = np.array([b.position_m for b in tank.acoustic.beacons])
        z = args.depth if args.depth is not None else float(beacons[:, 2].mean()) + 0.2
        c = calibrated_sound_speed(cal, "water", args.calibration)          # the tank's medium: the bound is for water
        if c is None:
            c = sound_speed_for(tank, "water", z)
        model = TdoaModel(beacons, c, 2, z)
        order = [ids.index(b) for b in tank.acoustic.schedule.order]
        pairs = list(zip(order, order[1:] + order[:1]))
        xs = np.arange(args.resolution / 2, tank.tank.size_m[0], args.resolution)
        ys = np.arange(args.resolution / 2, tank.tank.size_m[1], args.resolution)
        g = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)
        m = root_trace(np.linalg.pinv(model.fisher(g, pairs, args.tdoa_sigma_us * 1e-6)))
        hull = beacons[:, :2]
        what = f"one cycle of TDOAs at {args.tdoa_sigma_us:g} us"
    else:
        if tank.em is None:
            raise HippolocError("no [em] section: the CRLB map is for EM beacons", args.tank)
        z = args.depth if args.depth is not None else float(tank.em.positions[:, 2].mean())
        model = RssModel.from_config(tank.em, tank.water, cal, dims=2, plane_z_m=z,
                                     calibration_path=args.calibration)
        xs, ys, m = crlb_map(model, tank.tank.size_m[:2], args.resolution)
        hull = model.beacons_m[:, :2]
        what = "one RSS reading"
    inside = ((xs[:, None] >= hull[:, 0].min()) & (xs[:, None] <= hull[:, 0].max())
              & (ys[None, :] >= hull[:, 1].min()) & (ys[None, :] <= hull[:, 1].max()))
    print(f"sqrt(trace CRLB) of {what} at depth {z:g} m, grid {args.resolution:g} m")
    print(f"  minimum {m.min() * 100:.2f} cm, median {np.median(m) * 100:.2f} cm, "
          f"maximum {m.max() * 100:.2f} cm")
    print(f"  median inside the beacons' bounding box {np.median(m[inside]) * 100:.2f} cm, "
          f"outside {np.median(m[~inside]) * 100:.2f} cm")
    if args.plot:
        from ..plots import plot_crlb_map

        plot_crlb_map(args.plot, tank.tank.size_m, np.column_stack([hull, np.zeros(len(hull))]), xs, ys, m,
                      f"CRLB of {what}, depth {z:g} m")
        print(f"wrote {args.plot}")
    return 0


def _rss(args) -> int:
    from ..dataset import load_dataset
    from ..em.survey import rss_rows, write_rss_csv
    from ..progress import Progress

    ds = load_dataset(args.dataset)
    check_outputs(ds, (args.out, "--out"))
    bar = Progress(f"rss {ds.name}")
    counts = write_rss_csv(args.out, rss_rows(ds, bar))
    bar.close()
    print(f"wrote {args.out}")
    for bid in ds.tank.em.ids:
        mine = {r: n for (b, r), n in counts.items() if b == bid}
        total = sum(mine.values())
        parts = ", ".join(f"{r} {n}" for r, n in sorted(mine.items(), key=lambda kv: -kv[1]))
        print(f"{bid}: {mine.get('ok', 0)} of {total} readings valid ({parts})")
    return 0


def _spectrum(args) -> int:
    from ..dataset import load_dataset
    from ..em.survey import beacon_bands, waterfall
    from ..plots import plot_spectrum
    from ..progress import Progress

    if args.fft_size < 64 or args.fft_size > 65536 or args.fft_size & (args.fft_size - 1):
        raise HippolocError(f"--fft-size must be a power of two from 64 to 65536, got {args.fft_size}")
    ds = load_dataset(args.dataset)
    check_outputs(ds, (args.plot, "--plot"))
    bar = Progress(f"spectrum {ds.name}")
    t, f, power = waterfall(ds, args.fft_size, progress=bar)
    bar.close()
    plot_spectrum(args.plot, t, f, power, beacon_bands(ds, (f[1] - f[0]) * f.size),
                  f"{ds.name}: {len(t)} rows over {t[-1] - t[0]:.1f} s")
    print(f"wrote {args.plot}")
    return 0
